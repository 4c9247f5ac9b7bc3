"""The emulator's per-tick logic, transport-free: the patient, two syringe pumps, a BIS monitor.

Both the emulator process (``bridge.processes.emulator``, over CAN) and an in-process loop call
the same :class:`EmulatorCore`, so the values that cross the bus are exactly what it returns:
:class:`TickReadings` holds the frame values of :mod:`protocols.frames` (wire integers, E2E
counter 0; the endpoint stamps the counters), and :meth:`EmulatorCore.apply_command` takes a
decoded ``PumpCmd``.

Tick t (whole seconds of simulation time; the contract of the two-process session):

- :meth:`EmulatorCore.advance` to t: each pump advances from t - 1 to t and what it delivered
  over [t - 1, t) (mean drug rates, exact volumes) is the patient's zero-order-hold input; the
  patient steps (plus the BIS disturbance at t); the monitor samples the patient's BIS at t
  (plus the measurement noise drawn for t). At t = 0 nothing advances: the state is zero,
  BIS = E0, and no noise is drawn. The readings are then taken: each pump's queued EMCY, its
  status (published: the one-shot "command rejected" bit is cleared) and volume, and the
  monitor's three frames.
- Commands, NMT, heartbeats and dropped-frame reports then act at t (or at a later time given
  explicitly, in real time), for the interval [t, t + 1); before tick 0 they act at t = 0.
- :meth:`EmulatorCore.record` is the row of tick t, taken after its commands: the state at t,
  what was delivered over [t - 1, t) and the pumps' rates from t on (the reference simulator's
  row convention: state at t, the rates applied from t).

The BIS monitor node has no NMT logic of its own in the model: the core keeps its NMT state
(CiA 301: boot-up -> pre-operational, start, stop, enter pre-operational, resets back to
pre-operational); it samples whatever the state, the node adapter decides what is sent. The
monitor model raises no EMCY.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field

import numpy as np

from patient_emulator.device_faults import DeviceFault
from patient_emulator.disturbances import PROFILES, compute_disturbance
from patient_emulator.models.spec import PatientSpec
from patient_emulator.monitor import Artifact, BisMonitor, BisSample, LeadOff, MonitorConfig
from patient_emulator.noise import BisNoise, NoiseConfig
from patient_emulator.patient import Patient
from patient_emulator.pump import (
    PROPOFOL_PUMP,
    REMIFENTANIL_PUMP,
    CommandResult,
    Delivery,
    PumpConfig,
    SyringePump,
)
from protocols.descriptions import DrugCode
from protocols.errors import TivaHilError
from protocols.frames import (
    NO_VALUE,
    BisProc1,
    BisProc2,
    BisProc3,
    Emcy,
    Frame,
    Heartbeat,
    NmtCommand,
    NmtState,
    PumpCmd,
)
from protocols.frames import PumpStatus as PumpStatusFrame
from protocols.frames import PumpVolume as PumpVolumeFrame
from protocols.ids import NODE_BIS_MONITOR, NODE_PROPOFOL_PUMP, NODE_REMIFENTANIL_PUMP

__all__ = [
    "TICK_S",
    "EmulatorCore",
    "EmulatorRecord",
    "EmulatorSettings",
    "PumpReadings",
    "TickReadings",
]

#: the emulator's simulation tick, s (PROTOCOL.md section 6: one tick is 1 s in lockstep)
TICK_S = 1.0
#: the pump node ids in the order of the readings: propofol, remifentanil
PUMPS = (NODE_PROPOFOL_PUMP, NODE_REMIFENTANIL_PUMP)


class EmulatorError(TivaHilError, ValueError):
    """A call the core refuses (names the field, the limit and the value)."""


@dataclass(frozen=True)
class EmulatorSettings:
    """What the emulator emulates besides the patient.

    Attributes
    ----------
    propofol_pump, remifentanil_pump
        The pumps' object dictionaries (PROTOCOL.md 4.4 defaults).
    monitor
        Nominal SQI and electrode impedance.
    noise
        BIS measurement noise (off by default).
    disturbance
        BIS disturbance profile of :mod:`patient_emulator.disturbances` ("null": none).
    """

    propofol_pump: PumpConfig = PROPOFOL_PUMP
    remifentanil_pump: PumpConfig = REMIFENTANIL_PUMP
    monitor: MonitorConfig = field(default_factory=MonitorConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    disturbance: str = "null"
    #: device faults to inject (:mod:`patient_emulator.device_faults`)
    faults: tuple[DeviceFault, ...] = ()
    #: an operator exchanges a pump's syringe for a full one when its near-empty warning rises
    #: (:meth:`~patient_emulator.pump.SyringePump.exchange_syringe`; a 50 mL syringe does not
    #: last an hour of maintenance at the doses of a heavy patient)
    exchange_syringes: bool = False

    def __post_init__(self) -> None:
        if self.disturbance not in PROFILES:
            raise EmulatorError(
                f"disturbance: unknown profile {self.disturbance!r}, expected one of "
                f"{list(PROFILES)}"
            )
        for name, drug in (
            ("propofol_pump", DrugCode.PROPOFOL),
            ("remifentanil_pump", DrugCode.REMIFENTANIL),
        ):
            config: PumpConfig = getattr(self, name)
            if config.drug_code is not drug:
                raise EmulatorError(
                    f"{name}.drug_code: {int(config.drug_code)} ({config.drug_code.name}), "
                    f"the {name.split('_')[0]} pump holds {drug.name} ({int(drug)})"
                )


@dataclass(frozen=True)
class PumpReadings:
    """One pump's frames of a tick, in sending order: EMCY, PUMP_STATUS, PUMP_VOLUME."""

    emcy: tuple[Emcy, ...]
    status: PumpStatusFrame
    volume: PumpVolumeFrame


@dataclass(frozen=True)
class TickReadings:
    """The device frames of tick ``t_s`` (E2E counters 0: the sender stamps them)."""

    t_s: float
    propofol: PumpReadings
    remifentanil: PumpReadings
    bis_proc1: BisProc1
    bis_proc2: BisProc2
    bis_proc3: BisProc3

    def pump(self, node_id: int) -> PumpReadings:
        """The readings of pump ``node_id`` (0x21 or 0x22)."""
        if node_id == NODE_PROPOFOL_PUMP:
            return self.propofol
        if node_id == NODE_REMIFENTANIL_PUMP:
            return self.remifentanil
        raise EmulatorError(f"node_id: 0x{node_id:02X} is not a pump (0x21 or 0x22)")


@dataclass(frozen=True)
class EmulatorRecord:
    """The emulator's row of tick ``t_s`` (after that tick's commands).

    ``delivered_*`` are means over [t_s - 1, t_s) (0 at t = 0); ``*_rate_ul_h`` and the pump
    states are those in force from t_s on; ``bis_measured`` is the monitor's reported value
    (None when it marks BIS invalid). In real time, where inputs act at their arrival time
    (after t_s), the infused volumes include what was delivered up to the latest input.
    """

    t_s: float
    bis_true: float
    disturbance_bis: float
    noise_bis: float
    bis_measured: float | None
    sqi_pct: float
    bis_valid: bool
    ce_propofol_ug_ml: float
    cp_propofol_ug_ml: float
    ce_remifentanil_ng_ml: float
    cp_remifentanil_ng_ml: float
    delivered_propofol_mg_s: float
    delivered_remifentanil_ug_s: float
    delivered_propofol_ml_h: float
    delivered_remifentanil_ml_h: float
    propofol_rate_ul_h: int
    remifentanil_rate_ul_h: int
    propofol_state: str
    remifentanil_state: str
    propofol_alarms: int
    remifentanil_alarms: int
    propofol_nmt: str
    remifentanil_nmt: str
    monitor_nmt: str
    propofol_infused_ul: float
    remifentanil_infused_ul: float

    #: the record described once: the CSV row is every field in order, the session recording
    #: logs these (field, unit, entity path, how: "scalar", "state" or "alarms"; uL as mL)
    ENTITIES = (
        ("bis_true", "", "bis/true", "scalar"),
        ("bis_measured", "", "monitor/bis", "scalar"),
        ("sqi_pct", "%", "monitor/sqi_pct", "scalar"),
        ("bis_valid", "", "monitor/bis_valid", "scalar"),
        ("ce_propofol_ug_ml", "ug/mL", "patient/propofol/ce_ug_ml", "scalar"),
        ("cp_propofol_ug_ml", "ug/mL", "patient/propofol/cp_ug_ml", "scalar"),
        ("ce_remifentanil_ng_ml", "ng/mL", "patient/remifentanil/ce_ng_ml", "scalar"),
        ("cp_remifentanil_ng_ml", "ng/mL", "patient/remifentanil/cp_ng_ml", "scalar"),
        ("delivered_propofol_mg_s", "mg/s", "rates/propofol/delivered_mg_s", "scalar"),
        ("delivered_remifentanil_ug_s", "ug/s", "rates/remifentanil/delivered_ug_s", "scalar"),
        ("delivered_propofol_ml_h", "mL/h", "pumps/propofol/delivered_ml_h", "scalar"),
        ("delivered_remifentanil_ml_h", "mL/h", "pumps/remifentanil/delivered_ml_h", "scalar"),
        ("propofol_state", "", "pumps/propofol/state", "state"),
        ("remifentanil_state", "", "pumps/remifentanil/state", "state"),
        ("propofol_alarms", "", "pumps/propofol/alarms", "alarms"),
        ("remifentanil_alarms", "", "pumps/remifentanil/alarms", "alarms"),
        ("propofol_infused_ul", "uL", "pumps/propofol/volume_infused_ml", "scalar"),
        ("remifentanil_infused_ul", "uL", "pumps/remifentanil/volume_infused_ml", "scalar"),
    )


def _monitor_frames(sample: BisSample) -> tuple[BisProc1, BisProc2, BisProc3]:
    p1 = BisProc1.from_physical(sample.bis, sample.sqi_pct, sample.suppression_ratio_pct)
    p2 = BisProc2.from_physical(sample.emg_db, sample.sef95_hz, sample.total_power_db)
    impedance = NO_VALUE if sample.impedance_ohm is None else sample.impedance_ohm
    p3 = BisProc3(sample.flags, sample.burst_count_per_min, impedance)
    return p1, p2, p3


@functools.cache
def _heartbeat(node_id: int, state: NmtState) -> Heartbeat:
    """The heartbeat of a node in a state (a frozen value: one per node and state)."""
    return Heartbeat(node_id, state)


_EMPTY = Delivery(0.0, 0.0, 0.0, 0.0)


class EmulatorCore:
    """The patient and its devices, advanced tick by tick (see the module docstring).

    Parameters
    ----------
    spec
        The patient.
    settings
        Pumps, monitor, noise and disturbance.
    noise_rng
        The patient's noise stream (``patient_emulator.noise.noise_generator``); required only
        if ``settings.noise.enabled``.
    """

    def __init__(
        self,
        spec: PatientSpec,
        settings: EmulatorSettings | None = None,
        noise_rng: np.random.Generator | None = None,
    ) -> None:
        self.settings = settings or EmulatorSettings()
        s = self.settings
        if s.noise.enabled and noise_rng is None:
            raise EmulatorError("noise_rng: settings.noise is enabled, a generator is needed")
        self.patient = Patient(spec, ts_s=TICK_S)
        self.pumps: dict[int, SyringePump] = {
            NODE_PROPOFOL_PUMP: SyringePump(s.propofol_pump, 0.0),
            NODE_REMIFENTANIL_PUMP: SyringePump(s.remifentanil_pump, 0.0),
        }
        self.monitor = BisMonitor(s.monitor, 0.0)
        #: syringes exchanged per pump node (``settings.exchange_syringes``)
        self.syringe_exchanges: dict[int, int] = dict.fromkeys(self.pumps, 0)
        for fault in s.faults:
            if fault.kind == "sqi":
                self.monitor.inject(Artifact(fault.start_s, fault.end_s, sqi_pct=5.0))
            elif fault.kind == "artefact":
                self.monitor.inject(Artifact(fault.start_s, fault.end_s, 40.0, 25.0))
            elif fault.kind == "lead-off":
                self.monitor.inject(LeadOff(fault.start_s, fault.end_s))
        self._noise = BisNoise(s.noise, noise_rng, TICK_S) if noise_rng is not None else None
        self._monitor_nmt = NmtState.BOOTUP
        self._t_s: float | None = None
        self._deliveries = (_EMPTY, _EMPTY)
        #: the patient's input of the latest tick: propofol mg/s, remifentanil ug/s (the
        #: deliveries' means, computed once)
        self._delivered = (_EMPTY.mean_drug_rate_mg_s, _EMPTY.mean_drug_rate_ug_s)
        self._sample: BisSample | None = None
        self._disturbance_bis = 0.0
        self._noise_bis = 0.0

    # ------------------------------------------------------------------------------ state

    @property
    def t_s(self) -> float | None:
        """The simulation time of the latest tick, s (None before the first)."""
        return self._t_s

    def _now(self, t_s: float | None) -> float:
        """The time an input acts at: ``t_s``, by default the latest tick (0 before tick 0)."""
        tick = 0.0 if self._t_s is None else self._t_s
        if t_s is None:
            return tick
        if not (math.isfinite(t_s) and t_s >= tick):
            raise EmulatorError(f"t_s: {t_s!r} is before the latest tick {tick} s")
        return float(t_s)

    def _pump(self, node_id: int) -> SyringePump:
        try:
            return self.pumps[node_id]
        except KeyError:
            raise EmulatorError(f"node_id: 0x{node_id:02X} is not a pump (0x21 or 0x22)") from None

    def nmt_state(self, node_id: int) -> NmtState:
        """The NMT state of node ``node_id`` (a pump or the monitor)."""
        if node_id == NODE_BIS_MONITOR:
            return self._monitor_nmt
        return self._pump(node_id).nmt_state

    # ------------------------------------------------------------------------------ the tick

    def boot(self) -> None:
        """Power-on: every node ends its initialisation (BOOTUP -> PRE_OPERATIONAL) at t = 0."""
        for pump in self.pumps.values():
            pump.boot(0.0)
        self._monitor_nmt = NmtState.PRE_OPERATIONAL

    def advance(self, t_s: float) -> TickReadings:
        """Tick ``t_s``: 0 first, then one :data:`TICK_S` after the previous tick."""
        expected = 0.0 if self._t_s is None else self._t_s + TICK_S
        if t_s != expected:
            raise EmulatorError(f"t_s: {t_s!r} is not the next tick, expected {expected} s")
        self._t_s = t = float(t_s)
        bis = self.patient.bis
        s = self.settings
        if t > 0.0:
            dp = self.pumps[NODE_PROPOFOL_PUMP].advance(t)
            dr = self.pumps[NODE_REMIFENTANIL_PUMP].advance(t)
            self._deliveries = (dp, dr)
            self._delivered = (dp.mean_drug_rate_mg_s, dr.mean_drug_rate_ug_s)
            profile = s.disturbance
            self._disturbance_bis = (
                0.0  # the "null" profile, without numpy on a scalar every tick
                if profile == "null"
                else float(compute_disturbance(t, profile).bis)  # type: ignore[arg-type]
            )
            bis = self.patient.step(*self._delivered, self._disturbance_bis)
            self._noise_bis = 0.0 if self._noise is None else self._noise.next()
        if s.faults:
            self._device_faults(t)
        if s.exchange_syringes:
            self._operator(t)
        self._sample = self.monitor.sample(t, bis + self._noise_bis)
        p1, p2, p3 = _monitor_frames(self._sample)
        return TickReadings(
            t_s=t,
            propofol=self._readings(NODE_PROPOFOL_PUMP, t),
            remifentanil=self._readings(NODE_REMIFENTANIL_PUMP, t),
            bis_proc1=p1,
            bis_proc2=p2,
            bis_proc3=p3,
        )

    def _operator(self, t: float) -> None:
        """The operator's actions at tick ``t``: a near-empty syringe exchanged for a full one
        (``settings.exchange_syringes``), counted in :attr:`syringe_exchanges`."""
        for node_id, pump in self.pumps.items():
            if pump.remaining_ul <= pump.config.near_empty_threshold_ul and pump.remaining_ul > 0:
                pump.exchange_syringe(t)
                self.syringe_exchanges[node_id] += 1

    def _device_faults(self, t: float) -> None:
        """The pump faults that start or end at tick ``t`` (the monitor's are its own)."""
        for fault in self.settings.faults:
            pump = self.pumps[fault.node_id]
            if fault.kind == "occlusion" and t in (fault.start_s, fault.end_s):
                pump.set_occlusion(t, t == fault.start_s)
            elif fault.kind == "empty" and t == fault.start_s:
                pump.drain(t, 0.0)

    def _monitor_silent(self, t: float) -> bool:
        return any(
            f.kind == "monitor-silent" and f.start_s <= t < f.end_s for f in self.settings.faults
        )

    def tick_frames(self, readings: TickReadings) -> tuple[Frame, ...]:
        """The frames the nodes send at the tick of ``readings``, after SIM_CLOCK, in the
        order of the session contract (:mod:`protocols.session`, step 3): for each pump its
        EMCY frames, PUMP_STATUS and PUMP_VOLUME, then the monitor's BIS_PROC1..3, then the
        heartbeats of both pumps and the monitor. A node in NMT Stopped sends its heartbeat
        (and a pump its EMCY frames) only. The emulator process sends these frames on the bus;
        the in-process loop hands them to the controller's device view."""
        frames: list[Frame] = []
        heartbeats: list[Frame] = []
        for node in PUMPS:
            pump = readings.pump(node)
            state = self.pumps[node].nmt_state
            frames += pump.emcy
            if state is not NmtState.STOPPED:
                frames += (pump.status, pump.volume)
            heartbeats.append(_heartbeat(node, state))
        monitor = self._monitor_nmt
        if monitor is not NmtState.STOPPED and not (
            self.settings.faults and self._monitor_silent(readings.t_s)
        ):
            frames += (readings.bis_proc1, readings.bis_proc2, readings.bis_proc3)
        heartbeats.append(_heartbeat(NODE_BIS_MONITOR, monitor))
        return (*frames, *heartbeats)

    def _readings(self, node_id: int, t: float) -> PumpReadings:
        pump = self.pumps[node_id]
        events = pump.take_emcy()
        emcy = (
            tuple(Emcy(node_id, int(e.code), int(e.error_register)) for e in events)
            if events
            else ()
        )
        status = pump.publish_status(t)
        volume = pump.volume
        return PumpReadings(
            emcy=emcy,
            status=PumpStatusFrame(
                node_id, status.state, status.alarms, status.rate_ul_h, status.cmd_seq_ack
            ),
            volume=PumpVolumeFrame(
                node_id,
                min(volume.volume_infused_ul, 0xFFFF_FFFF),
                min(volume.syringe_remaining_x10_ml, NO_VALUE - 1),
            ),
        )

    # ------------------------------------------------------------------------------ inputs

    def apply_command(
        self, node_id: int, command: PumpCmd, t_s: float | None = None
    ) -> CommandResult:
        """A PUMP_CMD that passed E2E reaches pump ``node_id`` at ``t_s`` (default: the tick)."""
        if command.node_id != node_id:
            raise EmulatorError(
                f"command.node_id: 0x{command.node_id:02X} is not the pump 0x{node_id:02X}"
            )
        return self._pump(node_id).handle_command(
            self._now(t_s), command.command, command.cmd_seq, command.argument
        )

    def report_dropped_frame(self, node_id: int, t_s: float | None = None) -> None:
        """A PUMP_CMD for pump ``node_id`` was dropped (E2E or a bad field)."""
        self._pump(node_id).report_dropped_frame(self._now(t_s))

    def nmt_command(self, node_id: int, command: NmtCommand, t_s: float | None = None) -> NmtState:
        """An NMT command reaches node ``node_id``; returns its new NMT state."""
        t = self._now(t_s)
        if node_id != NODE_BIS_MONITOR:
            return self._pump(node_id).nmt_command(t, command)
        if self._monitor_nmt is NmtState.BOOTUP:
            return self._monitor_nmt
        self._monitor_nmt = {
            NmtCommand.START: NmtState.OPERATIONAL,
            NmtCommand.STOP: NmtState.STOPPED,
        }.get(NmtCommand(command), NmtState.PRE_OPERATIONAL)
        return self._monitor_nmt

    def heartbeat_received(self, producer_id: int, t_s: float | None = None) -> None:
        """A heartbeat of node ``producer_id`` arrived: the pumps that consume it (0x1016:1)
        take note."""
        t = self._now(t_s)
        for pump in self.pumps.values():
            if pump.config.heartbeat_producer_id == producer_id:
                pump.heartbeat_received(t)

    def heartbeat_silent(self, producer_id: int, t_s: float | None = None) -> None:
        """Node ``producer_id``'s heartbeat is overdue on the wall clock (the simulation clock
        waits for it in lockstep): the pumps that consume it lose it now."""
        t = self._now(t_s)
        for pump in self.pumps.values():
            if pump.config.heartbeat_producer_id == producer_id:
                pump.heartbeat_silent(t)

    def reconfigure(self, node_id: int, config: PumpConfig, t_s: float | None = None) -> None:
        """New object dictionary values for pump ``node_id`` (SDO writes; not in OPERATIONAL)."""
        self._pump(node_id).reconfigure(self._now(t_s), config)

    # ------------------------------------------------------------------------------ record

    def record(self) -> EmulatorRecord:
        """The row of the latest tick (see :class:`EmulatorRecord`)."""
        if self._t_s is None or self._sample is None:
            raise EmulatorError("t_s: no tick yet, call advance(0.0) first")
        p, sample = self.patient, self._sample
        pp, pr = self.pumps[NODE_PROPOFOL_PUMP], self.pumps[NODE_REMIFENTANIL_PUMP]
        dp, dr = self._deliveries
        return EmulatorRecord(
            t_s=self._t_s,
            bis_true=p.bis,
            disturbance_bis=self._disturbance_bis,
            noise_bis=self._noise_bis,
            bis_measured=sample.bis,
            sqi_pct=sample.sqi_pct,
            bis_valid=sample.bis_valid,
            ce_propofol_ug_ml=p.ce_propofol_ug_ml,
            cp_propofol_ug_ml=p.cp_propofol_ug_ml,
            ce_remifentanil_ng_ml=p.ce_remifentanil_ng_ml,
            cp_remifentanil_ng_ml=p.cp_remifentanil_ng_ml,
            delivered_propofol_mg_s=self._delivered[0],
            delivered_remifentanil_ug_s=self._delivered[1],
            delivered_propofol_ml_h=dp.mean_rate_ul_h / 1000.0,
            delivered_remifentanil_ml_h=dr.mean_rate_ul_h / 1000.0,
            propofol_rate_ul_h=pp.rate_ul_h,
            remifentanil_rate_ul_h=pr.rate_ul_h,
            # (``_name_``: the member's name, without the lookup of enum's ``name`` property)
            propofol_state=pp.state._name_,
            remifentanil_state=pr.state._name_,
            propofol_alarms=int(pp.alarms),
            remifentanil_alarms=int(pr.alarms),
            propofol_nmt=pp.nmt_state._name_,
            remifentanil_nmt=pr.nmt_state._name_,
            monitor_nmt=self._monitor_nmt._name_,
            propofol_infused_ul=pp.infused_ul,
            remifentanil_infused_ul=pr.infused_ul,
        )


#: CSV columns of :class:`EmulatorRecord`, in order
RECORD_FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(EmulatorRecord))
