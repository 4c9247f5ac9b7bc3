"""The PID of Merigo et al. (2019) as the reference study runs it (the paper, "Controllers").

Citation: Merigo L, Padula F, Latronico N, Paltenghi M, Visioli A. Optimized PID control of
propofol and remifentanil coadministration for general anesthesia. Communications in Nonlinear
Science and Numerical Simulation 2019;72:194-212.

One step at Ts = 1 s, on the k-th returned BIS y::

    e = y - 50
    I += Ts / Ti * e                                    # before u: I already holds this e
    D = (D Td/N + Td (y - y_prev)) / (Ts + Td/N)        # y_prev starts at 100
    y_prev = y
    u = Kp (e + I + D)
    if u >= umax and u e <= 0:  I = umax/Kp - e - D; u = umax
    elif u <= umin and u e <= 0: I = umin/Kp - e - D; u = umin
    propofol = clip(u, 0, 6.67) mg/s;  remifentanil = clip(2 u, 0, 16.67) ug/s

How each quirk of the text is read here:

* ``I += Ts/Ti e`` comes first, so the output of a step already integrates that step's error
  (the rectangle rule, forward).
* The derivative acts on the measurement, not on the error (the set point is constant, so the
  sign is the same as on e), low-pass filtered with time constant Td/N by the backward
  difference of Td s / (1 + Td s / N). The previous measurement starts at 100, not at the first
  BIS, so the first step already sees a derivative kick (97.4 - 100 = -2.6).
* "Conditional integration (integral reset only when u saturates and u e <= 0)": the integral is
  never frozen; it is reset by back-calculation to the value that puts u exactly on the bound,
  and only when the unclamped u is at or beyond the bound *and* the error no longer pushes
  further into saturation (u e <= 0). While u e > 0 the integral keeps winding; the wind-up is
  discharged the step the error changes sign. Textbook conditional integration (Visioli 2006)
  instead stops integrating while saturated with u e > 0; we keep the reference study's rule.
* The bounds of that rule are the PID's internal ones: umax = max(6.67, 16.67 / 2) = 8.335 and
  umin = min(0, 0 / 2) = 0, i.e. the bounds of the *propofol channel expressed so that both
  drugs can reach their maximum*. Between 6.67 and 8.335 the propofol output is clamped by the
  pump limit but no anti-windup acts.
* Remifentanil is 2 x the PID's u (not 2 x the clamped propofol), then clamped to [0, 16.67], so
  remifentanil can reach 16.67 ug/s while propofol sits at 6.67 mg/s.
* When u > umax and u e > 0 the PID's u is not limited by the rule; the pump clamps limit it.

An invalid or stale BIS (``None``) leaves the PID's states untouched and holds the last rates.
"""

from __future__ import annotations

from dataclasses import dataclass

from controllers.base import (
    Controller,
    ControllerEvent,
    Diagnostics,
    EventKind,
    Fallback,
    Rates,
    StepOutput,
)


@dataclass(frozen=True)
class PidParameters:
    """Tuning and limits of the Merigo (2019) PID as the reference study uses it."""

    kp: float = 0.0319327693696424  # (mg/s) per BIS unit
    ti_s: float = 300.0
    td_s: float = 14.687180451721504
    n_filter: float = 5.0
    ts_s: float = 1.0
    bis_target: float = 50.0
    #: remifentanil (ug/s) per propofol (mg/s)
    ratio_ug_per_mg: float = 2.0
    propofol_max_mg_s: float = 6.67
    remifentanil_max_ug_s: float = 16.67
    #: the previous measurement the first derivative sees
    bis_prev_initial: float = 100.0

    @property
    def u_max_internal_mg_s(self) -> float:
        """Anti-windup upper bound: max(6.67, 16.67 / 2) = 8.335 mg/s."""
        return max(self.propofol_max_mg_s, self.remifentanil_max_ug_s / self.ratio_ug_per_mg)

    @property
    def u_min_internal_mg_s(self) -> float:
        """Anti-windup lower bound: min(0, 0 / 2) = 0 mg/s."""
        return 0.0


class PidController(Controller):
    """Merigo (2019) PID on BIS, remifentanil in a fixed ratio to propofol (Ts 1 s)."""

    first_rates = Rates(0.0, 0.0)

    def __init__(self, parameters: PidParameters | None = None) -> None:
        self.parameters = parameters or PidParameters()
        self.ts_s = self.parameters.ts_s
        super().__init__()
        self._integral = 0.0
        self._derivative = 0.0
        self._bis_prev = self.parameters.bis_prev_initial

    def _step(self, bis: float | None, t_s: float, k: int) -> StepOutput:
        if bis is None:
            event = ControllerEvent(
                t_s, k, EventKind.INVALID_MEASUREMENT, "BIS invalid or stale: rates held"
            )
            return StepOutput(
                self.last_rates,
                Diagnostics(
                    t_s=t_s,
                    step=k,
                    bis_measured=None,
                    y_ref=self.parameters.bis_target,
                    fallback=Fallback.HOLD_INVALID_MEASUREMENT,
                    events=(event,),
                ),
            )
        p = self.parameters
        e = bis - p.bis_target
        self._integral += p.ts_s / p.ti_s * e
        tf = p.td_s / p.n_filter
        self._derivative = (self._derivative * tf + p.td_s * (bis - self._bis_prev)) / (p.ts_s + tf)
        self._bis_prev = bis
        u = p.kp * (e + self._integral + self._derivative)
        u_max, u_min = p.u_max_internal_mg_s, p.u_min_internal_mg_s
        if u >= u_max and u * e <= 0.0:
            self._integral = u_max / p.kp - e - self._derivative
            u = u_max
        elif u <= u_min and u * e <= 0.0:
            self._integral = u_min / p.kp - e - self._derivative
            u = u_min
        rates = Rates(
            propofol_mg_s=min(p.propofol_max_mg_s, max(0.0, u)),
            remifentanil_ug_s=min(p.remifentanil_max_ug_s, max(0.0, p.ratio_ug_per_mg * u)),
        )
        return StepOutput(rates, Diagnostics(t_s=t_s, step=k, bis_measured=bis, y_ref=p.bis_target))
