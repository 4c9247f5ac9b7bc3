"""The controller side of one lockstep tick, transport-free: a controller plus its safety
supervisor (PROTOCOL.md sections 4 and 5, :mod:`protocols.session`).

:class:`ControllerCore` is what both the bus process (:mod:`bridge.processes.controller`) and the
in-process closed loop call: it takes what the controller knows at tick t (:class:`TickInputs`:
the latest frames received from the pumps and the monitor, as wire values) and returns the
PUMP_CMD frames and the controller's own EMCY frames of that tick (:class:`TickOutput`), plus one
per-step record (:class:`ControllerStep`). It keeps no clock: ``t_s`` is simulation time.

Rules, tick by tick:

* t = 0 (the first tick): SET_RATE to the controller's first rates, then RUN, on both pumps.
* The controller runs at every tick t > 0 that is a multiple of its sampling time (PID every
  tick, the MPCs at even t), on the latest BIS. The BIS is *usable* when the latest BIS_PROC1
  carries a value, the latest BIS_PROC3 says "BIS valid" and no lead off, and the BIS_PROC1 is
  at most :data:`BIS_STALE_AFTER_S` old. Otherwise the controller gets ``None`` (it holds) and
  the supervisor never lets a rate increase, whatever the controller returned; the first tick
  of such an episode raises EMCY 0xFF10 (once per episode), the first usable BIS after it sends
  the EMCY error reset (0x0000).
* Rates: mg/s and ug/s become uL/h through :func:`protocols.units.ul_h_from_mg_s` and
  :func:`~protocols.units.ul_h_from_ug_s` (nearest 1 uL/h), clamped to the pump's maximum
  (object 0x2003 read over SDO). 6.67 mg/s at 20 mg/mL is 1 200 600 uL/h > 1 200 000 uL/h: the
  command is 1 200 000 and the step records the clamp.
* Pump alarm (State ALARM in the latest PUMP_STATUS): reported (an event), not fought: that pump
  gets KEEPALIVE only, no SET_RATE, RUN or CLEAR_ALARM. New alarm bits, a CmdSeqAck that does
  not follow the commands, and every device EMCY are events too.
* Commands: SET_RATE (a new CmdSeq) when the pump's rate changes, else KEEPALIVE (the current
  CmdSeq), so every pump gets at least one PUMP_CMD per tick. The frames carry E2E counter 0:
  the transport stamps the counter.
"""

from __future__ import annotations

import csv
import dataclasses
import enum
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Final

from controllers.base import Controller, Diagnostics
from controllers.safety import SAFETY_OBJECTS, SafetyFinding, SafetyKind, SafetyMonitor
from protocols.descriptions import PUMP_DRUGS, DrugCode
from protocols.frames import (
    BisFlags,
    BisProc1,
    BisProc3,
    Emcy,
    EmcyCode,
    ErrorRegister,
    NmtCommand,
    NmtState,
    PumpAlarm,
    PumpCmd,
    PumpCommand,
    PumpState,
    PumpStatus,
    PumpVolume,
)
from protocols.ids import NODE_CONTROLLER, NODE_PROPOFOL_PUMP, NODE_REMIFENTANIL_PUMP
from protocols.secoc import REASONS, SECURITY_EMCY
from protocols.units import ul_h_from_mg_s, ul_h_from_ug_s

__all__ = [
    "BIS_STALE_AFTER_S",
    "STEP_COLUMNS",
    "ControllerCore",
    "ControllerStep",
    "PumpObservation",
    "PumpSetup",
    "StepRecorder",
    "SupervisorEvent",
    "SupervisorEventKind",
    "TickInputs",
    "TickOutput",
]

#: a BIS older than this is stale (PROTOCOL.md section 5), s
BIS_STALE_AFTER_S: Final = 2.0
_CMD_SEQ_MODULO: Final = 256
_NO_ALARM: Final = PumpAlarm(0)
# the bits tested every tick, as plain ints (no IntFlag arithmetic on the hot path)
_IGNORED_BITS: Final = int(PumpAlarm.SILENCED)
_IGNORED_BITS_AT_BOOT: Final = int(PumpAlarm.SILENCED | PumpAlarm.NOT_OPERATIONAL)
_BIS_VALID_BIT: Final = int(BisFlags.BIS_VALID)
_LEAD_OFF_BIT: Final = int(BisFlags.LEAD_OFF)


@dataclass(frozen=True)
class PumpSetup:
    """What the controller knows of one pump before it doses (told, then checked over SDO).

    Attributes
    ----------
    node_id
        0x21 (propofol) or 0x22 (remifentanil).
    drug_code
        Object 0x2000.
    concentration_ug_ml
        Object 0x2001, ug/mL.
    max_rate_ul_h
        Object 0x2003, uL/h.
    """

    node_id: int
    drug_code: DrugCode
    concentration_ug_ml: int
    max_rate_ul_h: int
    cmd_timeout_ms: int | None = None
    fallback: int | None = None

    def safety_objects(self) -> dict[str, int]:
        """The safety objects the safety monitor re-reads and compares (those known)."""
        return {
            name: int(value)
            for name in SAFETY_OBJECTS
            if (value := getattr(self, name)) is not None
        }

    def __post_init__(self) -> None:
        expected = PUMP_DRUGS.get(self.node_id)
        if expected is None:
            raise ValueError(
                f"node_id: 0x{self.node_id:02X} is not a pump, must be 0x{NODE_PROPOFOL_PUMP:02X} "
                f"or 0x{NODE_REMIFENTANIL_PUMP:02X}"
            )
        if DrugCode(self.drug_code) is not expected[0]:
            raise ValueError(
                f"drug_code: pump 0x{self.node_id:02X} carries {expected[0].name}, "
                f"got {DrugCode(self.drug_code).name}"
            )
        for name in ("concentration_ug_ml", "max_rate_ul_h"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise ValueError(f"{name}: must be an integer > 0, got {value!r}")


@dataclass(frozen=True)
class PumpObservation:
    """The latest frames received from one pump (``None``: none yet)."""

    status: PumpStatus | None = None
    volume: PumpVolume | None = None


_NO_OBSERVATION: Final = PumpObservation()


@dataclass(frozen=True)
class TickInputs:
    """What the controller knows at tick ``t_s``: the latest frames of every device.

    Attributes
    ----------
    t_s
        Simulation time of the tick, s (whole seconds in lockstep).
    bis1
        The latest BIS_PROC1 received, or ``None``.
    bis1_received_t_s
        Simulation time at which it was received, s (its age is ``t_s - bis1_received_t_s``).
    bis3
        The latest BIS_PROC3 received (flags), or ``None``.
    pumps
        Per pump node id, its latest PUMP_STATUS and PUMP_VOLUME.
    emcy
        EMCY frames received from the devices since the previous tick, in arrival order.
    """

    t_s: float
    bis1: BisProc1 | None
    bis1_received_t_s: float | None
    bis3: BisProc3 | None
    pumps: Mapping[int, PumpObservation]
    emcy: tuple[Emcy, ...] = ()
    #: the NMT state of each device's latest heartbeat
    nmt: Mapping[int, NmtState] = dataclasses.field(default_factory=dict)


class SupervisorEventKind(enum.Enum):
    BOOT = "boot"
    BIS_HOLD = "bis-hold"
    BIS_RECOVERED = "bis-recovered"
    RATE_CLAMPED = "rate-clamped"
    PUMP_ALARM = "pump-alarm"
    PUMP_ALARM_CLEARED = "pump-alarm-cleared"
    COMMAND_NOT_ACKNOWLEDGED = "command-not-acknowledged"
    DEVICE_EMCY = "device-emcy"
    #: a device refused frames that failed the secure profile's authentication (EMCY 0xFF20)
    SECURITY_REFUSED = "security-refused"
    CONTROLLER = "controller"
    SAFETY_RATE_MISMATCH = SafetyKind.RATE_MISMATCH.value
    SAFETY_FOREIGN_COMMAND = SafetyKind.FOREIGN_COMMAND.value
    SAFETY_NMT_CHANGE = SafetyKind.NMT_CHANGE.value
    SAFETY_CONFIG_CHANGE = SafetyKind.CONFIG_CHANGE.value
    SAFETY_STOP = "safety-stop"
    #: the safety objects could not be re-read (no answer, a confused transfer): tried again
    REREAD_FAILED = "reread-failed"


@dataclass(frozen=True)
class SupervisorEvent:
    """Something the session record must show (t_s in s of simulation time)."""

    t_s: float
    kind: SupervisorEventKind
    node_id: int
    message: str


@dataclass(frozen=True)
class ControllerStep:
    """The controller side of one tick (one CSV row; ``None`` is an empty cell).

    Rates: ``*_mg_s`` / ``*_ug_s`` are what the controller asked for (held on a stale or invalid
    BIS), ``*_rate_ul_h`` what was commanded (after the clamp to the pump maximum). ``bis`` is
    the latest BIS received (``bis_usable`` says whether it could be used), the pump states
    those of their latest PUMP_STATUS. The diagnostics (``model_index`` to ``fallback``) are
    those of the controller's latest step: ``controller_ran`` says whether it ran at this tick.
    """

    t_s: float
    bis: float | None
    bis_age_s: float | None
    bis_usable: bool
    hold: bool
    controller_ran: bool
    propofol_mg_s: float
    remifentanil_ug_s: float
    propofol_rate_ul_h: int
    remifentanil_rate_ul_h: int
    propofol_clamped: bool
    remifentanil_clamped: bool
    propofol_state: str | None
    remifentanil_state: str | None
    model_index: int | None = None
    theta_c50p_ug_ml: float | None = None
    theta_c50r_ng_ml: float | None = None
    theta_gamma: float | None = None
    bis_filtered: float | None = None
    y_ref: float | None = None
    solver_status: str | None = None
    solve_time_s: float | None = None
    fallback: str | None = None

    #: the record described once: the CSV row is every field in order, the session recording
    #: logs these (field, unit, entity path, how; uL/h as mL/h, s as ms on the ticks it ran)
    ENTITIES = (
        ("bis", "", "bis/measured", "scalar"),
        ("propofol_mg_s", "mg/s", "rates/propofol/commanded_mg_s", "scalar"),
        ("remifentanil_ug_s", "ug/s", "rates/remifentanil/commanded_ug_s", "scalar"),
        ("propofol_rate_ul_h", "uL/h", "pumps/propofol/commanded_ml_h", "scalar"),
        ("remifentanil_rate_ul_h", "uL/h", "pumps/remifentanil/commanded_ml_h", "scalar"),
        ("model_index", "", "mmpc/model_index", "scalar"),
        ("theta_c50p_ug_ml", "ug/mL", "theta/c50p_ug_ml/estimate", "scalar"),
        ("theta_c50r_ng_ml", "ng/mL", "theta/c50r_ng_ml/estimate", "scalar"),
        ("theta_gamma", "", "theta/gamma/estimate", "scalar"),
        ("bis_filtered", "", "bis/filtered", "scalar"),
        ("y_ref", "", "bis/reference", "scalar"),
        ("solver_status", "", "controller/solver_status", "state"),
        ("solve_time_s", "s", "controller/step_time_ms", "scalar"),
    )


#: the CSV columns of :class:`ControllerStep`, in order
STEP_COLUMNS: Final = tuple(f.name for f in dataclasses.fields(ControllerStep))


@dataclass(frozen=True)
class TickOutput:
    """What the controller sends at one tick, and its record.

    ``diagnostics`` is the controller's own output of this tick (with what the step row does
    not hold: predicted BIS, MMPC criterion), ``None`` on ticks where it did not run.
    """

    commands: tuple[PumpCmd, ...]
    emcy: tuple[Emcy, ...]
    step: ControllerStep
    events: tuple[SupervisorEvent, ...]
    diagnostics: Diagnostics | None = None
    #: the pumps whose safety objects the owner is to re-read now
    #: (:meth:`ControllerCore.config_read`)
    rereads: tuple[int, ...] = ()
    #: NMT commands to send now, before the PUMP_CMD frames: (command, node id)
    nmt: tuple[tuple[NmtCommand, int], ...] = ()


@dataclass
class _PumpTrack:
    setup: PumpSetup
    cmd_seq: int = 0
    rate_ul_h: int | None = None  # last commanded
    expected_ack: int | None = None  # CmdSeq of the last SET_RATE/RUN sent
    alarms: PumpAlarm = _NO_ALARM
    in_alarm: bool = False
    clamped: bool = False
    ack_reported: bool = False
    safety_stopped: bool = False  # latched by a safety event of this pump
    stop_sent: bool = False

    def next_seq(self) -> int:
        self.cmd_seq = (self.cmd_seq + 1) % _CMD_SEQ_MODULO
        return self.cmd_seq


def _held(diagnostics: Diagnostics | None) -> dict[str, object]:
    if diagnostics is None:
        return {}
    theta = diagnostics.theta
    return {
        "model_index": diagnostics.model_index,
        "theta_c50p_ug_ml": None if theta is None else theta[0],
        "theta_c50r_ng_ml": None if theta is None else theta[1],
        "theta_gamma": None if theta is None else theta[2],
        "bis_filtered": diagnostics.bis_filtered,
        "y_ref": diagnostics.y_ref,
        "solver_status": diagnostics.solver_status,
        "solve_time_s": diagnostics.solve_time_s,
        "fallback": diagnostics.fallback.value,
    }


class ControllerCore:
    """A controller and its safety supervisor, one call per tick (see the module docstring).

    Parameters
    ----------
    controller
        A fresh controller (:func:`controllers.registry.make_controller`).
    propofol, remifentanil
        The two pumps as checked over SDO.
    stale_after_s
        A BIS older than this is not used, s.
    """

    def __init__(
        self,
        controller: Controller,
        propofol: PumpSetup,
        remifentanil: PumpSetup,
        stale_after_s: float = BIS_STALE_AFTER_S,
    ) -> None:
        if propofol.node_id != NODE_PROPOFOL_PUMP or remifentanil.node_id != NODE_REMIFENTANIL_PUMP:
            raise ValueError(
                f"propofol, remifentanil: expected the pumps 0x{NODE_PROPOFOL_PUMP:02X} and "
                f"0x{NODE_REMIFENTANIL_PUMP:02X}, got 0x{propofol.node_id:02X} and "
                f"0x{remifentanil.node_id:02X}"
            )
        if not (math.isfinite(stale_after_s) and stale_after_s >= 0.0):
            raise ValueError(f"stale_after_s: must be finite and >= 0 s, got {stale_after_s!r}")
        self.controller = controller
        self.stale_after_s = float(stale_after_s)
        self._pumps = {p.node_id: _PumpTrack(p) for p in (propofol, remifentanil)}
        self._rates = controller.first_rates
        self._last_t_s: float | None = None
        self._holding = False
        self._diagnostics: Diagnostics | None = None
        self._held_fields = _held(None)  # the step row's fields of the latest diagnostics
        self.safety = SafetyMonitor(
            {p.node_id: p.safety_objects() for p in (propofol, remifentanil)}
        )
        self._findings: list[SafetyFinding] = []  # from the owner's re-reads, for the next tick
        #: a safety event happened: no rate is ever increased again
        self.safe_mode = False

    def config_read(self, t_s: float, node_id: int, values: Mapping[str, int]) -> None:
        """The owner re-read pump ``node_id``'s safety objects (asked by ``rereads``); a change
        is acted on at the next tick."""
        self._findings += self.safety.config_read(t_s, node_id, values)

    @property
    def holding(self) -> bool:
        """True during a stale or invalid BIS episode."""
        return self._holding

    def bis_usable(self, inputs: TickInputs) -> tuple[float | None, float | None]:
        """The BIS the controller may use at this tick (``None`` if not) and its age in s."""
        bis1, received = inputs.bis1, inputs.bis1_received_t_s
        if bis1 is None or received is None:
            return None, None
        age_s = inputs.t_s - received
        flags = inputs.bis3.flags if inputs.bis3 is not None else None
        valid = (
            bis1.bis is not None
            and flags is not None
            and int(flags) & _BIS_VALID_BIT != 0
            and int(flags) & _LEAD_OFF_BIT == 0
        )
        if not valid or age_s > self.stale_after_s:
            return None, age_s
        return bis1.bis, age_s

    def on_tick(self, inputs: TickInputs) -> TickOutput:
        """Take the inputs of tick ``inputs.t_s`` and return its commands and record.

        Raises
        ------
        ValueError
            ``inputs.t_s`` does not increase, or is not finite.
        """
        t = float(inputs.t_s)
        if not math.isfinite(t) or (self._last_t_s is not None and t <= self._last_t_s):
            raise ValueError(
                f"t_s: {t!r} s must be finite and after the previous {self._last_t_s} s"
            )
        first = self._last_t_s is None
        self._last_t_s = t
        events: list[SupervisorEvent] = []
        emcy: list[Emcy] = []
        for frame in inputs.emcy:
            if frame.error_code == EmcyCode.SECURITY_REFUSED:
                cob_id, reason, count = SECURITY_EMCY.unpack_from(frame.manufacturer)
                events.append(
                    SupervisorEvent(
                        t,
                        SupervisorEventKind.SECURITY_REFUSED,
                        frame.node_id,
                        f"EMCY 0xFF20: refused frames on 0x{cob_id:03X} "
                        f"({REASONS.get(reason, f'reason {reason}')}), "
                        f"{count} since the previous report",
                    )
                )
                continue
            events.append(
                SupervisorEvent(
                    t,
                    SupervisorEventKind.DEVICE_EMCY,
                    frame.node_id,
                    f"EMCY 0x{frame.error_code:04X} (error register 0x{frame.error_register:02X})",
                )
            )
        for node_id, track in self._pumps.items():
            observation = inputs.pumps.get(node_id, _NO_OBSERVATION)
            self._watch_pump(t, track, observation.status, events, first)
        nmt: list[tuple[NmtCommand, int]] = []
        if not first:
            statuses = {n: o.status for n, o in inputs.pumps.items()}
            findings, self._findings = self._findings, []
            findings += self.safety.check(t, statuses, inputs.nmt)
            for finding in findings:
                self._safety_event(t, finding, events, nmt)

        bis, age_s = self.bis_usable(inputs)
        usable = bis is not None
        ran = False
        if not first and self._is_due(t):
            out = self.controller.step(bis, t)
            ran = True
            self._diagnostics = out.diagnostics
            self._held_fields = _held(out.diagnostics)
            for e in out.diagnostics.events:
                events.append(
                    SupervisorEvent(
                        t,
                        SupervisorEventKind.CONTROLLER,
                        NODE_CONTROLLER,
                        f"{e.kind.value}: {e.message}",
                    )
                )
            rates = out.rates
            if not usable:  # never increase on a stale or invalid BIS
                rates = dataclasses.replace(
                    rates,
                    propofol_mg_s=min(rates.propofol_mg_s, self._rates.propofol_mg_s),
                    remifentanil_ug_s=min(rates.remifentanil_ug_s, self._rates.remifentanil_ug_s),
                )
            self._rates = rates
        if not first:
            self._supervise_bis(t, usable, inputs, age_s, emcy, events)

        commands: list[PumpCmd] = []
        targets = {
            NODE_PROPOFOL_PUMP: ul_h_from_mg_s(
                self._rates.propofol_mg_s, self._pumps[NODE_PROPOFOL_PUMP].setup.concentration_ug_ml
            ),
            NODE_REMIFENTANIL_PUMP: ul_h_from_ug_s(
                self._rates.remifentanil_ug_s,
                self._pumps[NODE_REMIFENTANIL_PUMP].setup.concentration_ug_ml,
            ),
        }
        commanded: dict[int, int] = {}
        for node_id, track in self._pumps.items():
            n_before = len(commands)
            commanded[node_id] = self._command(t, track, targets[node_id], first, commands, events)
            sent = [
                c.cmd_seq for c in commands[n_before:] if c.command is not PumpCommand.KEEPALIVE
            ]
            self.safety.commanded(t, node_id, commanded[node_id], sent)
        if first:
            events.insert(
                0,
                SupervisorEvent(
                    t,
                    SupervisorEventKind.BOOT,
                    NODE_CONTROLLER,
                    f"first rates {self._rates.propofol_mg_s:g} mg/s, "
                    f"{self._rates.remifentanil_ug_s:g} ug/s: SET_RATE and RUN on both pumps",
                ),
            )
        p, r = self._pumps[NODE_PROPOFOL_PUMP], self._pumps[NODE_REMIFENTANIL_PUMP]
        p_status = inputs.pumps.get(NODE_PROPOFOL_PUMP, _NO_OBSERVATION).status
        r_status = inputs.pumps.get(NODE_REMIFENTANIL_PUMP, _NO_OBSERVATION).status
        step = ControllerStep(
            t_s=t,
            bis=None if inputs.bis1 is None else inputs.bis1.bis,
            bis_age_s=age_s,
            bis_usable=usable,
            hold=self._holding,
            controller_ran=ran,
            propofol_mg_s=self._rates.propofol_mg_s,
            remifentanil_ug_s=self._rates.remifentanil_ug_s,
            propofol_rate_ul_h=commanded[NODE_PROPOFOL_PUMP],
            remifentanil_rate_ul_h=commanded[NODE_REMIFENTANIL_PUMP],
            propofol_clamped=p.clamped,
            remifentanil_clamped=r.clamped,
            # (``_name_``: the member's name, without the lookup of enum's ``name`` property)
            propofol_state=None if p_status is None else p_status.state._name_,
            remifentanil_state=None if r_status is None else r_status.state._name_,
            **self._held_fields,  # type: ignore[arg-type]
        )
        return TickOutput(
            tuple(commands),
            tuple(emcy),
            step,
            tuple(events),
            self._diagnostics if ran else None,
            () if first else self.safety.rereads_due(t),
            tuple(nmt),
        )

    def _safety_event(
        self,
        t_s: float,
        finding: SafetyFinding,
        events: list[SupervisorEvent],
        nmt: list[tuple[NmtCommand, int]],
    ) -> None:
        """Record a safety finding, stop the pump concerned (latched), and never increase a
        rate again (the controller's model assumed both drugs as commanded)."""
        events.append(
            SupervisorEvent(
                t_s, SupervisorEventKind(finding.kind.value), finding.node_id, finding.message
            )
        )
        track = self._pumps.get(finding.node_id)
        if track is not None:  # stopped at once by NMT, whoever holds its PUMP_CMD stream
            nmt.append((NmtCommand.ENTER_PRE_OPERATIONAL, finding.node_id))
            self.safety.expect_nmt(finding.node_id, NmtState.PRE_OPERATIONAL)
        if track is not None and not track.safety_stopped:
            track.safety_stopped = True
            others = [f"0x{n:02X}" for n in self._pumps if n != finding.node_id]
            events.append(
                SupervisorEvent(
                    t_s,
                    SupervisorEventKind.SAFETY_STOP,
                    finding.node_id,
                    "pump stopped (NMT pre-operational, SET_RATE 0, STOP) and kept stopped; "
                    f"{', '.join(others)} goes on, its rate never increased",
                )
            )
        self.safe_mode = True

    def _is_due(self, t_s: float) -> bool:
        ts = self.controller.ts_s
        return math.isclose(t_s / ts, round(t_s / ts), rel_tol=0.0, abs_tol=1e-9)

    def _supervise_bis(
        self,
        t_s: float,
        usable: bool,
        inputs: TickInputs,
        age_s: float | None,
        emcy: list[Emcy],
        events: list[SupervisorEvent],
    ) -> None:
        if not usable and not self._holding:
            self._holding = True
            if inputs.bis1 is None or age_s is None:
                why = "no BIS received"
            elif age_s > self.stale_after_s:
                why = f"BIS stale: {age_s:g} s old, the limit is {self.stale_after_s:g} s"
            else:
                flags = inputs.bis3.flags if inputs.bis3 is not None else None
                why = f"BIS invalid (value {inputs.bis1.bis}, flags {flags!r})"
            emcy.append(Emcy(NODE_CONTROLLER, EmcyCode.BIS_INVALID_OR_STALE, ErrorRegister.GENERIC))
            events.append(
                SupervisorEvent(
                    t_s,
                    SupervisorEventKind.BIS_HOLD,
                    NODE_CONTROLLER,
                    f"{why}: rates held, never increased; EMCY 0xFF10",
                )
            )
        elif usable and self._holding:
            self._holding = False
            emcy.append(Emcy(NODE_CONTROLLER, EmcyCode.NO_ERROR, 0))
            events.append(
                SupervisorEvent(
                    t_s,
                    SupervisorEventKind.BIS_RECOVERED,
                    NODE_CONTROLLER,
                    "BIS usable again; EMCY error reset",
                )
            )

    def _watch_pump(
        self,
        t_s: float,
        track: _PumpTrack,
        status: PumpStatus | None,
        events: list[SupervisorEvent],
        first: bool,
    ) -> None:
        if status is None:
            return
        node = track.setup.node_id
        # before the boot's NMT start a pump is not operational, as expected
        ignored = _IGNORED_BITS_AT_BOOT if first else _IGNORED_BITS
        new_bits = int(status.alarms) & ~int(track.alarms) & ~ignored
        in_alarm = status.state is PumpState.ALARM
        if new_bits or (in_alarm and not track.in_alarm):
            events.append(
                SupervisorEvent(
                    t_s,
                    SupervisorEventKind.PUMP_ALARM,
                    node,
                    f"state {status.state.name}, alarms {status.alarms!r}: reported, not fought",
                )
            )
        elif track.in_alarm and not in_alarm:
            events.append(
                SupervisorEvent(
                    t_s,
                    SupervisorEventKind.PUMP_ALARM_CLEARED,
                    node,
                    f"state {status.state.name}, alarms {status.alarms!r}",
                )
            )
        track.alarms = status.alarms
        track.in_alarm = in_alarm
        if track.expected_ack is not None and status.cmd_seq_ack != track.expected_ack:
            if not track.ack_reported:
                track.ack_reported = True
                events.append(
                    SupervisorEvent(
                        t_s,
                        SupervisorEventKind.COMMAND_NOT_ACKNOWLEDGED,
                        node,
                        f"CmdSeqAck {status.cmd_seq_ack}, expected {track.expected_ack}",
                    )
                )
        else:
            track.ack_reported = False

    def _command(
        self,
        t_s: float,
        track: _PumpTrack,
        target_ul_h: int,
        first: bool,
        commands: list[PumpCmd],
        events: list[SupervisorEvent],
    ) -> int:
        """Append this tick's PUMP_CMD frames of one pump; return the rate it holds, uL/h."""
        node, limit = track.setup.node_id, track.setup.max_rate_ul_h
        clamped = target_ul_h > limit
        if clamped and not track.clamped:
            events.append(
                SupervisorEvent(
                    t_s,
                    SupervisorEventKind.RATE_CLAMPED,
                    node,
                    f"rate_ul_h: {target_ul_h} exceeds the maximum {limit} uL/h: clamped",
                )
            )
        track.clamped = clamped
        target_ul_h = min(target_ul_h, limit)
        if (self._holding or self.safe_mode) and track.rate_ul_h is not None:
            target_ul_h = min(target_ul_h, track.rate_ul_h)
        if track.safety_stopped:
            if not track.stop_sent:  # once: rate 0, then STOP; KEEPALIVE from then on
                track.stop_sent = True
                track.rate_ul_h = 0
                commands.append(PumpCmd.set_rate(node, track.next_seq(), 0))
                commands.append(PumpCmd(node, PumpCommand.STOP, track.next_seq()))
                track.expected_ack = track.cmd_seq
            else:
                commands.append(PumpCmd(node, PumpCommand.KEEPALIVE, track.cmd_seq))
            return 0
        if track.in_alarm and not first:
            # do not fight the pump's alarm: keep it alive, command nothing
            commands.append(PumpCmd(node, PumpCommand.KEEPALIVE, track.cmd_seq))
            return track.rate_ul_h or 0
        n_before = len(commands)
        if first or target_ul_h != track.rate_ul_h:
            seq = track.next_seq()
            commands.append(PumpCmd.set_rate(node, seq, target_ul_h))
            track.rate_ul_h = target_ul_h
            track.expected_ack = seq
        if first:
            seq = track.next_seq()
            commands.append(PumpCmd(node, PumpCommand.RUN, seq))
            track.expected_ack = seq
        if len(commands) == n_before:
            commands.append(PumpCmd(node, PumpCommand.KEEPALIVE, track.cmd_seq))
        return target_ul_h


def _cell(value: object) -> object:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)
    return value


class StepRecorder:
    """Writes :class:`ControllerStep` rows and :class:`SupervisorEvent` rows to two CSV files,
    flushed after every tick, so that a killed process leaves readable files."""

    EVENT_COLUMNS: Final = ("t_s", "kind", "node_id", "message")

    def __init__(self, steps_path: Path, events_path: Path) -> None:
        self._steps_file: IO[str] = steps_path.open("w", newline="", encoding="utf-8")
        self._events_file: IO[str] = events_path.open("w", newline="", encoding="utf-8")
        self._steps = csv.writer(self._steps_file)
        self._events = csv.writer(self._events_file)
        self._steps.writerow(STEP_COLUMNS)
        self._events.writerow(self.EVENT_COLUMNS)
        self.n_steps = 0
        self.n_events = 0
        self._flush()

    def write(self, step: ControllerStep | None, events: Iterable[SupervisorEvent]) -> None:
        """Append one step (if any) and its events, then flush."""
        if step is not None:
            self._steps.writerow([_cell(getattr(step, c)) for c in STEP_COLUMNS])
            self.n_steps += 1
        for e in events:
            self._events.writerow([_cell(e.t_s), e.kind.value, f"0x{e.node_id:02X}", e.message])
            self.n_events += 1
        self._flush()

    def _flush(self) -> None:
        self._steps_file.flush()
        self._events_file.flush()

    def close(self) -> None:
        """Flush and close both files (idempotent)."""
        for f in (self._steps_file, self._events_file):
            if not f.closed:
                f.flush()
                f.close()
