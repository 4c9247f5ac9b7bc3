"""The virtual patient: both drugs' PK (3 compartments + effect site) and the Bouillon BIS surface,
advanced in discrete time with a zero-order hold on the infusion rates.

Row convention (the reference simulator's): after k calls
of :meth:`Patient.step` the state is the one at t = k ts; before any call the state is zero and
BIS = E0. :meth:`Patient.step` returns the BIS *after* the step.

States per drug are concentrations ``[C1 plasma, C2, C3, Ce]``: ug/mL for propofol, ng/mL for
remifentanil; rates are mg/s (propofol) and ug/s (remifentanil).

:class:`Patient` is one patient (scalar API, for the emulator and the controllers);
:class:`PatientBatch` steps n patients at once with vectorised numpy (the Monte-Carlo study).
Both discretise with :func:`patient_emulator.models.pk.zoh` (the batch in one stacked call) and take
their BIS from :func:`patient_emulator.models.pd.bis_from_ce` (the patient from its scalar form
:func:`~patient_emulator.models.pd.bis`, the same float).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from patient_emulator.models.pd import bis, bis_from_ce
from patient_emulator.models.pk import (
    N_PK_STATES,
    FloatArray,
    PKParameters,
    continuous_matrices,
    discrete_matrices,
    zoh,
)
from patient_emulator.models.spec import PatientSpec

#: indices of the plasma and effect-site concentrations in a drug's state vector
I_CP = 0
I_CE = 3


def _read_only(a: FloatArray) -> FloatArray:
    view = a.view()
    view.flags.writeable = False
    return view


def _check_rate(name: str, value: float) -> float:
    """A non-negative, finite infusion rate (the name carries the unit)."""
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name}: {value!r} is not a finite rate")
    if value < 0.0:
        raise ValueError(f"{name}: {value!r} is negative (rates must be >= 0)")
    return value


class _Patients:
    """What :class:`Patient` and :class:`PatientBatch` share: the step count, both drugs' states
    (from zero) and discrete matrices. Shapes below are one patient's; a batch's have the
    patient on axis 0."""

    _ad_p: FloatArray
    _bd_p: FloatArray
    _ad_r: FloatArray
    _bd_r: FloatArray

    def __init__(self, ts_s: float, shape: tuple[int, ...]) -> None:
        self.ts_s = float(ts_s)
        self._x_p = np.zeros(shape)
        self._x_r = np.zeros(shape)
        self._n_steps = 0

    # --- state -----------------------------------------------------------------------------

    @property
    def t_s(self) -> float:
        """Simulation time in s: (number of steps) x ts_s."""
        return self._n_steps * self.ts_s

    @property
    def n_steps(self) -> int:
        return self._n_steps

    @property
    def x_propofol_ug_ml(self) -> FloatArray:
        """Propofol state [C1, C2, C3, Ce] in ug/mL (read-only)."""
        return _read_only(self._x_p)

    @property
    def x_remifentanil_ng_ml(self) -> FloatArray:
        """Remifentanil state [C1, C2, C3, Ce] in ng/mL (read-only)."""
        return _read_only(self._x_r)

    # --- the discrete model (reused by the controllers' nominal models) ----------------------

    @property
    def ad_propofol(self) -> FloatArray:
        """Propofol Ad (4x4, dimensionless) at ts_s (read-only)."""
        return self._ad_p

    @property
    def bd_propofol(self) -> FloatArray:
        """Propofol Bd (4,) in s/L: ug/mL per (mg/s) held over ts_s (read-only)."""
        return self._bd_p

    @property
    def ad_remifentanil(self) -> FloatArray:
        """Remifentanil Ad (4x4) at ts_s (read-only)."""
        return self._ad_r

    @property
    def bd_remifentanil(self) -> FloatArray:
        """Remifentanil Bd (4,) in s/L: ng/mL per (ug/s) held over ts_s (read-only)."""
        return self._bd_r


class Patient(_Patients):
    """One virtual patient, stepped every ``ts_s`` seconds.

    Parameters
    ----------
    spec
        PK parameters of both drugs, the PD surface and the PK coupling convention.
    ts_s
        Sampling time in s (the zero-order-hold interval of :meth:`step`).
    """

    def __init__(self, spec: PatientSpec, ts_s: float = 1.0) -> None:
        self.spec = spec
        super().__init__(ts_s, (N_PK_STATES,))
        ad_p, bd_p = discrete_matrices(spec.pk_propofol, self.ts_s, spec.coupling)
        ad_r, bd_r = discrete_matrices(spec.pk_remifentanil, self.ts_s, spec.coupling)
        self._ad_p, self._bd_p = _read_only(ad_p), _read_only(bd_p)
        self._ad_r, self._bd_r = _read_only(ad_r), _read_only(bd_r)
        self._bis = self._surface(0.0, 0.0)

    def _surface(self, ce_p: float, ce_r: float) -> float:
        return bis(self.spec.pd, ce_p, ce_r)

    def step(
        self,
        u_propofol_mg_s: float,
        u_remifentanil_ug_s: float,
        bis_disturbance: float = 0.0,
    ) -> float:
        """Advance one ``ts_s`` with the rates held constant; return the BIS after the step.

        Parameters
        ----------
        u_propofol_mg_s, u_remifentanil_ug_s
            Infusion rates over [t, t + ts) in mg/s and ug/s; finite and >= 0.
        bis_disturbance
            Added to the surface's BIS (stimulation profile), dimensionless.

        Raises
        ------
        ValueError
            A rate is negative or not finite, or the disturbance is not finite.
        """
        u_p = _check_rate("u_propofol_mg_s", u_propofol_mg_s)
        u_r = _check_rate("u_remifentanil_ug_s", u_remifentanil_ug_s)
        d = float(bis_disturbance)
        if not math.isfinite(d):
            raise ValueError(f"bis_disturbance: {d!r} is not finite")
        self._x_p = self._ad_p @ self._x_p + self._bd_p * u_p
        self._x_r = self._ad_r @ self._x_r + self._bd_r * u_r
        self._n_steps += 1
        self._bis = self._surface(self._x_p[I_CE], self._x_r[I_CE]) + d
        return self._bis

    @property
    def bis(self) -> float:
        """BIS after the last step (E0 before the first), disturbance included."""
        return self._bis

    @property
    def cp_propofol_ug_ml(self) -> float:
        return float(self._x_p[I_CP])

    @property
    def ce_propofol_ug_ml(self) -> float:
        return float(self._x_p[I_CE])

    @property
    def cp_remifentanil_ng_ml(self) -> float:
        return float(self._x_r[I_CP])

    @property
    def ce_remifentanil_ng_ml(self) -> float:
        return float(self._x_r[I_CE])


class PatientBatch(_Patients):
    """n virtual patients stepped together (vectorised); patient i behaves as
    ``Patient(specs[i], ts_s)``.

    Arrays have the patient on axis 0: states (n, 4), matrices (n, 4, 4) and (n, 4), outputs (n,).
    """

    def __init__(self, specs: Sequence[PatientSpec], ts_s: float = 1.0) -> None:
        if len(specs) == 0:
            raise ValueError("specs: at least one patient is needed, got 0")
        self.specs = tuple(specs)
        super().__init__(ts_s, (len(self.specs), N_PK_STATES))
        self._ad_p, self._bd_p = self._discretise([s.pk_propofol for s in self.specs])
        self._ad_r, self._bd_r = self._discretise([s.pk_remifentanil for s in self.specs])
        pds = [s.pd for s in self.specs]
        self._pd = tuple(
            np.array([getattr(p, name) for p in pds], dtype=float)
            for name in ("c50p_ug_ml", "c50r_ng_ml", "gamma", "beta", "e0", "emax")
        )
        self._bis = bis_from_ce(self._x_p[:, I_CE], self._x_r[:, I_CE], *self._pd)

    def _discretise(self, params: Sequence[PKParameters]) -> tuple[FloatArray, FloatArray]:
        pairs = [
            continuous_matrices(p, spec.coupling)
            for p, spec in zip(params, self.specs, strict=True)
        ]
        ad, bd = zoh(np.stack([a for a, _ in pairs]), np.stack([b for _, b in pairs]), self.ts_s)
        return _read_only(np.ascontiguousarray(ad)), _read_only(np.ascontiguousarray(bd))

    @property
    def n_patients(self) -> int:
        return len(self.specs)

    def _rates(self, name: str, value: npt.ArrayLike) -> FloatArray:
        u = np.asarray(value, dtype=float)
        n = self.n_patients
        if u.shape not in ((), (n,)):
            raise ValueError(f"{name}: expected a scalar or shape ({n},), got shape {u.shape}")
        bad = ~np.isfinite(u) | (u < 0.0)
        if bad.any():
            u1 = np.atleast_1d(u)
            i = int(np.flatnonzero(np.atleast_1d(bad))[0])
            where = f"{name}[{i}]" if u.ndim else name
            kind = "is not a finite rate" if not math.isfinite(u1[i]) else "is negative"
            raise ValueError(f"{where}: {float(u1[i])!r} {kind} (rates must be >= 0)")
        return u

    def step(
        self,
        u_propofol_mg_s: npt.ArrayLike,
        u_remifentanil_ug_s: npt.ArrayLike,
        bis_disturbance: npt.ArrayLike = 0.0,
    ) -> FloatArray:
        """Advance every patient one ``ts_s``; return the BIS after the step, shape (n,).

        Parameters
        ----------
        u_propofol_mg_s, u_remifentanil_ug_s
            Rates in mg/s and ug/s, a scalar (all patients) or shape (n,); finite and >= 0.
        bis_disturbance
            Added to each BIS, a scalar or shape (n,).
        """
        u_p = self._rates("u_propofol_mg_s", u_propofol_mg_s)
        u_r = self._rates("u_remifentanil_ug_s", u_remifentanil_ug_s)
        d = np.asarray(bis_disturbance, dtype=float)
        if d.shape not in ((), (self.n_patients,)) or not np.isfinite(d).all():
            raise ValueError(
                f"bis_disturbance: expected finite values, a scalar or shape "
                f"({self.n_patients},), got {d!r}"
            )
        u_p = u_p[..., None]
        u_r = u_r[..., None]
        self._x_p = np.einsum("nij,nj->ni", self._ad_p, self._x_p) + self._bd_p * u_p
        self._x_r = np.einsum("nij,nj->ni", self._ad_r, self._x_r) + self._bd_r * u_r
        self._n_steps += 1
        self._bis = bis_from_ce(self._x_p[:, I_CE], self._x_r[:, I_CE], *self._pd) + d
        return _read_only(self._bis)

    @property
    def bis(self) -> FloatArray:
        return _read_only(self._bis)

    @property
    def cp_propofol_ug_ml(self) -> FloatArray:
        return _read_only(self._x_p[:, I_CP])

    @property
    def ce_propofol_ug_ml(self) -> FloatArray:
        return _read_only(self._x_p[:, I_CE])

    @property
    def cp_remifentanil_ng_ml(self) -> FloatArray:
        return _read_only(self._x_r[:, I_CP])

    @property
    def ce_remifentanil_ng_ml(self) -> FloatArray:
        return _read_only(self._x_r[:, I_CE])
