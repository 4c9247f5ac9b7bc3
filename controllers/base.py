"""The one step interface shared by every controller (PID, EKF+NMPC, MMPC).

Loop order (the paper's "Loop order"), the same for all three: the plant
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
import math
from dataclasses import dataclass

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
