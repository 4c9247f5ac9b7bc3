"""Pharmacodynamics: the Bouillon (2004) response surface for propofol and remifentanil on BIS.

BIS = E0 - Emax I^gamma / (1 + I^gamma), with I = (Up + Ur) / (1 - beta (phi - phi^2)),
Up = Ce_p / C50p, Ur = Ce_r / C50r and phi = Up / (Up + Ur + 1e-6).

Citation: Bouillon TW, Bruhn J, Radulescu L, et al. Pharmacodynamic interaction between
propofol and remifentanil regarding hypnosis, tolerance of laryngoscopy, bispectral index, and
electroencephalographic approximate entropy. Anesthesiology 2004;100:1353-72.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

#: The 1e-6 that keeps phi defined at Up = Ur = 0 (as in the reference simulator).
PHI_EPSILON = 1e-6


@dataclass(frozen=True)
class BouillonParameters:
    """Response-surface parameters; C50p in ug/mL, C50r in ng/mL, BIS values dimensionless."""

    c50p_ug_ml: float = 4.47
    c50r_ng_ml: float = 19.3
    gamma: float = 1.43
    beta: float = 0.0
    e0: float = 97.4
    emax: float = 97.4

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not math.isfinite(value):
                raise ValueError(f"{f.name}: must be finite, got {value!r}")
        for name in ("c50p_ug_ml", "c50r_ng_ml", "gamma"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)!r}")

    @property
    def theta(self) -> tuple[float, float, float]:
        """(C50p, C50r, gamma): the parameters the MMPC identifies."""
        return (self.c50p_ug_ml, self.c50r_ng_ml, self.gamma)


NOMINAL_PD = BouillonParameters()


def bis_from_ce(
    ce_propofol_ug_ml: npt.ArrayLike,
    ce_remifentanil_ng_ml: npt.ArrayLike,
    c50p_ug_ml: npt.ArrayLike = NOMINAL_PD.c50p_ug_ml,
    c50r_ng_ml: npt.ArrayLike = NOMINAL_PD.c50r_ng_ml,
    gamma: npt.ArrayLike = NOMINAL_PD.gamma,
    beta: npt.ArrayLike = NOMINAL_PD.beta,
    e0: npt.ArrayLike = NOMINAL_PD.e0,
    emax: npt.ArrayLike = NOMINAL_PD.emax,
) -> FloatArray:
    """BIS of the Bouillon surface; every argument broadcasts (vectorised over patients)."""
    up = np.asarray(ce_propofol_ug_ml, dtype=float) / c50p_ug_ml
    ur = np.asarray(ce_remifentanil_ng_ml, dtype=float) / c50r_ng_ml
    phi = up / (up + ur + PHI_EPSILON)
    u50 = 1.0 - np.asarray(beta) * (phi - phi * phi)
    interaction = (up + ur) / u50
    ig = interaction ** np.asarray(gamma, dtype=float)
    return np.asarray(np.asarray(e0, dtype=float) - np.asarray(emax) * ig / (1.0 + ig), dtype=float)


def bis(p: BouillonParameters, ce_propofol_ug_ml: float, ce_remifentanil_ng_ml: float) -> float:
    """Scalar BIS for one patient: :func:`bis_from_ce` on floats, the same operations in the same
    order (the same float, without numpy's overhead on scalars); the power is numpy's, as there
    (``math.pow`` may differ from it in the last bit)."""
    up = float(ce_propofol_ug_ml) / p.c50p_ug_ml
    ur = float(ce_remifentanil_ng_ml) / p.c50r_ng_ml
    try:
        phi = up / (up + ur + PHI_EPSILON)
        interaction = (up + ur) / (1.0 - p.beta * (phi - phi * phi))
        ig = float(np.power(interaction, float(p.gamma)))
        return p.e0 - p.emax * ig / (1.0 + ig)
    except ZeroDivisionError:  # numpy's inf or nan, as the surface gives them
        return float(
            bis_from_ce(
                ce_propofol_ug_ml,
                ce_remifentanil_ng_ml,
                p.c50p_ug_ml,
                p.c50r_ng_ml,
                p.gamma,
                p.beta,
                p.e0,
                p.emax,
            )
        )
