"""Syringe pump model (PROTOCOL.md section 4), transport-free.

One :class:`SyringePump` per pump. The in-process simulation calls it directly; the CANopen node
adapter translates frames into the same calls (``handle_command`` for a PUMP_CMD that passed
E2E, ``report_dropped_frame`` for one that did not, ``nmt_command``, ``heartbeat_received``) and
frames out of its outputs (``publish_status``, ``volume``, ``take_emcy``). Every input takes the
simulation time ``t_s``; the model integrates the delivered volume exactly between calls (rates
are piecewise constant; events inside an interval, such as the syringe emptying, a bolus ending
or a deadman deadline, are located exactly). No sockets, threads or wall clock. The protocol's
enumerations (PumpCommand, PumpState, PumpAlarm, NmtCommand, NmtState, DrugCode) are those of
``protocols`` (one source of truth), imported here.

The rules below decide what PROTOCOL.md 4.3 leaves open.

NMT (CiA 301)
    A new pump is initialising (``NmtState.BOOTUP``, the heartbeat value 0); ``boot`` takes it
    to PRE_OPERATIONAL. It infuses only in OPERATIONAL. Leaving OPERATIONAL (NMT Stop, Enter
    pre-operational, a reset) stops the infusion at once: the state becomes STOPPED, or ALARM if
    a communication fault is latched; a bolus is abandoned. Entering OPERATIONAL never resumes an
    infusion (RUN is needed). Outside OPERATIONAL PUMP_CMD frames are not processed (CiA 301: no
    PDOs): ``handle_command`` returns IGNORED, with no acknowledgement, no EMCY and no effect on
    the deadman. The status carries Alarms bit6 while not OPERATIONAL. Reset node clears the
    application state (STOPPED, rate 0, latched alarms, CmdSeq history, CmdSeqAck 0; an occlusion
    still present or an empty syringe puts it back in ALARM); reset communication clears the
    communication state (deadman, heartbeat monitoring, E2E count, CmdSeq history). Both keep
    the configuration, the syringe and the volume counter, and end in PRE_OPERATIONAL.

Commands (in OPERATIONAL)
    Each command is accepted, rejected (Alarms bit4 in the next published status, EMCY 0xFF01,
    nothing else changes) or ignored as a repeat. CmdSeqAck is the CmdSeq of the last accepted
    command (0 before any).

    - KEEPALIVE: always accepted; liveness only, its CmdSeq is not looked at.
    - Repeats: a command (not KEEPALIVE) with the CmdSeq of the last processed one (accepted or
      rejected) and the same code and argument is a REPEAT: ignored, not re-evaluated (retry a
      rejected command with a new CmdSeq). The same CmdSeq with another code or argument is
      rejected (the sender must increment CmdSeq for every new command).
    - A non-zero argument to a command other than SET_RATE and BOLUS is rejected.
    - RUN: STOPPED -> INFUSING at the set rate (which may be 0); INFUSING: no-op; BOLUS: the
      state to return to becomes INFUSING. Rejected in ALARM and while a communication fault is
      latched.
    - STOP: INFUSING/BOLUS -> STOPPED (the set rate is kept); STOPPED/ALARM: no-op. While a
      communication fault is latched (hold) it ends the hold: ALARM, rate 0.
    - SET_RATE (uL/h): rejected above ``max_rate_ul_h``. STOPPED: the rate to run at; INFUSING:
      the new rate at once; BOLUS: the rate to return to. Rejected in ALARM and while a
      communication fault is latched (the hold keeps the last rate).
    - BOLUS (uL): from STOPPED or INFUSING, delivers the volume at ``max_rate_ul_h`` (State
      BOLUS), then returns to the previous state (INFUSING at the set rate, or STOPPED).
      Rejected for 0 uL, above the syringe volume, in BOLUS, in ALARM and while a communication
      fault is latched.
    - RESET_VOLUME: always accepted; the infused volume restarts at 0 (the syringe is untouched).
    - SILENCE_ALARM: always accepted; sets Alarms bit7 if an alarm (bits 0, 1, 2, 3, 5) is
      present. A newly raised alarm clears bit7 (it sounds again).
    - CLEAR_ALARM: rejected while a cause persists (occlusion present, syringe empty, controller
      heartbeat still missing); else accepted: clears the latched bits 0, 3, 5 and 7, ALARM ->
      STOPPED (RUN is needed to infuse again), and a hold ends with the pump INFUSING normally at
      the held rate. With nothing to clear it is a no-op.

Alarms (:class:`protocols.frames.PumpAlarm`)
    bit0 occlusion: raised by ``set_occlusion`` (fault injection); ALARM; latched until
    CLEAR_ALARM after the occlusion is gone. bit1 near empty: remaining <= 10 % of the syringe
    volume (a warning, no state change). bit2 empty: remaining = 0; ALARM; gone when a syringe is
    loaded. bit3 command timeout, bit5 E2E fault: communication faults, latched until
    CLEAR_ALARM. bit4 command rejected: set until the next ``publish_status``. bit6 not
    operational. bit7 alarm silenced.

Deadman and communication faults (evaluated in OPERATIONAL only)
    - Command timeout: armed by the first PUMP_CMD after entering OPERATIONAL; every processed
      PUMP_CMD (any code, accepted, rejected or a repeat) re-arms it; it fires when
      t >= last command + ``cmd_timeout_ms``. Sets bit3.
    - Heartbeat: armed by the first controller heartbeat (CiA 301); fires when
      t >= last heartbeat + ``consumer_heartbeat_ms`` (3 periods of 1 s); 0 disables it. A
      heartbeat already stale when the pump enters OPERATIONAL fires at once. Sets bit3.
    - E2E: the adapter calls ``report_dropped_frame`` for each PUMP_CMD dropped for a bad CRC or
      a sequence error; the third consecutive one sets bit5 (only bit5: bit3 means a timeout).
      A processed PUMP_CMD resets the count.
    Each newly raised bit sends EMCY 0x8130. On the first fault the fallback applies: ``stop``
    (rate 0, set rate 0, State ALARM), or ``hold``: if INFUSING (or in a bolus that returns to
    INFUSING, which is abandoned) keep the set rate for at most ``hold_max_s``, then stop as
    above and send EMCY 0xFF05; if not infusing, stop at once. The fault is left by an accepted
    CLEAR_ALARM: the CLEAR_ALARM frame itself ends a command timeout or an E2E fault, and a
    heartbeat loss must have ended (a controller heartbeat received) first.

EMCY (CiA 301 emergency; every event is queued, ``take_emcy`` drains the queue): see
:data:`EMCY_CODES`. The error register (0x1001) in each event reflects the alarms present after
the event: bit0 generic if any, bit4 communication for bits 3/5, bit7 manufacturer-specific for
bits 0/1/2; a rejected command adds bit0 and bit7 to its own event. When the register returns to
0, EMCY 0x0000 (error reset) is sent.

Outputs
    :class:`PumpStatus` (PUMP_STATUS content), :class:`PumpVolume` (PUMP_VOLUME content, infused
    uL and remaining 0.1 mL, each rounded to nearest, halves up), :class:`Delivery` (what the
    patient receives over the interval since the previous ``advance``).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, fields

from patient_emulator.models.pk import Drug
from protocols.descriptions import (
    OD_CMD_TIMEOUT,
    OD_CONCENTRATION_UG_ML,
    OD_CONSUMER_HEARTBEAT,
    OD_DRUG_CODE,
    OD_FALLBACK,
    OD_HOLD_MAX,
    OD_MAX_RATE,
    OD_SYRINGE_VOLUME,
    DrugCode,
    OdObject,
)
from protocols.errors import TivaHilError
from protocols.frames import (
    EmcyCode,
    ErrorRegister,
    NmtCommand,
    NmtState,
    PumpAlarm,
    PumpCommand,
    PumpState,
)
from protocols.units import round_half_up, ug_s_from_ul_h

#: 1 uL/h in mL/s is 1 / (1000 uL/mL * 3600 s/h).
#: Near-empty alarm at this fraction of the syringe volume remaining (PROTOCOL.md 4.3).
NEAR_EMPTY_FRACTION = 0.10
#: The largest rate the u24 "actual rate" field of PUMP_STATUS can carry, uL/h.
U24_MAX = 0xFFFFFF
#: Events closer than this to the requested time are taken at that time (s).
TIME_TOLERANCE_S = 1e-9


class PumpError(TivaHilError, ValueError):
    """Invalid pump input or configuration (names the field, the limit and the value)."""


class PumpStateError(TivaHilError, RuntimeError):
    """An operator action that the pump's current state does not allow."""


# --------------------------------------------------------------------------------------------
# Enumerations of the protocol
# --------------------------------------------------------------------------------------------


class FallbackPolicy(enum.IntEnum):
    """Object 0x2005: what the pump does in a communication fault."""

    STOP = 0
    HOLD = 1


#: No alarm bit set.
NO_ALARM = PumpAlarm(0)
#: Drug of each drug code (object 0x2000), as the PK models name it.
DRUG_OF_CODE: dict[DrugCode, Drug] = {
    DrugCode.PROPOFOL: Drug.PROPOFOL,
    DrugCode.REMIFENTANIL: Drug.REMIFENTANIL,
}

#: The bits that mean a communication fault.
COMM_FAULT = PumpAlarm.COMMAND_TIMEOUT | PumpAlarm.E2E_FAULT
#: The bits SILENCE_ALARM silences.
SOUNDING = PumpAlarm.OCCLUSION | PumpAlarm.SYRINGE_NEAR_EMPTY | PumpAlarm.SYRINGE_EMPTY | COMM_FAULT
#: The near-empty bit as a plain int (a test on the hot path without IntFlag arithmetic).
_NEAR_EMPTY_BIT = int(PumpAlarm.SYRINGE_NEAR_EMPTY)
_COMM_FAULT_BITS = int(COMM_FAULT)
#: the commands that take an argument, and those that would deliver (refused in an alarm)
_WITH_ARGUMENT = (PumpCommand.SET_RATE, PumpCommand.BOLUS)
_DELIVERING = (PumpCommand.RUN, PumpCommand.SET_RATE, PumpCommand.BOLUS)


class CommandResult(enum.Enum):
    """What ``handle_command`` did with a PUMP_CMD."""

    ACCEPTED = "accepted"
    REJECTED = "rejected"
    REPEAT = "repeat"
    IGNORED = "ignored (not operational)"


#: Every EMCY code the pump sends, with its meaning and the alarm bits it goes with.
EMCY_CODES: dict[EmcyCode, tuple[str, PumpAlarm]] = {
    EmcyCode.NO_ERROR: ("error reset: no error left (CiA 301)", NO_ALARM),
    EmcyCode.HEARTBEAT: (
        "communication fault: command timeout, controller heartbeat lost (CiA 301 0x8130) or "
        "3 consecutive dropped PUMP_CMD frames",
        COMM_FAULT,
    ),
    EmcyCode.COMMAND_REJECTED: ("command rejected", PumpAlarm.COMMAND_REJECTED),
    EmcyCode.NEAR_EMPTY: ("syringe near empty (10 % remaining)", PumpAlarm.SYRINGE_NEAR_EMPTY),
    EmcyCode.EMPTY: ("syringe empty, infusion stopped", PumpAlarm.SYRINGE_EMPTY),
    EmcyCode.OCCLUSION: ("occlusion, infusion stopped", PumpAlarm.OCCLUSION),
    EmcyCode.HOLD_EXPIRED: (
        "hold_max expired in a communication fault, infusion stopped",
        COMM_FAULT,
    ),
}


# --------------------------------------------------------------------------------------------
# Configuration (object dictionary, PROTOCOL.md 4.4)
# --------------------------------------------------------------------------------------------


def _od(od: OdObject, lo: int, hi: int, unit: str) -> dict[str, object]:
    return {"od": od, "range": (lo, hi), "unit": unit}


@dataclass(frozen=True)
class PumpConfig:
    """The pump's configurable objects; field metadata holds the OD (index, subindex), the valid
    range and the unit. Defaults are those of PROTOCOL.md 4.4 (see :data:`PROPOFOL_PUMP` and
    :data:`REMIFENTANIL_PUMP`)."""

    drug_code: DrugCode = field(metadata=_od(OD_DRUG_CODE, 1, 2, ""))
    concentration_ug_ml: int = field(metadata=_od(OD_CONCENTRATION_UG_ML, 1, 0xFFFFFFFF, "ug/mL"))
    syringe_volume_x10_ml: int = field(
        default=500, metadata=_od(OD_SYRINGE_VOLUME, 1, 0xFFFF, "0.1 mL")
    )
    max_rate_ul_h: int = field(default=1_200_000, metadata=_od(OD_MAX_RATE, 1, U24_MAX, "uL/h"))
    cmd_timeout_ms: int = field(default=3000, metadata=_od(OD_CMD_TIMEOUT, 1, 0xFFFF, "ms"))
    fallback: FallbackPolicy = field(
        default=FallbackPolicy.STOP, metadata=_od(OD_FALLBACK, 0, 1, "")
    )
    hold_max_s: int = field(default=60, metadata=_od(OD_HOLD_MAX, 0, 0xFFFF, "s"))
    consumer_heartbeat_ms: int = field(
        default=3000, metadata=_od(OD_CONSUMER_HEARTBEAT, 0, 0xFFFF, "ms")
    )
    heartbeat_producer_id: int = field(
        default=0x01, metadata=_od(OD_CONSUMER_HEARTBEAT, 1, 127, "")
    )

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            lo, hi = f.metadata["range"]
            unit = f.metadata["unit"]
            suffix = f" {unit}" if unit else ""
            if not isinstance(value, int) or isinstance(value, bool):
                raise PumpError(f"{f.name}: must be an integer, got {value!r}")
            if value < lo:
                raise PumpError(f"{f.name}: {value} is below the minimum {lo}{suffix}")
            if value > hi:
                raise PumpError(f"{f.name}: {value} exceeds the maximum {hi}{suffix}")
        object.__setattr__(self, "drug_code", DrugCode(self.drug_code))
        object.__setattr__(self, "fallback", FallbackPolicy(self.fallback))

    @property
    def syringe_volume_ul(self) -> int:
        """Syringe volume in uL."""
        return self.syringe_volume_x10_ml * 100

    @property
    def near_empty_threshold_ul(self) -> float:
        """Remaining volume at or below which the near-empty alarm is raised, uL."""
        return NEAR_EMPTY_FRACTION * self.syringe_volume_ul

    @property
    def max_drug_rate_ug_s(self) -> float:
        """The drug rate at ``max_rate_ul_h``, ug/s."""
        return ug_s_from_ul_h(self.max_rate_ul_h, self.concentration_ug_ml)

    @property
    def consumer_heartbeat_entry(self) -> int:
        """The u32 value of object 0x1016:1 (producer node id << 16 | time in ms)."""
        return self.heartbeat_producer_id << 16 | self.consumer_heartbeat_ms


PROPOFOL_PUMP = PumpConfig(drug_code=DrugCode.PROPOFOL, concentration_ug_ml=20_000)
REMIFENTANIL_PUMP = PumpConfig(drug_code=DrugCode.REMIFENTANIL, concentration_ug_ml=50)


# --------------------------------------------------------------------------------------------
# Output values
# --------------------------------------------------------------------------------------------


# not the frames PumpStatus/PumpVolume: node id and E2E counter are the adapter's, not the model's
@dataclass(frozen=True)
class PumpStatus:
    """The content of PUMP_STATUS (without E2E)."""

    state: PumpState
    alarms: PumpAlarm
    rate_ul_h: int
    cmd_seq_ack: int


@dataclass(frozen=True)
class PumpVolume:
    """The content of PUMP_VOLUME (without E2E): both rounded to nearest, halves up."""

    volume_infused_ul: int
    syringe_remaining_x10_ml: int


@dataclass(frozen=True)
class EmcyEvent:
    """One CiA 301 emergency message: code, error register (0x1001) and a short text."""

    t_s: float
    code: EmcyCode
    error_register: ErrorRegister
    text: str


@dataclass(frozen=True)
class Delivery:
    """What the pump delivered over [t_start_s, t_end_s]; the means are the zero-order-hold
    input of the patient model over that interval (0 over an empty interval)."""

    t_start_s: float
    t_end_s: float
    volume_ul: float
    drug_ug: float

    @property
    def duration_s(self) -> float:
        return self.t_end_s - self.t_start_s

    @property
    def mean_rate_ul_h(self) -> float:
        """Average volume rate, uL/h."""
        duration = self.t_end_s - self.t_start_s
        return self.volume_ul * 3600.0 / duration if duration > 0.0 else 0.0

    @property
    def mean_drug_rate_ug_s(self) -> float:
        """Average drug rate, ug/s."""
        duration = self.t_end_s - self.t_start_s
        return self.drug_ug / duration if duration > 0.0 else 0.0

    @property
    def mean_drug_rate_mg_s(self) -> float:
        """Average drug rate, mg/s."""
        return self.mean_drug_rate_ug_s / 1000.0


# --------------------------------------------------------------------------------------------
# The pump
# --------------------------------------------------------------------------------------------


def _check_int(name: str, value: object, hi: int) -> int:
    if type(value) is int and 0 <= value <= hi:  # the common case, checked first
        return value
    if not isinstance(value, int) or isinstance(value, bool):
        raise PumpError(f"{name}: must be an integer, got {value!r}")
    if not 0 <= value <= hi:
        raise PumpError(f"{name}: {value} is outside 0..{hi}")
    return value


class SyringePump:
    """A syringe pump (PROTOCOL.md 4; the module docstring states the rules).

    Parameters
    ----------
    config:
        The object dictionary values.
    t0_s:
        Simulation time at power-on, s. The syringe is full, the pump initialising (BOOTUP).
    """

    def __init__(self, config: PumpConfig, t0_s: float = 0.0) -> None:
        if not isinstance(config, PumpConfig):
            raise PumpError(f"config: must be a PumpConfig, got {type(config).__name__}")
        if not math.isfinite(t0_s):
            raise PumpError(f"t0_s: must be finite, got {t0_s!r}")
        self._config = config
        self._near_empty_ul = config.near_empty_threshold_ul  # (per tick: kept with the config)
        self._t_s = float(t0_s)
        self._nmt = NmtState.BOOTUP
        self._state = PumpState.STOPPED
        self._set_rate_ul_h = 0
        self._bolus_remaining_ul = 0.0
        self._bolus_return = PumpState.STOPPED
        self._alarms = NO_ALARM  # everything but COMMAND_REJECTED and NOT_OPERATIONAL
        self._rejected_pending = False
        self._occlusion_present = False
        self._remaining_ul = float(config.syringe_volume_ul)
        self._infused_ul = 0.0
        self._cmd_seq_ack = 0
        self._last_cmd: tuple[PumpCommand, int, int] | None = None
        self._cmd_deadline_s: float | None = None
        self._hb_deadline_s: float | None = None
        self._hb_lost = False
        self._hold_deadline_s: float | None = None
        self._dropped_in_a_row = 0
        self._emcy: list[EmcyEvent] = []
        self._error_register = ErrorRegister.NONE
        self._last_published: PumpStatus | None = None
        self._delivery_start_s = self._t_s
        self._delivery_ul = 0.0
        self._delivery_ug = 0.0

    # ---------------------------------------------------------------- read-only properties

    @property
    def config(self) -> PumpConfig:
        return self._config

    @property
    def t_s(self) -> float:
        """The pump's simulation time (the latest time it was advanced to), s."""
        return self._t_s

    @property
    def nmt_state(self) -> NmtState:
        return self._nmt

    @property
    def state(self) -> PumpState:
        return self._state

    @property
    def set_rate_ul_h(self) -> int:
        """The commanded rate (what INFUSING runs at), uL/h."""
        return self._set_rate_ul_h

    @property
    def rate_ul_h(self) -> int:
        """The rate delivered now, uL/h."""
        if self._nmt is not NmtState.OPERATIONAL:
            return 0
        if self._state is PumpState.INFUSING:
            return self._set_rate_ul_h
        if self._state is PumpState.BOLUS:
            return self._config.max_rate_ul_h
        return 0

    @property
    def drug_rate_ug_s(self) -> float:
        """The drug rate delivered now, ug/s."""
        return ug_s_from_ul_h(self.rate_ul_h, self._config.concentration_ug_ml)

    @property
    def remaining_ul(self) -> float:
        """Volume left in the syringe, uL."""
        return self._remaining_ul

    @property
    def infused_ul(self) -> float:
        """Volume infused since RESET_VOLUME (or power-on), uL."""
        return self._infused_ul

    @property
    def alarms(self) -> PumpAlarm:
        """The Alarms bitfield the next status will carry."""
        alarms = self._alarms
        if self._rejected_pending:
            alarms |= PumpAlarm.COMMAND_REJECTED
        if self._nmt is not NmtState.OPERATIONAL:
            alarms |= PumpAlarm.NOT_OPERATIONAL
        return alarms

    @property
    def status(self) -> PumpStatus:
        """PUMP_STATUS content at the pump's time (no side effect)."""
        return PumpStatus(self._state, self.alarms, self.rate_ul_h, self._cmd_seq_ack)

    @property
    def status_changed(self) -> bool:
        """True if ``status`` differs from the last published one (PUMP_STATUS is sent on
        change); True before the first ``publish_status``."""
        return self.status != self._last_published

    @property
    def volume(self) -> PumpVolume:
        """PUMP_VOLUME content at the pump's time."""
        return PumpVolume(
            volume_infused_ul=round_half_up(self._infused_ul),
            syringe_remaining_x10_ml=round_half_up(self._remaining_ul / 100.0),
        )

    @property
    def dropped_frames_in_a_row(self) -> int:
        """Consecutive dropped PUMP_CMD frames reported by the adapter."""
        return self._dropped_in_a_row

    # ---------------------------------------------------------------- outputs with effects

    def publish_status(self, t_s: float) -> PumpStatus:
        """Advance to ``t_s`` and return the status to send; it becomes the reference for
        ``status_changed`` and clears the one-shot "command rejected" bit."""
        self._run_to(t_s)
        status = self.status
        self._rejected_pending = False
        self._last_published = status
        return status

    def take_emcy(self) -> list[EmcyEvent]:
        """The queued EMCY events, oldest first; the queue is emptied."""
        events, self._emcy = self._emcy, []
        return events

    def advance(self, t_s: float) -> Delivery:
        """Advance to ``t_s`` and return what was delivered since the previous ``advance`` (or
        power-on): the patient model's input over that interval."""
        self._run_to(t_s)
        delivery = Delivery(self._delivery_start_s, self._t_s, self._delivery_ul, self._delivery_ug)
        self._delivery_start_s = self._t_s
        self._delivery_ul = 0.0
        self._delivery_ug = 0.0
        return delivery

    # ---------------------------------------------------------------- NMT and heartbeat

    def boot(self, t_s: float) -> None:
        """End of initialisation: BOOTUP -> PRE_OPERATIONAL (the adapter sends the
        boot-up message)."""
        self._run_to(t_s)
        if self._nmt is not NmtState.BOOTUP:
            raise PumpStateError(
                f"nmt_state: boot needs BOOTUP (initialising), the pump is {self._nmt.name}"
            )
        self._nmt = NmtState.PRE_OPERATIONAL

    def nmt_command(self, t_s: float, command: NmtCommand) -> NmtState:
        """Apply an NMT command; returns the new NMT state. Ignored while initialising."""
        command = NmtCommand(command)
        self._run_to(t_s)
        if self._nmt is NmtState.BOOTUP:
            return self._nmt
        if command is NmtCommand.START:
            if self._nmt is not NmtState.OPERATIONAL:
                self._nmt = NmtState.OPERATIONAL
                self._cmd_deadline_s = None
                self._dropped_in_a_row = 0
            return self._nmt
        self._leave_operational()
        if command is NmtCommand.STOP:
            self._nmt = NmtState.STOPPED
        elif command is NmtCommand.ENTER_PRE_OPERATIONAL:
            self._nmt = NmtState.PRE_OPERATIONAL
        else:
            self._reset_communication()
            if command is NmtCommand.RESET_NODE:
                self._reset_application()
            self._nmt = NmtState.PRE_OPERATIONAL
        return self._nmt

    def heartbeat_received(self, t_s: float) -> None:
        """A heartbeat of the controller (node ``heartbeat_producer_id``) arrived."""
        self._run_to(t_s)
        self._hb_lost = False
        if self._config.consumer_heartbeat_ms > 0:
            self._hb_deadline_s = self._t_s + self._config.consumer_heartbeat_ms / 1000.0

    def heartbeat_silent(self, t_s: float) -> None:
        """The controller's heartbeat is overdue now although the simulation clock has not
        reached its deadline: in lockstep the clock waits for the controller, so a dead
        controller stops the clock; the emulator measures the silence on the wall clock and
        tells the pump, which loses the heartbeat at ``t_s`` (as at its deadline)."""
        self._run_to(t_s)
        if self._hb_deadline_s is not None and self._nmt is NmtState.OPERATIONAL:
            self._handle_event("heartbeat")

    # ---------------------------------------------------------------- PUMP_CMD

    def report_dropped_frame(self, t_s: float) -> None:
        """The adapter dropped a PUMP_CMD frame for this pump (bad CRC or sequence error)."""
        self._run_to(t_s)
        if self._nmt is not NmtState.OPERATIONAL:
            return
        self._dropped_in_a_row += 1
        if self._dropped_in_a_row >= 3:
            self._comm_fault(
                PumpAlarm.E2E_FAULT, f"{self._dropped_in_a_row} consecutive PUMP_CMD frames dropped"
            )

    def handle_command(
        self, t_s: float, command: PumpCommand, cmd_seq: int, argument: int = 0
    ) -> CommandResult:
        """Apply one PUMP_CMD that passed E2E.

        Parameters
        ----------
        t_s:
            Simulation time at which the command takes effect, s.
        command:
            PUMP_CMD byte 2.
        cmd_seq:
            PUMP_CMD byte 3, 0..255.
        argument:
            SET_RATE: rate in uL/h; BOLUS: volume in uL; else 0 (u32).
        """
        if type(command) is not PumpCommand:
            try:
                command = PumpCommand(command)
            except ValueError:
                raise PumpError(f"command: {command!r} is not a PUMP_CMD code (0..7)") from None
        cmd_seq = _check_int("cmd_seq", cmd_seq, 0xFF)
        argument = _check_int("argument", argument, 0xFFFFFFFF)
        self._run_to(t_s)
        if self._nmt is not NmtState.OPERATIONAL:
            return CommandResult.IGNORED
        self._cmd_deadline_s = self._t_s + self._config.cmd_timeout_ms / 1000.0
        self._dropped_in_a_row = 0
        if command is PumpCommand.KEEPALIVE:
            return CommandResult.ACCEPTED
        key = (command, cmd_seq, argument)
        if self._last_cmd is not None and self._last_cmd[1] == cmd_seq:
            if self._last_cmd == key:
                return CommandResult.REPEAT
            previous = self._last_cmd[0].name
            return self._reject(f"{command.name}: CmdSeq {cmd_seq} already used by {previous}")
        self._last_cmd = key
        reason = self._apply(command, argument)
        if reason is not None:
            return self._reject(f"{command.name}: {reason}")
        self._cmd_seq_ack = cmd_seq
        return CommandResult.ACCEPTED

    # ---------------------------------------------------------------- fault injection, operator

    def set_occlusion(self, t_s: float, present: bool) -> None:
        """Fault injection: an occlusion appears (``present=True``) or is gone."""
        self._run_to(t_s)
        self._occlusion_present = bool(present)
        if present and not self._alarms & PumpAlarm.OCCLUSION:
            self._raise_alarm(PumpAlarm.OCCLUSION)
            self._enter_alarm()
            self._emit(EmcyCode.OCCLUSION, "occlusion, infusion stopped")

    def drain(self, t_s: float, remaining_ul: float) -> None:
        """Fault injection: from ``t_s`` the syringe holds at most ``remaining_ul`` (a syringe
        that was not full, a leak): the near-empty and empty alarms follow as they would."""
        self._run_to(t_s)
        if not (math.isfinite(remaining_ul) and remaining_ul >= 0.0):
            raise PumpError(f"remaining_ul: must be finite and >= 0 uL, got {remaining_ul!r}")
        self._remaining_ul = min(self._remaining_ul, float(remaining_ul))
        self._check_level()

    def load_syringe(self, t_s: float, volume_ul: float | None = None) -> None:
        """Operator action: load a syringe holding ``volume_ul`` (default full). Only while the
        pump delivers nothing (STOPPED or ALARM). An ALARM state stays until CLEAR_ALARM."""
        self._run_to(t_s)
        capacity = self._config.syringe_volume_ul
        volume = float(capacity if volume_ul is None else volume_ul)
        if not (math.isfinite(volume) and 0.0 <= volume <= capacity):
            raise PumpError(f"volume_ul: {volume_ul!r} is outside 0..{capacity} uL")
        if self._state in (PumpState.INFUSING, PumpState.BOLUS):
            raise PumpStateError(
                f"state: load_syringe needs STOPPED or ALARM, not {self._state.name}"
            )
        self._remaining_ul = volume
        self._alarms &= ~(PumpAlarm.SYRINGE_NEAR_EMPTY | PumpAlarm.SYRINGE_EMPTY)
        self._check_level()
        self._update_error_register()

    def exchange_syringe(self, t_s: float) -> None:
        """Operator action: the syringe exchanged for a full one without stopping the pump, as a
        nurse does at the near-empty warning (idealised: the seconds of a real exchange are not
        modelled, the infusion goes on at its rate). An empty syringe's ALARM is not cleared
        (that needs CLEAR_ALARM and RUN, see :meth:`load_syringe`)."""
        self._run_to(t_s)
        self._remaining_ul = float(self._config.syringe_volume_ul)
        self._alarms &= ~PumpAlarm.SYRINGE_NEAR_EMPTY
        self._check_level()
        self._update_error_register()

    def reconfigure(self, t_s: float, config: PumpConfig) -> None:
        """Replace the configuration (SDO writes); only outside OPERATIONAL. The syringe
        contents are kept (clipped to the new syringe volume)."""
        self._run_to(t_s)
        if not isinstance(config, PumpConfig):
            raise PumpError(f"config: must be a PumpConfig, got {type(config).__name__}")
        if self._nmt is NmtState.OPERATIONAL:
            raise PumpStateError("nmt_state: reconfigure needs a state other than OPERATIONAL")
        self._config = config
        self._near_empty_ul = config.near_empty_threshold_ul
        self._remaining_ul = min(self._remaining_ul, float(config.syringe_volume_ul))
        self._alarms &= ~(PumpAlarm.SYRINGE_NEAR_EMPTY | PumpAlarm.SYRINGE_EMPTY)
        self._check_level()
        self._update_error_register()

    # ---------------------------------------------------------------- internals: commands

    def _apply(self, command: PumpCommand, argument: int) -> str | None:
        """Apply an accepted-if-possible command; returns the rejection reason or None."""
        cfg = self._config
        if argument != 0 and command not in _WITH_ARGUMENT:
            return f"argument must be 0, got {argument}"
        comm_fault = bool(int(self._alarms) & _COMM_FAULT_BITS)
        if command in _DELIVERING:
            if self._state is PumpState.ALARM:
                return "not allowed in state ALARM (CLEAR_ALARM first)"
            if comm_fault:
                return "not allowed in a communication fault (CLEAR_ALARM first)"
        if command is PumpCommand.RUN:
            if self._state is PumpState.STOPPED:
                self._state = PumpState.INFUSING
            elif self._state is PumpState.BOLUS:
                self._bolus_return = PumpState.INFUSING
        elif command is PumpCommand.STOP:
            if comm_fault:
                self._fallback_stop()
            elif self._state in (PumpState.INFUSING, PumpState.BOLUS):
                self._state = PumpState.STOPPED
                self._bolus_remaining_ul = 0.0
        elif command is PumpCommand.SET_RATE:
            if argument > cfg.max_rate_ul_h:
                return f"rate_ul_h: {argument} exceeds the maximum {cfg.max_rate_ul_h} uL/h"
            self._set_rate_ul_h = argument
        elif command is PumpCommand.BOLUS:
            if argument == 0:
                return "volume_ul: 0 is below the minimum 1 uL"
            if argument > cfg.syringe_volume_ul:
                return (
                    f"volume_ul: {argument} exceeds the syringe volume {cfg.syringe_volume_ul} uL"
                )
            if self._state is PumpState.BOLUS:
                return "not allowed in state BOLUS"
            self._bolus_return = self._state
            self._bolus_remaining_ul = float(argument)
            self._state = PumpState.BOLUS
        elif command is PumpCommand.RESET_VOLUME:
            self._infused_ul = 0.0
        elif command is PumpCommand.SILENCE_ALARM:
            if self._alarms & SOUNDING:
                self._alarms |= PumpAlarm.SILENCED
        elif command is PumpCommand.CLEAR_ALARM:
            return self._clear_alarm()
        return None

    def _clear_alarm(self) -> str | None:
        persisting = []
        if self._occlusion_present:
            persisting.append("occlusion present")
        if self._alarms & PumpAlarm.SYRINGE_EMPTY:
            persisting.append("syringe empty")
        if self._hb_lost:
            persisting.append("controller heartbeat missing")
        if persisting:
            return "cause persists: " + ", ".join(persisting)
        self._alarms &= ~(PumpAlarm.OCCLUSION | COMM_FAULT | PumpAlarm.SILENCED)
        self._hold_deadline_s = None
        if self._state is PumpState.ALARM:
            self._state = PumpState.STOPPED
        self._update_error_register()
        return None

    def _reject(self, text: str) -> CommandResult:
        self._rejected_pending = True
        self._emit(
            EmcyCode.COMMAND_REJECTED, text, ErrorRegister.GENERIC | ErrorRegister.MANUFACTURER
        )
        return CommandResult.REJECTED

    # ---------------------------------------------------------------- internals: faults

    def _raise_alarm(self, bit: PumpAlarm) -> None:
        self._alarms = (self._alarms | bit) & ~PumpAlarm.SILENCED

    def _enter_alarm(self) -> None:
        self._state = PumpState.ALARM
        self._bolus_remaining_ul = 0.0
        self._hold_deadline_s = None

    def _fallback_stop(self) -> None:
        self._enter_alarm()
        self._set_rate_ul_h = 0

    def _comm_fault(self, bit: PumpAlarm, text: str) -> None:
        already = bool(self._alarms & COMM_FAULT)
        if not self._alarms & bit:
            self._raise_alarm(bit)
            self._emit(EmcyCode.HEARTBEAT, text)
        if already:
            return
        holding = self._state is PumpState.INFUSING or (
            self._state is PumpState.BOLUS and self._bolus_return is PumpState.INFUSING
        )
        if self._config.fallback is FallbackPolicy.HOLD and holding and self._config.hold_max_s > 0:
            self._state = PumpState.INFUSING
            self._bolus_remaining_ul = 0.0
            self._hold_deadline_s = self._t_s + self._config.hold_max_s
        else:
            self._fallback_stop()

    def _check_level(self) -> None:
        if self._remaining_ul <= self._config.near_empty_threshold_ul and not (
            self._alarms & PumpAlarm.SYRINGE_NEAR_EMPTY
        ):
            self._raise_alarm(PumpAlarm.SYRINGE_NEAR_EMPTY)
            self._emit(EmcyCode.NEAR_EMPTY, f"syringe near empty: {self._remaining_ul:.0f} uL left")
        if self._remaining_ul <= 0.0 and not self._alarms & PumpAlarm.SYRINGE_EMPTY:
            self._raise_alarm(PumpAlarm.SYRINGE_EMPTY)
            self._enter_alarm()
            self._emit(EmcyCode.EMPTY, "syringe empty, infusion stopped")

    def _emit(self, code: EmcyCode, text: str, extra: ErrorRegister = ErrorRegister.NONE) -> None:
        self._update_error_register(report_reset=False)
        self._emcy.append(EmcyEvent(self._t_s, code, self._error_register | extra, text))

    def _update_error_register(self, report_reset: bool = True) -> None:
        register = ErrorRegister.NONE
        if self._alarms & SOUNDING:
            register |= ErrorRegister.GENERIC
        if self._alarms & COMM_FAULT:
            register |= ErrorRegister.COMMUNICATION
        if self._alarms & (
            PumpAlarm.OCCLUSION | PumpAlarm.SYRINGE_NEAR_EMPTY | PumpAlarm.SYRINGE_EMPTY
        ):
            register |= ErrorRegister.MANUFACTURER
        was = self._error_register
        self._error_register = register
        if report_reset and was and not register:
            self._emcy.append(
                EmcyEvent(self._t_s, EmcyCode.NO_ERROR, register, "error reset: no error left")
            )

    # ---------------------------------------------------------------- internals: NMT

    def _leave_operational(self) -> None:
        if self._state in (PumpState.INFUSING, PumpState.BOLUS):
            if self._alarms & COMM_FAULT:
                self._fallback_stop()
            else:
                self._state = PumpState.STOPPED
        self._bolus_remaining_ul = 0.0
        self._hold_deadline_s = None
        self._cmd_deadline_s = None
        self._dropped_in_a_row = 0

    def _reset_communication(self) -> None:
        self._cmd_deadline_s = None
        self._hb_deadline_s = None
        self._hb_lost = False
        self._dropped_in_a_row = 0
        self._last_cmd = None

    def _reset_application(self) -> None:
        self._state = PumpState.STOPPED
        self._set_rate_ul_h = 0
        self._cmd_seq_ack = 0
        self._rejected_pending = False
        self._alarms &= PumpAlarm.SYRINGE_NEAR_EMPTY | PumpAlarm.SYRINGE_EMPTY
        if self._alarms & PumpAlarm.SYRINGE_EMPTY:
            self._state = PumpState.ALARM
        if self._occlusion_present:
            self._alarms |= PumpAlarm.OCCLUSION
            self._state = PumpState.ALARM
        self._update_error_register()

    # ---------------------------------------------------------------- internals: time

    def _run_to(self, t_s: float) -> None:
        """Integrate to ``t_s``, handling every event inside the interval at its exact time."""
        if not math.isfinite(t_s):
            raise PumpError(f"t_s: must be finite, got {t_s!r}")
        if t_s < self._t_s:
            raise PumpError(f"t_s: {t_s} is before the pump's time {self._t_s} s")
        # an event within the tolerance of the target is taken at the target; a later one
        # cannot come first, so only the events due by ``limit`` are ranked
        limit = t_s + TIME_TOLERANCE_S
        while True:
            now = self._t_s
            ul_per_s = self.rate_ul_h / 3600.0
            # (time, priority, kind) of the events due, each at the target at the latest
            due: list[tuple[float, int, str]] = []
            if ul_per_s > 0.0:
                if not int(self._alarms) & _NEAR_EMPTY_BIT:
                    t = now + max(self._remaining_ul - self._near_empty_ul, 0.0) / ul_per_s
                    if t <= limit:
                        due.append((min(t, t_s), 1, "near_empty"))
                t = now + self._remaining_ul / ul_per_s
                if t <= limit:
                    due.append((min(t, t_s), 0, "empty"))
                if self._state is PumpState.BOLUS:
                    t = now + self._bolus_remaining_ul / ul_per_s
                    if t <= limit:
                        due.append((min(t, t_s), 2, "bolus_end"))
            if self._nmt is NmtState.OPERATIONAL:
                # the deadlines, written out (the hot path: a few times per pump and tick); one
                # already past is due now (now <= t_s <= limit: only the deadline is compared)
                if (deadline := self._hold_deadline_s) is not None and deadline <= limit:
                    due.append((min(max(deadline, now), t_s), 3, "hold"))
                if (deadline := self._cmd_deadline_s) is not None and deadline <= limit:
                    due.append((min(max(deadline, now), t_s), 4, "cmd_timeout"))
                if (deadline := self._hb_deadline_s) is not None and deadline <= limit:
                    due.append((min(max(deadline, now), t_s), 5, "heartbeat"))
            if not due:
                if t_s != now:
                    self._deliver(ul_per_s * (t_s - now), "target")
                    self._t_s = t_s
                return
            # the earliest event comes first (the lower priority at the same time); every event
            # is due by the target, so the target itself is reached once none is left
            t_event, _, kind = min(due)
            self._deliver(ul_per_s * (t_event - now), kind)
            self._t_s = t_event
            self._handle_event(kind)

    def _deliver(self, volume_ul: float, kind: str) -> None:
        """Deliver ``volume_ul``; at a volume event the level lands exactly on its target."""
        level_after: float | None = None  # set at a level event
        if kind == "empty":
            level_after = 0.0
        elif kind == "near_empty":
            level_after = self._config.near_empty_threshold_ul
        if level_after is not None:
            volume_ul = self._remaining_ul - level_after
        elif kind == "bolus_end":
            volume_ul = self._bolus_remaining_ul
        volume_ul = min(max(volume_ul, 0.0), self._remaining_ul)
        if volume_ul == 0.0:
            return
        self._remaining_ul = self._remaining_ul - volume_ul if level_after is None else level_after
        self._infused_ul += volume_ul
        self._delivery_ul += volume_ul
        self._delivery_ug += volume_ul * self._config.concentration_ug_ml / 1000.0
        if self._state is PumpState.BOLUS:
            bolus_after = self._bolus_remaining_ul - volume_ul
            self._bolus_remaining_ul = 0.0 if kind == "bolus_end" else max(bolus_after, 0.0)

    def _handle_event(self, kind: str) -> None:
        if kind in ("empty", "near_empty"):
            self._check_level()
        elif kind == "bolus_end":
            self._state = self._bolus_return
        elif kind == "hold":
            self._fallback_stop()
            self._emit(
                EmcyCode.HOLD_EXPIRED,
                f"hold_max {self._config.hold_max_s} s expired, infusion stopped",
            )
        elif kind == "cmd_timeout":
            self._cmd_deadline_s = None
            self._comm_fault(
                PumpAlarm.COMMAND_TIMEOUT,
                f"no valid PUMP_CMD for {self._config.cmd_timeout_ms} ms",
            )
        elif kind == "heartbeat":
            self._hb_deadline_s = None
            self._hb_lost = True
            self._comm_fault(
                PumpAlarm.COMMAND_TIMEOUT,
                f"controller heartbeat missing for {self._config.consumer_heartbeat_ms} ms",
            )
