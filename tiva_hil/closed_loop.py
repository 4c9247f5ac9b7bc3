"""The in-process closed loop: one patient, its two syringe pumps and BIS monitor, one controller.

The devices link joins the two transport-free cores of the two-process session
(:mod:`protocols.session`): :class:`patient_emulator.emulator_core.EmulatorCore`
(the patient, the two :class:`~patient_emulator.pump.SyringePump` and the
:class:`~patient_emulator.monitor.BisMonitor`) and :class:`controllers.supervisor.ControllerCore`
(the controller and its safety supervisor). What crosses between them are the wire values
(frames of :mod:`protocols.frames`: BIS in 0.1, rates in uL/h), handed over in the order the
lockstep session delivers them, so a lockstep session over the bus must give bit-identical
records.

Tick sequence (PROTOCOL.md section 6), one tick every second of simulation time, tick t::

    t = 0: the nodes boot (pre-operational); EmulatorCore.advance(0) (nothing advances, the
           awake patient, BIS = E0); the controller's boot: NMT pre-operational, then NMT start
           to the pumps and the monitor; ControllerCore.on_tick: SET_RATE(first rates) and RUN
    t > 0: EmulatorCore.advance(t): each pump advances to t and what it delivered over
           [t - 1, t) is the patient's input; the patient steps (+ the BIS disturbance at t);
           the monitor samples the patient's BIS at t (+ measurement noise)
           ControllerCore.on_tick(the tick's frames): if t is a sampling instant of the
           controller (every ts_s: PID 1 s, MPCs 2 s) it steps on the BIS (``None`` when the
           monitor marks it invalid); SET_RATE (new CmdSeq) where a pump's uL/h changes,
           KEEPALIVE otherwise
    then:  the controller's heartbeat arrives (acts at t), then the PUMP_CMD frames are
           applied in order (at SIM_ACK(t) on the bus): they hold over [t, t + 1)

The supervisor converts the controller's mg/s and ug/s to uL/h (nearest 1 uL/h), clamped to
the pump's maximum (1200 mL/h: 6.67 mg/s of 20 mg/mL propofol is 1200.6 mL/h, commanded as
1200 mL/h = 6.6667 mg/s; the record flags the clamp). The controller is not told: its estimator
predicts with the rates it returned.

Link modes
    ``"devices"`` (the default study): as above; the patient receives 1 uL/h-quantised,
    clamped rates, the controller the monitor's 0.1-quantised BIS (``None`` when invalid).
    ``"ideal"`` (the paper's simulator, the replication preset): the controller's rates go
    straight into the patient and the patient's BIS (+ noise, clipped to [0, 100]) straight
    into the controller; no pump, monitor or supervisor. ``tick_s`` may then be 1 s or the
    controller's ``ts_s``: the paper's simulator stepped the MPCs' patient at Ts = 2 s, and two
    1 s zero-order-hold steps equal one 2 s step only to rounding (about 1e-10 in BIS after 120
    s of the NMPC loop: the MPC amplifies state differences of about 1e-15), so exact
    replication uses ``tick_s = ts_s``.

Paper loop order (the paper's "Loop order"): the controller's k-th step (k from 0) sees the
BIS at t = (k + 1) ts_s, the state after k + 1 plant steps, and the induction metrics stamp it
k ts_s (:meth:`LoopRecord.controller_bis` is that series; 10 min: 600 PID steps, 300 MPC
steps). Metrics are computed on the patient's BIS (disturbance included, without measurement
noise or monitor quantisation) at the controller's sampling instants.

Noise (``patient_emulator.noise``) and disturbance profiles (``patient_emulator.disturbances``)
are off by default.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt

from controllers.base import Controller, Diagnostics, Rates
from controllers.devices import DeviceClients
from controllers.safety import SAFETY_OBJECTS
from controllers.supervisor import ControllerCore, ControllerStep, PumpSetup
from patient_emulator.disturbances import PROFILES, compute_disturbance
from patient_emulator.emulator_core import EmulatorCore, EmulatorRecord, EmulatorSettings
from patient_emulator.models.spec import PatientSpec
from patient_emulator.monitor import MonitorConfig
from patient_emulator.noise import BisNoise, NoiseConfig
from patient_emulator.patient import Patient
from patient_emulator.pump import PROPOFOL_PUMP, REMIFENTANIL_PUMP, PumpConfig
from protocols.frames import NmtCommand, PumpAlarm
from protocols.ids import DEVICE_NODE_IDS, NODE_CONTROLLER, PUMP_NODE_IDS
from protocols.units import UL_H_PER_ML_S
from tiva_hil.metrics import InductionMetrics, induction_metrics

LinkMode = Literal["devices", "ideal"]
LINK_MODES: tuple[str, ...] = ("devices", "ideal")
#: The emulator's simulation tick, s (PROTOCOL.md section 6).
EMULATOR_TICK_S = 1.0
#: Relative tolerance for a duration or sampling time to be a whole number of ticks.
_GRID_RTOL = 1e-9
#: Pump alarm bit 6 (not operational) as a plain int: the record's alarms leave it out.
_NOT_OPERATIONAL_BIT = int(PumpAlarm.NOT_OPERATIONAL)

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class LoopSettings:
    """How the loop is closed.

    Attributes
    ----------
    link
        "devices" (pump and monitor models) or "ideal" (straight through), see the module
        docstring.
    duration_s
        Simulated time in s; a whole number of the controller's ``ts_s``.
    tick_s
        The loop's tick in s: 1 s (the emulator's), or in the ideal link the controller's
        ``ts_s`` (``None``: 1 s).
    disturbance
        BIS disturbance profile of ``patient_emulator.disturbances`` ("null": none).
    noise
        BIS measurement noise (disabled by default).
    propofol_pump, remifentanil_pump, monitor
        Device configurations (devices link only).
    exchange_syringes
        An operator exchanges a near-empty syringe for a full one (devices link only,
        :class:`patient_emulator.emulator_core.EmulatorSettings`).
    """

    link: LinkMode = "devices"
    duration_s: float = 600.0
    tick_s: float | None = None
    disturbance: str = "null"
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    propofol_pump: PumpConfig = PROPOFOL_PUMP
    remifentanil_pump: PumpConfig = REMIFENTANIL_PUMP
    monitor: MonitorConfig = field(default_factory=MonitorConfig)
    exchange_syringes: bool = False

    def __post_init__(self) -> None:
        if self.link not in LINK_MODES:
            raise ValueError(f"link: unknown {self.link!r}, expected one of {list(LINK_MODES)}")
        if not (math.isfinite(self.duration_s) and self.duration_s > 0.0):
            raise ValueError(f"duration_s: must be finite and > 0 s, got {self.duration_s!r}")
        if self.tick_s is not None:
            if not (math.isfinite(self.tick_s) and self.tick_s > 0.0):
                raise ValueError(f"tick_s: must be finite and > 0 s, got {self.tick_s!r}")
            if self.link == "devices" and self.tick_s != EMULATOR_TICK_S:
                raise ValueError(
                    f"tick_s: the devices link ticks at the emulator's {EMULATOR_TICK_S:g} s "
                    f"(monitor and pumps), got {self.tick_s!r} s"
                )
        if self.disturbance not in PROFILES:
            raise ValueError(
                f"disturbance: unknown profile {self.disturbance!r}, expected one of "
                f"{list(PROFILES)}"
            )

    @property
    def effective_tick_s(self) -> float:
        return EMULATOR_TICK_S if self.tick_s is None else float(self.tick_s)


@dataclass(frozen=True)
class TickRecord:
    """What happened at one tick (t_s); rates in mg/s (propofol), ug/s (remifentanil), uL/h.

    ``delivered_*`` are the means over [t_s - tick, t_s) that produced this state (0 at t = 0);
    ``commanded_*`` are the controller's rates in force from t_s on (its latest output) and
    their pump rates (uL/h, after rounding and the clamp; in the ideal link the exact
    equivalent volume rate). ``diagnostics`` is the controller's, on ticks where it acted.
    In the devices link ``emulator`` and ``supervisor`` are the two cores' own rows of the tick
    (what the two processes of a bus session record), ``None`` in the ideal link.
    """

    t_s: float
    bis_true: float
    bis_measured: float | None
    ce_propofol_ug_ml: float
    cp_propofol_ug_ml: float
    ce_remifentanil_ng_ml: float
    cp_remifentanil_ng_ml: float
    delivered_propofol_mg_s: float
    delivered_remifentanil_ug_s: float
    delivered_propofol_ul_h: float
    delivered_remifentanil_ul_h: float
    commanded_propofol_mg_s: float
    commanded_remifentanil_ug_s: float
    commanded_propofol_ul_h: float
    commanded_remifentanil_ul_h: float
    clamped_propofol: bool
    clamped_remifentanil: bool
    controller_acted: bool
    disturbance_bis: float = 0.0
    noise_bis: float = 0.0
    propofol_pump_alarms: int = 0
    remifentanil_pump_alarms: int = 0
    diagnostics: Diagnostics | None = None
    emulator: EmulatorRecord | None = None
    supervisor: ControllerStep | None = None


_NOT_NUMERIC = ("diagnostics", "emulator", "supervisor")


@dataclass(frozen=True)
class LoopRecord:
    """Every tick of a run, in order (row 0 is t = 0), and what the run was."""

    settings: LoopSettings
    controller_ts_s: float
    ticks: tuple[TickRecord, ...]

    def column(self, name: str) -> FloatArray:
        """One numeric field of every tick as an array (``None`` becomes NaN)."""
        if name not in TickRecord.__dataclass_fields__ or name in _NOT_NUMERIC:
            raise ValueError(f"name: {name!r} is not a numeric field of TickRecord")
        return np.array(
            [math.nan if (v := getattr(r, name)) is None else float(v) for r in self.ticks]
        )

    @property
    def controller_ticks(self) -> tuple[TickRecord, ...]:
        """The ticks where the controller stepped (its k-th step is element k)."""
        return tuple(r for r in self.ticks if r.controller_acted)

    def controller_bis(self) -> FloatArray:
        """The patient's BIS at the controller's sampling instants: element k is the BIS the
        k-th step saw (at t = (k + 1) ts_s), which the metrics stamp k ts_s."""
        return np.array([r.bis_true for r in self.controller_ticks])

    def metrics(self) -> InductionMetrics:
        """Induction metrics of :meth:`controller_bis` (the paper, "Metrics")."""
        return induction_metrics(self.controller_bis(), self.controller_ts_s)


def _whole(name: str, value: float, unit_s: float, unit_name: str) -> int:
    n = round(value / unit_s)
    if n < 1 or not math.isclose(n * unit_s, value, rel_tol=_GRID_RTOL):
        raise ValueError(
            f"{name}: {value!r} s is not a whole number (>= 1) of the {unit_name} {unit_s!r} s"
        )
    return n


def _ul_h(drug_ug_s: float, concentration_ug_ml: float) -> float:
    """The volume rate (uL/h, unrounded) of a drug rate in ug/s."""
    return drug_ug_s * UL_H_PER_ML_S / concentration_ug_ml


class ClosedLoop:
    """One patient, its devices and one controller, advanced tick by tick.

    Parameters
    ----------
    spec
        The patient.
    controller
        A fresh controller (no step taken yet).
    settings
        Link, duration, tick, disturbance, noise and device configurations.
    noise_rng
        The patient's noise stream (e.g. ``patient_emulator.noise.noise_generator``); required
        only if ``settings.noise.enabled``.

    Attributes
    ----------
    emulator, supervisor
        The devices link's :class:`EmulatorCore` and :class:`ControllerCore` (``None`` in the
        ideal link).
    patient
        The patient (the emulator's in the devices link).
    """

    def __init__(
        self,
        spec: PatientSpec,
        controller: Controller,
        settings: LoopSettings | None = None,
        noise_rng: np.random.Generator | None = None,
    ) -> None:
        self.settings = settings or LoopSettings()
        s = self.settings
        if controller.n_steps != 0:
            raise ValueError(f"controller: must be fresh, it has taken {controller.n_steps} steps")
        tick = s.effective_tick_s
        if s.tick_s is not None and s.tick_s not in (EMULATOR_TICK_S, controller.ts_s):
            raise ValueError(
                f"tick_s: must be {EMULATOR_TICK_S:g} s or the controller's ts_s "
                f"{controller.ts_s:g} s, got {s.tick_s!r} s"
            )
        self._every = _whole("controller.ts_s", controller.ts_s, tick, "tick")
        self.n_ticks = _whole("duration_s", s.duration_s, controller.ts_s, "controller's ts_s")
        self.n_ticks *= self._every
        if s.noise.enabled and noise_rng is None:
            raise ValueError("noise_rng: settings.noise is enabled, a generator is needed")
        self.tick_s = tick
        self.controller = controller
        self._n = 0
        self.emulator: EmulatorCore | None = None
        self.supervisor: ControllerCore | None = None
        if s.link == "devices":
            self.emulator = EmulatorCore(
                spec,
                EmulatorSettings(
                    propofol_pump=s.propofol_pump,
                    remifentanil_pump=s.remifentanil_pump,
                    monitor=s.monitor,
                    noise=s.noise,
                    disturbance=s.disturbance,
                    exchange_syringes=s.exchange_syringes,
                ),
                noise_rng if s.noise.enabled else None,
            )
            propofol, remifentanil = (
                PumpSetup(
                    node,
                    c.drug_code,
                    c.concentration_ug_ml,
                    c.max_rate_ul_h,
                    c.cmd_timeout_ms,
                    int(c.fallback),
                )
                for node, c in zip(
                    PUMP_NODE_IDS, (s.propofol_pump, s.remifentanil_pump), strict=True
                )
            )
            self.supervisor = ControllerCore(controller, propofol, remifentanil)
            self._clients = DeviceClients()
            self.patient = self.emulator.patient
            self._records: list[TickRecord] = [self._devices_tick(0.0)]
        else:
            self.patient = Patient(spec, ts_s=tick)
            self._noise = BisNoise(s.noise, noise_rng, tick) if noise_rng is not None else None
            self._disturbance = np.asarray(
                compute_disturbance(np.arange(self.n_ticks + 1) * tick, s.disturbance).bis,
                dtype=float,
            )
            self._rates: Rates = controller.first_rates
            bis = self.patient.bis
            self._records = [self._ideal_record(0.0, bis, bis, self._rates, False, None, 0.0)]

    # ------------------------------------------------------------------------- devices link

    def _devices_tick(self, t: float) -> TickRecord:
        """Tick t of the devices link, in the bus session's order (:mod:`protocols.session`):
        the emulator core's frames reach the controller's device view, the controller core
        answers, its heartbeat and then its commands act on the devices at t."""
        assert self.emulator is not None and self.supervisor is not None
        emulator, clients = self.emulator, self._clients
        if t == 0.0:
            emulator.boot()
        readings = emulator.advance(t)
        for frame in emulator.tick_frames(readings):
            clients.update(frame, t)
        if t == 0.0:  # the controller's boot (SDO checks aside): pre-operational, then start
            for nmt in (NmtCommand.ENTER_PRE_OPERATIONAL, NmtCommand.START):
                for node in DEVICE_NODE_IDS:
                    emulator.nmt_command(node, nmt)
        out = self.supervisor.on_tick(clients.tick_inputs(t))
        for node in out.rereads:  # what the controller process reads over SDO
            config = emulator.pumps[node].config
            values = {name: int(getattr(config, name)) for name in SAFETY_OBJECTS}
            self.supervisor.config_read(t, node, values)
        for nmt, node in out.nmt:  # on the bus they act on arrival, before the ACK's commands
            emulator.nmt_command(node, nmt)
        emulator.heartbeat_received(NODE_CONTROLLER)
        for command in out.commands:
            emulator.apply_command(command.node_id, command)
        e, step = emulator.record(), out.step
        return TickRecord(
            t_s=t,
            bis_true=e.bis_true,
            bis_measured=e.bis_measured,
            ce_propofol_ug_ml=e.ce_propofol_ug_ml,
            cp_propofol_ug_ml=e.cp_propofol_ug_ml,
            ce_remifentanil_ng_ml=e.ce_remifentanil_ng_ml,
            cp_remifentanil_ng_ml=e.cp_remifentanil_ng_ml,
            delivered_propofol_mg_s=e.delivered_propofol_mg_s,
            delivered_remifentanil_ug_s=e.delivered_remifentanil_ug_s,
            delivered_propofol_ul_h=e.delivered_propofol_ml_h * 1000.0,
            delivered_remifentanil_ul_h=e.delivered_remifentanil_ml_h * 1000.0,
            commanded_propofol_mg_s=step.propofol_mg_s,
            commanded_remifentanil_ug_s=step.remifentanil_ug_s,
            commanded_propofol_ul_h=float(step.propofol_rate_ul_h),
            commanded_remifentanil_ul_h=float(step.remifentanil_rate_ul_h),
            clamped_propofol=step.propofol_clamped,
            clamped_remifentanil=step.remifentanil_clamped,
            controller_acted=step.controller_ran,
            disturbance_bis=e.disturbance_bis,
            noise_bis=e.noise_bis,
            propofol_pump_alarms=e.propofol_alarms & ~_NOT_OPERATIONAL_BIT,
            remifentanil_pump_alarms=e.remifentanil_alarms & ~_NOT_OPERATIONAL_BIT,
            diagnostics=out.diagnostics,
            emulator=e,
            supervisor=step,
        )

    # ------------------------------------------------------------------------- ideal link

    def _ideal_record(
        self,
        t_s: float,
        bis_true: float,
        bis_measured: float,
        delivered: Rates,
        acted: bool,
        diagnostics: Diagnostics | None,
        noise: float,
    ) -> TickRecord:
        p, s, rates = self.patient, self.settings, self._rates
        conc = (s.propofol_pump.concentration_ug_ml, s.remifentanil_pump.concentration_ug_ml)
        zero = t_s == 0.0
        return TickRecord(
            t_s=t_s,
            bis_true=bis_true,
            bis_measured=bis_measured,
            ce_propofol_ug_ml=p.ce_propofol_ug_ml,
            cp_propofol_ug_ml=p.cp_propofol_ug_ml,
            ce_remifentanil_ng_ml=p.ce_remifentanil_ng_ml,
            cp_remifentanil_ng_ml=p.cp_remifentanil_ng_ml,
            delivered_propofol_mg_s=0.0 if zero else delivered.propofol_mg_s,
            delivered_remifentanil_ug_s=0.0 if zero else delivered.remifentanil_ug_s,
            delivered_propofol_ul_h=0.0 if zero else _ul_h(delivered.propofol_mg_s * 1e3, conc[0]),
            delivered_remifentanil_ul_h=(
                0.0 if zero else _ul_h(delivered.remifentanil_ug_s, conc[1])
            ),
            commanded_propofol_mg_s=rates.propofol_mg_s,
            commanded_remifentanil_ug_s=rates.remifentanil_ug_s,
            commanded_propofol_ul_h=_ul_h(rates.propofol_mg_s * 1e3, conc[0]),
            commanded_remifentanil_ul_h=_ul_h(rates.remifentanil_ug_s, conc[1]),
            clamped_propofol=False,
            clamped_remifentanil=False,
            controller_acted=acted,
            disturbance_bis=float(self._disturbance[self._n]),
            noise_bis=noise,
            diagnostics=diagnostics,
        )

    def _ideal_tick(self, t: float) -> TickRecord:
        delivered = self._rates
        bis_true = self.patient.step(
            delivered.propofol_mg_s, delivered.remifentanil_ug_s, float(self._disturbance[self._n])
        )
        noise = 0.0 if self._noise is None else self._noise.next()
        bis_measured = min(max(bis_true + noise, 0.0), 100.0)
        acted = self._n % self._every == 0
        diagnostics = None
        if acted:
            out = self.controller.step(bis_measured, t_s=t)
            self._rates, diagnostics = out.rates, out.diagnostics
        return self._ideal_record(t, bis_true, bis_measured, delivered, acted, diagnostics, noise)

    # ------------------------------------------------------------------------- the loop

    @property
    def done(self) -> bool:
        return self._n >= self.n_ticks

    @property
    def records(self) -> tuple[TickRecord, ...]:
        return tuple(self._records)

    def tick(self) -> TickRecord:
        """Advance one tick (the sequence of the module docstring) and return its record."""
        if self.done:
            raise RuntimeError(f"tick: the run is over ({self.n_ticks} ticks)")
        self._n += 1
        t = self._n * self.tick_s
        record = self._devices_tick(t) if self.emulator is not None else self._ideal_tick(t)
        self._records.append(record)
        return record

    def run(self) -> LoopRecord:
        """Tick to the end; the whole record."""
        while not self.done:
            self.tick()
        return LoopRecord(self.settings, self.controller.ts_s, tuple(self._records))


def run_closed_loop(
    spec: PatientSpec,
    controller: Controller,
    settings: LoopSettings | None = None,
    noise_rng: np.random.Generator | None = None,
) -> LoopRecord:
    """Run :class:`ClosedLoop` to the end (see its parameters)."""
    return ClosedLoop(spec, controller, settings, noise_rng).run()
