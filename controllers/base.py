"""The one step interface shared by every controller (PID, EKF+NMPC, MMPC).

Loop order (``../shared/reference/paper.md``, "Loop order"), the same for all three: the plant
steps with the current rates and returns BIS; the controller then computes the next rates from
that BIS. The very first rates, applied before any measurement, are the controller's
:attr:`Controller.first_rates` (PID 0, the MPCs 1e-3 for both drugs).

::

    rates = controller.first_rates
    for k in range(n_steps):
        bis = plant.step(rates.propofol_mg_s, rates.remifentanil_ug_s)  # state at (k+1) Ts
        out = controller.step(bis, t_s=k * controller.ts_s)              # k-th returned BIS
        rates = out.rates

A controller assumes that the rates it returned are the ones delivered over the next interval
(its estimator predicts with them). A BIS of ``None`` means invalid or stale: the controller does
not learn from it and never increases a rate on it (it holds the last rates).

Controllers know nothing of CAN or wall clocks: ``t_s`` is simulation time, used to stamp
diagnostics and events and checked to increase.
"""

from __future__ import annotations

import abc
import enum
import functools
import importlib
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:  # the factory imports the controllers lazily (they import this module)
    from controllers.nmpc import Solver
    from controllers.nmpc_solver import NmpcSolver, NmpcStructure
    from patient_emulator.pk import Covariates
    from patient_emulator.spec import PatientSpec

#: BIS is a dimensionless index in [0, 100]; anything else is refused at the edge.
BIS_MIN = 0.0
BIS_MAX = 100.0


class Fallback(enum.Enum):
    """What produced the rates of a step when the nominal law could not be used."""

    NONE = "none"
    #: the solve failed: the next input of the last usable solution, shifted by one step
    SHIFTED_PLAN = "shifted-plan"
    #: the solve failed and no usable solution is left: the last rates are held
    HOLD_LAST_RATES = "hold-last-rates"
    #: the measurement was invalid or stale: the last rates are held (never increased)
    HOLD_INVALID_MEASUREMENT = "hold-invalid-measurement"


class EventKind(enum.Enum):
    MODEL_SWITCH = "model-switch"
    FALLBACK = "fallback"
    INVALID_MEASUREMENT = "invalid-measurement"


@dataclass(frozen=True)
class ControllerEvent:
    """Something a user should see in the session record (model switch, fallback, ...)."""

    t_s: float
    step: int
    kind: EventKind
    message: str


@dataclass(frozen=True)
class Rates:
    """Infusion rates: propofol in mg/s, remifentanil in ug/s."""

    propofol_mg_s: float
    remifentanil_ug_s: float

    def __post_init__(self) -> None:
        for name in ("propofol_mg_s", "remifentanil_ug_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name}: must be finite and >= 0, got {value!r}")


@dataclass(frozen=True)
class Diagnostics:
    """What a controller knew and did at one step (``None``: not applicable to this controller).

    Attributes
    ----------
    t_s, step
        Simulation time in s and the step index k (k-th returned BIS, from 0).
    bis_measured
        The BIS the step received (``None``: invalid or stale).
    x_estimate
        Estimated state x(k|k) of the model in use, 8 values: propofol [C1, C2, C3, Ce] in ug/mL,
        then remifentanil [C1, C2, C3, Ce] in ng/mL.
    bis_filtered
        h(x(k|k)) of the model in use (BIS of the estimated state).
    model_index, theta
        Index of the model in use (MMPC grid index, 0 for the NMPC) and its
        (C50p ug/mL, C50r ng/mL, gamma).
    y_ref
        The internal BIS reference the optimiser tracked at this step (before this step's
        integrator update).
    predicted_bis
        BIS predicted over the horizon by the solve whose input was applied (N values, Ts apart).
    solver_status, solve_time_s
        The solver's own status text and its duration in s (wall time, measured by the solver).
    fallback
        :class:`Fallback` used for the returned rates.
    events
        Events raised by this step.
    criterion
        MMPC only: the model-matching criterion J of every model (45 values).
    """

    t_s: float
    step: int
    bis_measured: float | None
    x_estimate: tuple[float, ...] | None = None
    bis_filtered: float | None = None
    model_index: int | None = None
    theta: tuple[float, float, float] | None = None
    y_ref: float | None = None
    predicted_bis: tuple[float, ...] | None = None
    solver_status: str | None = None
    solve_time_s: float | None = None
    fallback: Fallback = Fallback.NONE
    events: tuple[ControllerEvent, ...] = ()
    criterion: tuple[float, ...] | None = None


@dataclass(frozen=True)
class StepOutput:
    """The rates to apply over the next ``ts_s`` and the diagnostics of the step."""

    rates: Rates
    diagnostics: Diagnostics


def check_bis(bis: float | None) -> float | None:
    """Refuse a BIS that is neither ``None`` nor a finite number in [0, 100]."""
    if bis is None:
        return None
    value = float(bis)
    if not (math.isfinite(value) and BIS_MIN <= value <= BIS_MAX):
        raise ValueError(f"bis: {value!r} is outside [{BIS_MIN:g}, {BIS_MAX:g}] (or not finite)")
    return value


class Controller(abc.ABC):
    """Base of every controller: checks the inputs of :meth:`step`, counts steps.

    Subclasses set :attr:`ts_s` and :attr:`first_rates` and fill in :meth:`_step`.
    """

    #: sampling time in s: :meth:`step` must be called once per ``ts_s`` of simulation time
    ts_s: float
    #: the rates applied before the first measurement
    first_rates: Rates

    def __init__(self) -> None:
        self._k = 0
        self._last_t_s = -math.inf
        self._last_rates = self.first_rates

    @property
    def n_steps(self) -> int:
        """Number of :meth:`step` calls so far (the index of the next step)."""
        return self._k

    @property
    def last_rates(self) -> Rates:
        """The rates returned by the last step (:attr:`first_rates` before any step)."""
        return self._last_rates

    def step(self, bis: float | None, t_s: float) -> StepOutput:
        """Take the k-th returned BIS (``None``: invalid or stale) and return the next rates.

        Parameters
        ----------
        bis
            Measured BIS, dimensionless in [0, 100], or ``None`` when invalid or stale.
        t_s
            Simulation time of the measurement in s; must increase from call to call.

        Raises
        ------
        ValueError
            ``bis`` is out of [0, 100] or not finite, or ``t_s`` does not increase.
        """
        value = check_bis(bis)
        t = float(t_s)
        if not (math.isfinite(t) and t > self._last_t_s):
            raise ValueError(
                f"t_s: {t!r} s must be finite and after the previous {self._last_t_s!r} s"
            )
        out = self._step(value, t, self._k)
        self._last_t_s = t
        self._k += 1
        self._last_rates = out.rates
        return out

    @abc.abstractmethod
    def _step(self, bis: float | None, t_s: float, k: int) -> StepOutput:
        """Compute the next rates from a checked BIS at step k."""


# --------------------------------------------------------------------------------------------
# Presets and the factory
# --------------------------------------------------------------------------------------------

ControllerName = Literal["pid", "nmpc", "mmpc"]
CONTROLLER_NAMES: tuple[str, ...] = ("pid", "nmpc", "mmpc")
#: how the paper names the built-in controllers (tables, figures)
CONTROLLER_LABELS: dict[str, str] = {"pid": "PID", "nmpc": "NMPC", "mmpc": "MMPC"}


def controller_label(name: str) -> str:
    """The controller's name in tables and figures (a user's ``module:factory`` as it is)."""
    return CONTROLLER_LABELS.get(name, name)


#: a user's controller where a controller name goes: ``package.module:factory``
_USER_CONTROLLER = re.compile(r"[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*:[A-Za-z_]\w*")


def check_controller_name(name: str) -> str:
    """``name`` if it is a built-in controller or a user's ``module:factory``.

    Raises
    ------
    ValueError
        Naming what is accepted.
    """
    if name in CONTROLLER_NAMES or _USER_CONTROLLER.fullmatch(name):
        return name
    raise ValueError(
        f"controller: {name!r} is neither one of {list(CONTROLLER_NAMES)} nor a user's "
        "controller as module:factory (e.g. mylab.controllers:make_controller)"
    )


def load_user_controller(
    ref: str, spec_or_covariates: PatientSpec | Covariates | None
) -> Controller:
    """A user's controller: ``ref`` is ``module:factory``; the module is imported (it must be
    importable, e.g. on PYTHONPATH) and ``factory(spec_or_covariates)`` must return a
    :class:`Controller` (a subclass that sets ``ts_s`` and ``first_rates`` and fills in
    ``_step``). The bench then runs it exactly as the built-in ones.

    Raises
    ------
    ValueError
        The module does not import, has no such callable, or the factory returned something
        else than a :class:`Controller`.
    """
    module_name, _, attribute = check_controller_name(ref).partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ValueError(f"controller: cannot import {module_name!r} of {ref!r}: {exc}") from exc
    factory = getattr(module, attribute, None)
    if not callable(factory):
        raise ValueError(f"controller: module {module_name!r} has no callable {attribute!r}")
    controller = factory(spec_or_covariates)
    if not isinstance(controller, Controller):
        raise ValueError(
            f"controller: {ref} returned a {type(controller).__name__}, not a "
            "controllers.base.Controller"
        )
    return controller


@dataclass(frozen=True)
class ControllerPreset:
    """The places where the reference study's code departs from its paper (``paper.md``).

    Attributes
    ----------
    internal_coupling
        PK coupling of the EKF/NMPC internal model. Legacy: "legacy-transposed" (defect 4: the
        code built it from the 2023 simulator, k12 <-> k21 and k13 <-> k31 transposed);
        corrected: "exact".
    nmpc_first_update_step, mmpc_first_update_step
        First step k after whose optimisation the reference integrator updates y_ref. Legacy:
        the code's 90 (NMPC, 180 s) and 46 (MMPC, 92 s); corrected: the paper's "after 2
        minutes", k = 60 for both.
    mmpc_u_max
        Input bounds of the MMPC's NLP. Legacy: remifentanil 13.67 ug/s (the MMPC code);
        corrected: 16.67 ug/s, the pump limit the PID and the NMPC use.
    mmpc_initial_index
        The MMPC's model before its first switch. Legacy: the code's 13 (C50p 3.1154, C50r
        41.3719, gamma 1.43); corrected: the nominal model, 25.
    hysteresis
        The MMPC's switching threshold: "ramp" (the code's delta_k = min(k + 1, 30)) in both
        presets; "constant" is the paper's 30. Not a defect, so both presets keep the code's
        rule that the published results come from.
    """

    name: str
    internal_coupling: Literal["exact", "legacy-transposed"]
    nmpc_first_update_step: int
    mmpc_first_update_step: int
    mmpc_u_max: tuple[float, float]
    mmpc_initial_index: int
    hysteresis: Literal["ramp", "constant"] = "ramp"


LEGACY_PRESET = ControllerPreset(
    name="legacy",
    internal_coupling="legacy-transposed",
    nmpc_first_update_step=90,
    mmpc_first_update_step=46,
    mmpc_u_max=(6.67, 13.67),
    mmpc_initial_index=13,
)
CORRECTED_PRESET = ControllerPreset(
    name="corrected",
    internal_coupling="exact",
    nmpc_first_update_step=60,
    mmpc_first_update_step=60,
    mmpc_u_max=(6.67, 16.67),
    mmpc_initial_index=25,
)
CONTROLLER_PRESETS: dict[str, ControllerPreset] = {
    p.name: p for p in (CORRECTED_PRESET, LEGACY_PRESET)
}
DEFAULT_CONTROLLER_PRESET = CORRECTED_PRESET.name


def get_preset(preset: str | ControllerPreset) -> ControllerPreset:
    """A preset by name ("corrected", "legacy") or as given."""
    if isinstance(preset, ControllerPreset):
        return preset
    try:
        return CONTROLLER_PRESETS[preset]
    except KeyError:
        raise ValueError(
            f"preset: unknown {preset!r}, expected one of {sorted(CONTROLLER_PRESETS)}"
        ) from None


@functools.lru_cache(maxsize=8)
def shared_solver(
    structure: NmpcStructure, method: Literal["sqp", "ipopt"] = "sqp", cache_dir: Path | None = None
) -> NmpcSolver:
    """One solver per (structure, method, cache folder) per process: a solver keeps no state
    between solves (the warm start is an argument), so controllers can share it."""
    from controllers.nmpc_solver import NmpcSolver

    return NmpcSolver(structure, method=method, cache_dir=cache_dir)


def make_controller(
    name: ControllerName,
    spec_or_covariates: PatientSpec | Covariates | None,
    preset: str | ControllerPreset = DEFAULT_CONTROLLER_PRESET,
    *,
    nominal: PatientSpec | None = None,
    solver: Solver | None = None,
    solver_method: Literal["sqp", "ipopt"] = "sqp",
    cache_dir: Path | None = None,
    first_update_step: int | None = None,
    initial_index: int | None = None,
    hysteresis: Literal["ramp", "constant"] | None = None,
) -> Controller:
    """Build a controller for one patient.

    Parameters
    ----------
    name
        "pid", "nmpc" or "mmpc", or a user's controller as "module:factory"
        (:func:`load_user_controller`; the other arguments are then not used).
    spec_or_covariates
        The patient (only its covariates and PK model names are used: the internal model is
        the covariate model without the random draw, with the preset's coupling). Ignored by
        the PID; may be ``None`` for it, or when ``nominal`` is given.
    preset
        "corrected" (default) or "legacy" (the reference code's quirks), see
        :class:`ControllerPreset`.
    nominal
        The internal model's spec, used as it is (e.g. ``PatientDraw.nominal`` of the legacy
        population presets); its coupling must be the preset's.
    solver
        The NLP solver to use (default: :func:`shared_solver` for the controller's structure).
    solver_method, cache_dir
        Passed to :class:`controllers.nmpc_solver.NmpcSolver` when ``solver`` is not given.
    first_update_step, initial_index, hysteresis
        Override the preset's first integrator update step, the MMPC's initial model and its
        hysteresis rule.
    """
    from controllers.ekf import internal_model, internal_model_of_nominal
    from controllers.mmpc import MmpcController
    from controllers.nmpc import (
        HORIZON,
        R_WEIGHT_MMPC,
        R_WEIGHT_NMPC,
        TS_S,
        U_MAX,
        NmpcController,
        ReferenceIntegrator,
    )
    from controllers.nmpc_solver import NmpcStructure
    from controllers.pid import PidController

    if name not in CONTROLLER_NAMES:
        if _USER_CONTROLLER.fullmatch(name):  # the internal model's spec, as the MPCs get it
            return load_user_controller(name, nominal or spec_or_covariates)
        raise ValueError(f"name: unknown controller {name!r}, expected one of {CONTROLLER_NAMES}")
    p = get_preset(preset)
    if name == "pid":
        return PidController()
    if nominal is not None:
        if nominal.coupling != p.internal_coupling:
            raise ValueError(
                f"nominal.coupling: {nominal.coupling!r} differs from the {p.name} preset's "
                f"internal coupling {p.internal_coupling!r}"
            )
        model = internal_model_of_nominal(nominal, TS_S)
    elif spec_or_covariates is None:
        raise ValueError(f"spec_or_covariates: the {name} controller needs the patient, got None")
    else:
        model = internal_model(spec_or_covariates, TS_S, p.internal_coupling)
    if name == "nmpc":
        structure = NmpcStructure(ts_s=TS_S, horizon=HORIZON, r_weight=R_WEIGHT_NMPC, u_max=U_MAX)
        step = p.nmpc_first_update_step if first_update_step is None else first_update_step
        return NmpcController(
            model,
            solver or shared_solver(structure, solver_method, cache_dir),
            ReferenceIntegrator(first_update_step=step),
        )
    structure = NmpcStructure(
        ts_s=TS_S, horizon=HORIZON, r_weight=R_WEIGHT_MMPC, u_max=p.mmpc_u_max
    )
    step = p.mmpc_first_update_step if first_update_step is None else first_update_step
    return MmpcController(
        model,
        solver or shared_solver(structure, solver_method, cache_dir),
        ReferenceIntegrator(first_update_step=step),
        initial_index=p.mmpc_initial_index if initial_index is None else initial_index,
        hysteresis=p.hysteresis if hysteresis is None else hysteresis,
    )
