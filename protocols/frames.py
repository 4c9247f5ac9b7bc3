"""Frame value types of TIVA-CAN v1 (PROTOCOL.md section 2) and their codec.

Every frame is a frozen dataclass whose fields hold what the wire holds, as integers in wire
units (``bis_x10`` is BIS times 10, ``rate_ul_h`` is uL/h), plus read-only properties for the
physical values (``bis``, ``rate_ml_h``), where 0xFFFF "no value" reads as ``None``. Building a
frame checks every field against its wire range and raises :class:`~protocols.errors.EncodeError`
(frame, field, limit, value); ``encode()`` then returns the data bytes. ``decode(cob_id, data)``
(this module's, dispatching on the COB-ID, or each type's classmethod) refuses bad bytes with a
:class:`~protocols.errors.DecodeError` (COB-ID, field, value) and an unknown COB-ID with an
:class:`~protocols.errors.UnknownCobIdError`.

Process frames (``SIM_CLOCK``, ``SIM_ACK``, the PDOs) carry the E2E Profile 11 header in bytes
0-1: their ``counter`` field is the E2E counter, ``encode()`` computes the CRC and ``decode()``
verifies it (:class:`~protocols.errors.E2ECrcError`). The sequence rules live in
:class:`~protocols.e2e_p11.E2EReceiver`, the sender's counter in
:class:`~protocols.e2e_p11.E2ECounter`. ``EMCY``, ``NMT`` and heartbeat are plain CiA 301.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import math
import operator
import struct
from collections.abc import Callable
from typing import ClassVar, Final, TypeAlias, TypeVar

from protocols.e2e_p11 import COUNTER_MAX, E2E_LENGTH, e2e_check, e2e_counter, e2e_protect
from protocols.errors import DecodeError, E2ECrcError, EncodeError, UnknownCobIdError
from protocols.ids import (
    COB_BIS_PROC1,
    COB_BIS_PROC2,
    COB_BIS_PROC3,
    COB_NMT,
    COB_SIM_ACK,
    COB_SIM_CLOCK,
    EMCY_BASE,
    HEARTBEAT_BASE,
    NODE_ID_MAX,
    NODE_ID_MIN,
    PUMP_NODE_IDS,
    RPDO1_BASE,
    TPDO1_BASE,
    TPDO2_BASE,
)

__all__ = [
    "NO_VALUE",
    "BisFlags",
    "BisProc1",
    "BisProc2",
    "BisProc3",
    "ClockMode",
    "ClockState",
    "Emcy",
    "EmcyCode",
    "ErrorRegister",
    "Frame",
    "Heartbeat",
    "Nmt",
    "NmtCommand",
    "NmtState",
    "PumpAlarm",
    "PumpCmd",
    "PumpCommand",
    "PumpState",
    "PumpStatus",
    "PumpVolume",
    "SimAck",
    "SimClock",
    "decode",
]

#: "no value" in any u16 measurement (PROTOCOL.md section 5; also PUMP_VOLUME's syringe remaining)
NO_VALUE: Final = 0xFFFF
_U8: Final = 0xFF
_U16: Final = 0xFFFF
_U24: Final = 0xFF_FFFF
_U32: Final = 0xFFFF_FFFF
#: largest BIS, SQI and SR in wire units (100.0, 100.0 %, 100.0 %)
_PERCENT_X10_MAX: Final = 1000

# payload layouts, bytes 2-7 of the E2E frames (bytes 0-1 are the E2E header)
_SIM_CLOCK: Final = struct.Struct("<IBB")  # t_ms, mode, state
_SIM_ACK: Final = struct.Struct("<IBB")  # t_ms, node_id, reserved
_PUMP_CMD: Final = struct.Struct("<BBI")  # command, cmd_seq, argument
_PUMP_STATUS: Final = struct.Struct("<BBHBB")  # state, alarms, rate bits 0-15, 16-23, seq ack
_PUMP_VOLUME: Final = struct.Struct("<IH")  # volume infused, syringe remaining
_BIS_3U16: Final = struct.Struct("<HHH")  # BIS_PROC1 and BIS_PROC2
_BIS_PROC3: Final = struct.Struct("<BBHH")  # flags, burst count, impedance, reserved
# plain CiA 301 frames, whole data field
_EMCY: Final = struct.Struct("<HB5s")  # error code, error register, manufacturer specific
_NMT: Final = struct.Struct("<BB")  # command specifier, node id
_HEARTBEAT: Final = struct.Struct("<B")  # NMT state

_EMCY_LENGTH: Final = _EMCY.size


class ClockMode(enum.IntEnum):
    """SIM_CLOCK byte 6."""

    REAL_TIME = 0
    LOCKSTEP = 1


class ClockState(enum.IntEnum):
    """SIM_CLOCK byte 7."""

    RUNNING = 0
    FINISHED = 1


class PumpCommand(enum.IntEnum):
    """PUMP_CMD byte 2, the multiplexer."""

    KEEPALIVE = 0
    RUN = 1
    STOP = 2
    SET_RATE = 3
    BOLUS = 4
    RESET_VOLUME = 5
    SILENCE_ALARM = 6
    CLEAR_ALARM = 7


class PumpState(enum.IntEnum):
    """PUMP_STATUS byte 2."""

    STOPPED = 0
    INFUSING = 1
    BOLUS = 2
    ALARM = 3


class PumpAlarm(enum.IntFlag):
    """PUMP_STATUS byte 3."""

    OCCLUSION = 0x01
    SYRINGE_NEAR_EMPTY = 0x02
    SYRINGE_EMPTY = 0x04
    COMMAND_TIMEOUT = 0x08
    COMMAND_REJECTED = 0x10
    E2E_FAULT = 0x20
    NOT_OPERATIONAL = 0x40
    SILENCED = 0x80


class BisFlags(enum.IntFlag):
    """BIS_PROC3 byte 2 (bits 4-7 are reserved and must be 0)."""

    BIS_VALID = 0x01
    LEAD_OFF = 0x02
    ARTIFACT = 0x04
    IMPEDANCE_CHECK = 0x08


class NmtCommand(enum.IntEnum):
    """NMT command specifier (CiA 301)."""

    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(enum.IntEnum):
    """NMT state in a heartbeat (CiA 301)."""

    BOOTUP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


class EmcyCode(enum.IntEnum):
    """EMCY error codes used by TIVA-CAN (any u16 is valid on the wire); 0xFF02..0xFF05 are the
    pump's manufacturer-specific codes (which alarm sends which: ``patient_emulator.pump``)."""

    NO_ERROR = 0x0000  #: error reset (CiA 301)
    HEARTBEAT = 0x8130  #: life guard or heartbeat error (CiA 301): pump comm-fault
    COMMAND_REJECTED = 0xFF01  #: pump refused a command (PROTOCOL.md 4.3)
    NEAR_EMPTY = 0xFF02  #: pump: syringe near empty
    EMPTY = 0xFF03  #: pump: syringe empty, infusion stopped
    OCCLUSION = 0xFF04  #: pump: occlusion, infusion stopped
    HOLD_EXPIRED = 0xFF05  #: pump: hold_max expired in a comm-fault, infusion stopped
    BIS_INVALID_OR_STALE = 0xFF10  #: controller holds its rates (PROTOCOL.md 5)
    #: secure profile: frames refused by authentication (PROTOCOL.md 9.4; rate-limited)
    SECURITY_REFUSED = 0xFF20


class ErrorRegister(enum.IntFlag):
    """EMCY byte 2, the producer's CiA 301 object 0x1001 (the bits TIVA-CAN uses)."""

    NONE = 0
    GENERIC = 0x01
    COMMUNICATION = 0x10
    MANUFACTURER = 0x80


# ---------------------------------------------------------------------------------------------
# field checks (construction) and their translation into decode errors

_E = TypeVar("_E", bound=enum.IntEnum)
_Fl = TypeVar("_Fl", bound=enum.IntFlag)


def _int(frame: str, field: str, value: object, lo: int, hi: int, unit: str = "") -> int:
    if type(value) is int and lo <= value <= hi:  # the common case, checked first
        return value
    limit = f"{lo}..{hi}{' ' + unit if unit else ''}"
    if isinstance(value, bool) or not isinstance(value, int):
        raise EncodeError(frame, field, f"an integer {limit}", value)
    if not lo <= value <= hi:
        raise EncodeError(frame, field, limit, value)
    return int(value)


def _measure(frame: str, field: str, value: object, hi: int, unit: str = "") -> int:
    """A u16 measurement 0..hi, or NO_VALUE."""
    if value == NO_VALUE and isinstance(value, int) and not isinstance(value, bool):
        return NO_VALUE
    try:
        return _int(frame, field, value, 0, hi, unit)
    except EncodeError as e:
        raise EncodeError(frame, field, f"{e.limit} or {NO_VALUE} (no value)", value) from None


def _enum(frame: str, field: str, value: object, kind: type[_E]) -> _E:
    if isinstance(value, kind):
        return value
    if not isinstance(value, bool) and isinstance(value, int):
        try:
            return kind(value)
        except ValueError:
            pass
    members = ", ".join(f"{m.value} {m.name}" for m in kind)
    raise EncodeError(frame, field, f"one of {members}", value)


@functools.cache
def _mask(kind: type[enum.IntFlag]) -> int:
    return functools.reduce(operator.or_, (member.value for member in kind), 0)


#: every bit of the alarms and of the BIS flags (the common case's checks)
_PUMP_ALARM_BITS: Final = _mask(PumpAlarm)
_BIS_FLAG_BITS: Final = _mask(BisFlags)


def _flags(frame: str, field: str, value: object, kind: type[_Fl]) -> _Fl:
    mask = _mask(kind)
    if isinstance(value, bool) or not isinstance(value, int) or int(value) & ~mask or value < 0:
        raise EncodeError(frame, field, f"a combination of the bits 0x{mask:02X}", value)
    return value if type(value) is kind else kind(value)


def _node_id(frame: str, value: object) -> int:
    return _int(frame, "node_id", value, NODE_ID_MIN, NODE_ID_MAX)


def _pump_node_id(frame: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value not in PUMP_NODE_IDS:
        raise EncodeError(
            frame, "node_id", "one of " + ", ".join(f"0x{n:02X}" for n in PUMP_NODE_IDS), value
        )
    return value


def _counter(frame: str, value: object) -> int:
    return _int(frame, "counter", value, 0, COUNTER_MAX)


_T = TypeVar("_T")


def _build(cob_id: int, factory: Callable[..., _T], **fields: object) -> _T:
    """Build a frame from decoded fields, reporting a bad field as a DecodeError."""
    try:
        return factory(**fields)
    except EncodeError as e:
        raise DecodeError(cob_id, e.field, e.value, f"must be {e.limit}") from None


def _check_dlc(cob_id: int, data: bytes | bytearray, dlc: int) -> None:
    if len(data) != dlc:
        raise DecodeError(cob_id, "dlc", len(data), f"must be {dlc}")


def _expect_cob_id(cob_id: int, frame: str, valid: range | tuple[int, ...]) -> None:
    if cob_id not in valid:
        if isinstance(valid, range):
            where = f"0x{valid.start:03X}..0x{valid.stop - 1:03X}"
        else:
            where = " or ".join(f"0x{c:03X}" for c in valid)
        raise DecodeError(cob_id, "cob_id", f"0x{cob_id:03X}", f"{frame} is sent on {where}")


def _e2e_encode(cob_id: int, counter: int, layout: struct.Struct, *values: int) -> bytes:
    buffer = bytearray(E2E_LENGTH)
    layout.pack_into(buffer, 2, *values)
    e2e_protect(buffer, cob_id, counter)
    return bytes(buffer)


def _e2e_open(
    cob_id: int, data: bytes | bytearray, layout: struct.Struct
) -> tuple[int, tuple[int, ...]]:
    """Check DLC, E2E header and counter range; return the counter and the payload fields."""
    _check_dlc(cob_id, data, E2E_LENGTH)
    counter = e2e_counter(data)
    if counter > COUNTER_MAX:
        raise DecodeError(cob_id, "counter", counter, f"must be 0..{COUNTER_MAX}")
    if not e2e_check(data, cob_id):
        expected = bytearray(data)
        e2e_protect(expected, cob_id, counter)
        if expected[1] != data[1]:
            raise E2ECrcError(
                cob_id,
                "data_id_nibble",
                data[1] >> 4,
                f"expected {expected[1] >> 4} for DataID 0x{cob_id:03X}",
            )
        raise E2ECrcError(
            cob_id, "crc", f"0x{data[0]:02X}", f"expected 0x{expected[0]:02X} (E2E Profile 11)"
        )
    return counter, layout.unpack_from(data, 2)


def _tenths(value: int) -> float | None:
    return None if value == NO_VALUE else value / 10


def _hundredths(value: int) -> float | None:
    return None if value == NO_VALUE else value / 100


def _quantise(frame: str, field: str, value: float | None, per_unit: int) -> int:
    """``value`` in wire units (``value * per_unit`` rounded), NO_VALUE for None."""
    if value is None:
        return NO_VALUE
    if not math.isfinite(value):
        raise EncodeError(frame, field, "a finite number or None (no value)", value)
    return round(value * per_unit)


# ---------------------------------------------------------------------------------------------
# simulation clock (section 6)


@dataclasses.dataclass(frozen=True, slots=True)
class SimClock:
    """SIM_CLOCK (0x010), emulator -> all, every simulation tick.

    Attributes
    ----------
    t_ms
        Simulation time in ms, u32.
    mode
        Real time or lockstep.
    state
        Running or finished.
    counter
        E2E counter 0..14.
    """

    NAME: ClassVar[str] = "SIM_CLOCK"
    t_ms: int
    mode: ClockMode
    state: ClockState = ClockState.RUNNING
    counter: int = dataclasses.field(default=0, kw_only=True)

    def __post_init__(self) -> None:
        _int(self.NAME, "t_ms", self.t_ms, 0, _U32, "ms")
        object.__setattr__(self, "mode", _enum(self.NAME, "mode", self.mode, ClockMode))
        object.__setattr__(self, "state", _enum(self.NAME, "state", self.state, ClockState))
        _counter(self.NAME, self.counter)

    @property
    def cob_id(self) -> int:
        """0x010."""
        return COB_SIM_CLOCK

    @property
    def t_s(self) -> float:
        """Simulation time in s."""
        return self.t_ms / 1000

    def encode(self) -> bytes:
        """The 8 data bytes, E2E header included."""
        return _e2e_encode(
            COB_SIM_CLOCK, self.counter, _SIM_CLOCK, self.t_ms, self.mode, self.state
        )

    @classmethod
    def decode(cls, cob_id: int, data: bytes | bytearray) -> SimClock:
        """Decode and verify SIM_CLOCK data bytes received on ``cob_id``."""
        _expect_cob_id(cob_id, cls.NAME, (COB_SIM_CLOCK,))
        counter, (t_ms, mode, state) = _e2e_open(cob_id, data, _SIM_CLOCK)
        return _build(cob_id, cls, t_ms=t_ms, mode=mode, state=state, counter=counter)


@dataclasses.dataclass(frozen=True, slots=True)
class SimAck:
    """SIM_ACK (0x011), controller -> emulator, once per tick in lockstep.

    Attributes
    ----------
    t_ms
        The simulation time acknowledged, ms, u32.
    node_id
        The acknowledging node (the controller, 0x01).
    counter
        E2E counter 0..14.
    """

    NAME: ClassVar[str] = "SIM_ACK"
    t_ms: int
    node_id: int
    counter: int = dataclasses.field(default=0, kw_only=True)

    def __post_init__(self) -> None:
        _int(self.NAME, "t_ms", self.t_ms, 0, _U32, "ms")
        _node_id(self.NAME, self.node_id)
        _counter(self.NAME, self.counter)

    @property
    def cob_id(self) -> int:
        """0x011."""
        return COB_SIM_ACK

    @property
    def t_s(self) -> float:
        """The simulation time acknowledged, s."""
        return self.t_ms / 1000

    def encode(self) -> bytes:
        """The 8 data bytes, E2E header included (byte 7 reserved, 0)."""
        return _e2e_encode(COB_SIM_ACK, self.counter, _SIM_ACK, self.t_ms, self.node_id, 0)

    @classmethod
    def decode(cls, cob_id: int, data: bytes | bytearray) -> SimAck:
        """Decode and verify SIM_ACK data bytes received on ``cob_id``."""
        _expect_cob_id(cob_id, cls.NAME, (COB_SIM_ACK,))
        counter, (t_ms, node_id, reserved) = _e2e_open(cob_id, data, _SIM_ACK)
        if reserved:
            raise DecodeError(cob_id, "reserved", reserved, "must be 0")
        return _build(cob_id, cls, t_ms=t_ms, node_id=node_id, counter=counter)


# ---------------------------------------------------------------------------------------------
# syringe pump (section 4)

_ARGUMENT_NAMES: Final = {PumpCommand.SET_RATE: "rate_ul_h", PumpCommand.BOLUS: "bolus_volume_ul"}
_ARGUMENT_UNITS: Final = {PumpCommand.SET_RATE: "uL/h", PumpCommand.BOLUS: "uL"}


_PUMP_CMD_COBS: Final = tuple(RPDO1_BASE + n for n in PUMP_NODE_IDS)
_PUMP_STATUS_COBS: Final = tuple(TPDO1_BASE + n for n in PUMP_NODE_IDS)
_PUMP_VOLUME_COBS: Final = tuple(TPDO2_BASE + n for n in PUMP_NODE_IDS)


@dataclasses.dataclass(frozen=True, slots=True)
class PumpCmd:
    """PUMP_CMD (RPDO1, 0x200 + pump id), controller -> pump, multiplexed by ``command``.

    Attributes
    ----------
    node_id
        The pump (0x21 propofol, 0x22 remifentanil).
    command
        The multiplexer.
    cmd_seq
        Incremented by the sender for every new command (not for KEEPALIVE repeats), u8.
    argument
        SET_RATE: rate in uL/h; BOLUS: volume in uL; u32; 0 for every other command.
    counter
        E2E counter 0..14.
    """

    NAME: ClassVar[str] = "PUMP_CMD"
    node_id: int
    command: PumpCommand
    cmd_seq: int
    argument: int = 0
    counter: int = dataclasses.field(default=0, kw_only=True)

    def __post_init__(self) -> None:
        # the common case first: every field already of its type and in range (no call)
        if (
            type(self.node_id) is int
            and self.node_id in PUMP_NODE_IDS
            and type(self.command) is PumpCommand
            and type(self.cmd_seq) is int
            and 0 <= self.cmd_seq <= _U8
            and type(self.argument) is int
            and 0 <= self.argument <= _U32
            and (self.argument == 0 or self.command in _ARGUMENT_NAMES)
            and type(self.counter) is int
            and 0 <= self.counter <= COUNTER_MAX
        ):
            return
        _pump_node_id(self.NAME, self.node_id)
        command = _enum(self.NAME, "command", self.command, PumpCommand)
        object.__setattr__(self, "command", command)
        _int(self.NAME, "cmd_seq", self.cmd_seq, 0, _U8)
        if command in _ARGUMENT_NAMES:
            _int(
                self.NAME,
                _ARGUMENT_NAMES[command],
                self.argument,
                0,
                _U32,
                _ARGUMENT_UNITS[command],
            )
        elif self.argument != 0:
            raise EncodeError(self.NAME, "argument", f"0 for {command.name}", self.argument)
        _counter(self.NAME, self.counter)

    @classmethod
    def set_rate(cls, node_id: int, cmd_seq: int, rate_ul_h: int, *, counter: int = 0) -> PumpCmd:
        """SET_RATE to ``rate_ul_h`` uL/h."""
        return cls(node_id, PumpCommand.SET_RATE, cmd_seq, rate_ul_h, counter=counter)

    @classmethod
    def bolus(cls, node_id: int, cmd_seq: int, volume_ul: int, *, counter: int = 0) -> PumpCmd:
        """BOLUS of ``volume_ul`` uL."""
        return cls(node_id, PumpCommand.BOLUS, cmd_seq, volume_ul, counter=counter)

    @property
    def cob_id(self) -> int:
        """0x221 or 0x222."""
        return RPDO1_BASE + self.node_id

    @property
    def rate_ul_h(self) -> int | None:
        """The commanded rate in uL/h for SET_RATE, else None."""
        return self.argument if self.command is PumpCommand.SET_RATE else None

    @property
    def rate_ml_h(self) -> float | None:
        """The commanded rate in mL/h for SET_RATE, else None."""
        return self.argument / 1000 if self.command is PumpCommand.SET_RATE else None

    @property
    def bolus_volume_ul(self) -> int | None:
        """The bolus volume in uL for BOLUS, else None."""
        return self.argument if self.command is PumpCommand.BOLUS else None

    def encode(self) -> bytes:
        """The 8 data bytes, E2E header included."""
        return _e2e_encode(
            self.cob_id, self.counter, _PUMP_CMD, self.command, self.cmd_seq, self.argument
        )

    @classmethod
    def decode(cls, cob_id: int, data: bytes | bytearray) -> PumpCmd:
        """Decode and verify PUMP_CMD data bytes received on ``cob_id``."""
        _expect_cob_id(cob_id, cls.NAME, _PUMP_CMD_COBS)
        counter, (command, cmd_seq, argument) = _e2e_open(cob_id, data, _PUMP_CMD)
        return _build(
            cob_id,
            cls,
            node_id=cob_id - RPDO1_BASE,
            command=command,
            cmd_seq=cmd_seq,
            argument=argument,
            counter=counter,
        )


@dataclasses.dataclass(frozen=True, slots=True)
class PumpStatus:
    """PUMP_STATUS (TPDO1, 0x180 + pump id), pump -> controller, 1 s and on change.

    Attributes
    ----------
    node_id
        The pump (0x21 propofol, 0x22 remifentanil).
    state
        Stopped, infusing, bolus, alarm.
    alarms
        Alarm bits.
    rate_ul_h
        Actual rate in uL/h, u24.
    cmd_seq_ack
        The last accepted CmdSeq, u8.
    counter
        E2E counter 0..14.
    """

    NAME: ClassVar[str] = "PUMP_STATUS"
    node_id: int
    state: PumpState
    alarms: PumpAlarm
    rate_ul_h: int
    cmd_seq_ack: int
    counter: int = dataclasses.field(default=0, kw_only=True)

    def __post_init__(self) -> None:
        # the common case first: every field already of its type and in range (no call)
        if (
            type(self.node_id) is int
            and self.node_id in PUMP_NODE_IDS
            and type(self.state) is PumpState
            and type(self.alarms) is PumpAlarm
            and self.alarms >= 0
            and not int(self.alarms) & ~_PUMP_ALARM_BITS
            and type(self.rate_ul_h) is int
            and 0 <= self.rate_ul_h <= _U24
            and type(self.cmd_seq_ack) is int
            and 0 <= self.cmd_seq_ack <= _U8
            and type(self.counter) is int
            and 0 <= self.counter <= COUNTER_MAX
        ):
            return
        _pump_node_id(self.NAME, self.node_id)
        object.__setattr__(self, "state", _enum(self.NAME, "state", self.state, PumpState))
        object.__setattr__(self, "alarms", _flags(self.NAME, "alarms", self.alarms, PumpAlarm))
        _int(self.NAME, "rate_ul_h", self.rate_ul_h, 0, _U24, "uL/h")
        _int(self.NAME, "cmd_seq_ack", self.cmd_seq_ack, 0, _U8)
        _counter(self.NAME, self.counter)

    @property
    def cob_id(self) -> int:
        """0x1A1 or 0x1A2."""
        return TPDO1_BASE + self.node_id

    @property
    def rate_ml_h(self) -> float:
        """Actual rate in mL/h."""
        return self.rate_ul_h / 1000

    def encode(self) -> bytes:
        """The 8 data bytes, E2E header included."""
        return _e2e_encode(
            self.cob_id,
            self.counter,
            _PUMP_STATUS,
            self.state,
            self.alarms,
            self.rate_ul_h & 0xFFFF,
            self.rate_ul_h >> 16,
            self.cmd_seq_ack,
        )

    @classmethod
    def decode(cls, cob_id: int, data: bytes | bytearray) -> PumpStatus:
        """Decode and verify PUMP_STATUS data bytes received on ``cob_id``."""
        _expect_cob_id(cob_id, cls.NAME, _PUMP_STATUS_COBS)
        counter, (state, alarms, rate_lo, rate_hi, seq_ack) = _e2e_open(cob_id, data, _PUMP_STATUS)
        return _build(
            cob_id,
            cls,
            node_id=cob_id - TPDO1_BASE,
            state=state,
            alarms=alarms,
            rate_ul_h=rate_lo | rate_hi << 16,
            cmd_seq_ack=seq_ack,
            counter=counter,
        )


@dataclasses.dataclass(frozen=True, slots=True)
class PumpVolume:
    """PUMP_VOLUME (TPDO2, 0x280 + pump id), pump -> controller, 1 s.

    Attributes
    ----------
    node_id
        The pump (0x21 propofol, 0x22 remifentanil).
    volume_infused_ul
        Volume infused since RESET_VOLUME in uL, u32.
    syringe_remaining_x10_ml
        Syringe remaining in 0.1 mL, u16; NO_VALUE if unknown.
    counter
        E2E counter 0..14.
    """

    NAME: ClassVar[str] = "PUMP_VOLUME"
    node_id: int
    volume_infused_ul: int
    syringe_remaining_x10_ml: int
    counter: int = dataclasses.field(default=0, kw_only=True)

    def __post_init__(self) -> None:
        # the common case first: every field already of its type and in range (no call)
        if (
            type(self.node_id) is int
            and self.node_id in PUMP_NODE_IDS
            and type(self.volume_infused_ul) is int
            and 0 <= self.volume_infused_ul <= _U32
            and type(self.syringe_remaining_x10_ml) is int
            and 0 <= self.syringe_remaining_x10_ml <= _U16 - 1
            and type(self.counter) is int
            and 0 <= self.counter <= COUNTER_MAX
        ):
            return
        _pump_node_id(self.NAME, self.node_id)
        _int(self.NAME, "volume_infused_ul", self.volume_infused_ul, 0, _U32, "uL")
        _measure(
            self.NAME,
            "syringe_remaining_x10_ml",
            self.syringe_remaining_x10_ml,
            _U16 - 1,
            "in 0.1 mL",
        )
        _counter(self.NAME, self.counter)

    @property
    def cob_id(self) -> int:
        """0x2A1 or 0x2A2."""
        return TPDO2_BASE + self.node_id

    @property
    def volume_infused_ml(self) -> float:
        """Volume infused since RESET_VOLUME in mL."""
        return self.volume_infused_ul / 1000

    @property
    def syringe_remaining_ml(self) -> float | None:
        """Syringe remaining in mL, None if unknown."""
        return _tenths(self.syringe_remaining_x10_ml)

    def encode(self) -> bytes:
        """The 8 data bytes, E2E header included."""
        return _e2e_encode(
            self.cob_id,
            self.counter,
            _PUMP_VOLUME,
            self.volume_infused_ul,
            self.syringe_remaining_x10_ml,
        )

    @classmethod
    def decode(cls, cob_id: int, data: bytes | bytearray) -> PumpVolume:
        """Decode and verify PUMP_VOLUME data bytes received on ``cob_id``."""
        _expect_cob_id(cob_id, cls.NAME, _PUMP_VOLUME_COBS)
        counter, (volume, remaining) = _e2e_open(cob_id, data, _PUMP_VOLUME)
        return _build(
            cob_id,
            cls,
            node_id=cob_id - TPDO2_BASE,
            volume_infused_ul=volume,
            syringe_remaining_x10_ml=remaining,
            counter=counter,
        )


# ---------------------------------------------------------------------------------------------
# BIS monitor (section 5)


@dataclasses.dataclass(frozen=True, slots=True)
class BisProc1:
    """BIS_PROC1 (TPDO1, 0x1B0), monitor -> controller, 1 s.

    Attributes
    ----------
    bis_x10
        BIS in 0.1 (0..1000), NO_VALUE if invalid.
    sqi_x10_pct
        Signal quality index in 0.1 % (0..1000), or NO_VALUE.
    sr_x10_pct
        Suppression ratio in 0.1 % (0..1000), or NO_VALUE.
    counter
        E2E counter 0..14.
    """

    NAME: ClassVar[str] = "BIS_PROC1"
    bis_x10: int
    sqi_x10_pct: int
    sr_x10_pct: int
    counter: int = dataclasses.field(default=0, kw_only=True)

    def __post_init__(self) -> None:
        # the common case first: every field already of its type and in range (no call)
        if (
            type(self.bis_x10) is int
            and (0 <= self.bis_x10 <= _PERCENT_X10_MAX or self.bis_x10 == NO_VALUE)
            and type(self.sqi_x10_pct) is int
            and (0 <= self.sqi_x10_pct <= _PERCENT_X10_MAX or self.sqi_x10_pct == NO_VALUE)
            and type(self.sr_x10_pct) is int
            and (0 <= self.sr_x10_pct <= _PERCENT_X10_MAX or self.sr_x10_pct == NO_VALUE)
            and type(self.counter) is int
            and 0 <= self.counter <= COUNTER_MAX
        ):
            return
        _measure(self.NAME, "bis_x10", self.bis_x10, _PERCENT_X10_MAX, "in 0.1")
        _measure(self.NAME, "sqi_x10_pct", self.sqi_x10_pct, _PERCENT_X10_MAX, "in 0.1 %")
        _measure(self.NAME, "sr_x10_pct", self.sr_x10_pct, _PERCENT_X10_MAX, "in 0.1 %")
        _counter(self.NAME, self.counter)

    @classmethod
    def from_physical(
        cls, bis: float | None, sqi_pct: float | None, sr_pct: float | None, *, counter: int = 0
    ) -> BisProc1:
        """Quantise physical values (rounded to the nearest 0.1; None = no value)."""
        n = cls.NAME
        return cls(
            _quantise(n, "bis", bis, 10),
            _quantise(n, "sqi_pct", sqi_pct, 10),
            _quantise(n, "sr_pct", sr_pct, 10),
            counter=counter,
        )

    @property
    def cob_id(self) -> int:
        """0x1B0."""
        return COB_BIS_PROC1

    @property
    def bis(self) -> float | None:
        """BIS 0..100, None if invalid."""
        return _tenths(self.bis_x10)

    @property
    def sqi_pct(self) -> float | None:
        """Signal quality index in %, None if no value."""
        return _tenths(self.sqi_x10_pct)

    @property
    def sr_pct(self) -> float | None:
        """Suppression ratio in %, None if no value."""
        return _tenths(self.sr_x10_pct)

    def encode(self) -> bytes:
        """The 8 data bytes, E2E header included."""
        return _e2e_encode(
            COB_BIS_PROC1, self.counter, _BIS_3U16, self.bis_x10, self.sqi_x10_pct, self.sr_x10_pct
        )

    @classmethod
    def decode(cls, cob_id: int, data: bytes | bytearray) -> BisProc1:
        """Decode and verify BIS_PROC1 data bytes received on ``cob_id``."""
        _expect_cob_id(cob_id, cls.NAME, (COB_BIS_PROC1,))
        counter, (bis, sqi, sr) = _e2e_open(cob_id, data, _BIS_3U16)
        return _build(cob_id, cls, bis_x10=bis, sqi_x10_pct=sqi, sr_x10_pct=sr, counter=counter)


@dataclasses.dataclass(frozen=True, slots=True)
class BisProc2:
    """BIS_PROC2 (TPDO2, 0x2B0), monitor -> controller, 1 s.

    Attributes
    ----------
    emg_x100_db
        EMG power in 0.01 dB, or NO_VALUE.
    sef95_x100_hz
        Spectral edge frequency 95 % in 0.01 Hz, or NO_VALUE.
    total_power_x100_db
        Total power in 0.01 dB, or NO_VALUE.
    counter
        E2E counter 0..14.
    """

    NAME: ClassVar[str] = "BIS_PROC2"
    emg_x100_db: int
    sef95_x100_hz: int
    total_power_x100_db: int
    counter: int = dataclasses.field(default=0, kw_only=True)

    def __post_init__(self) -> None:
        # the common case first: every field already of its type and in range (no call)
        if (
            type(self.emg_x100_db) is int
            and 0 <= self.emg_x100_db <= _U16  # 0..0xFFFE, or NO_VALUE
            and type(self.sef95_x100_hz) is int
            and 0 <= self.sef95_x100_hz <= _U16
            and type(self.total_power_x100_db) is int
            and 0 <= self.total_power_x100_db <= _U16
            and type(self.counter) is int
            and 0 <= self.counter <= COUNTER_MAX
        ):
            return
        _measure(self.NAME, "emg_x100_db", self.emg_x100_db, _U16 - 1, "in 0.01 dB")
        _measure(self.NAME, "sef95_x100_hz", self.sef95_x100_hz, _U16 - 1, "in 0.01 Hz")
        _measure(self.NAME, "total_power_x100_db", self.total_power_x100_db, _U16 - 1, "in 0.01 dB")
        _counter(self.NAME, self.counter)

    @classmethod
    def from_physical(
        cls,
        emg_db: float | None,
        sef95_hz: float | None,
        total_power_db: float | None,
        *,
        counter: int = 0,
    ) -> BisProc2:
        """Quantise physical values (rounded to the nearest 0.01; None = no value)."""
        n = cls.NAME
        return cls(
            _quantise(n, "emg_db", emg_db, 100),
            _quantise(n, "sef95_hz", sef95_hz, 100),
            _quantise(n, "total_power_db", total_power_db, 100),
            counter=counter,
        )

    @property
    def cob_id(self) -> int:
        """0x2B0."""
        return COB_BIS_PROC2

    @property
    def emg_db(self) -> float | None:
        """EMG power in dB, None if no value."""
        return _hundredths(self.emg_x100_db)

    @property
    def sef95_hz(self) -> float | None:
        """SEF95 in Hz, None if no value."""
        return _hundredths(self.sef95_x100_hz)

    @property
    def total_power_db(self) -> float | None:
        """Total power in dB, None if no value."""
        return _hundredths(self.total_power_x100_db)

    def encode(self) -> bytes:
        """The 8 data bytes, E2E header included."""
        return _e2e_encode(
            COB_BIS_PROC2,
            self.counter,
            _BIS_3U16,
            self.emg_x100_db,
            self.sef95_x100_hz,
            self.total_power_x100_db,
        )

    @classmethod
    def decode(cls, cob_id: int, data: bytes | bytearray) -> BisProc2:
        """Decode and verify BIS_PROC2 data bytes received on ``cob_id``."""
        _expect_cob_id(cob_id, cls.NAME, (COB_BIS_PROC2,))
        counter, (emg, sef95, power) = _e2e_open(cob_id, data, _BIS_3U16)
        return _build(
            cob_id,
            cls,
            emg_x100_db=emg,
            sef95_x100_hz=sef95,
            total_power_x100_db=power,
            counter=counter,
        )


@dataclasses.dataclass(frozen=True, slots=True)
class BisProc3:
    """BIS_PROC3 (TPDO3, 0x3B0), monitor -> controller, 1 s.

    Attributes
    ----------
    flags
        BIS valid, lead off, artifact, impedance check.
    burst_count_per_min
        Burst count per minute, u8.
    impedance_raw_ohm
        Electrode impedance in ohm, u16, NO_VALUE if not measured.
    counter
        E2E counter 0..14.
    """

    NAME: ClassVar[str] = "BIS_PROC3"
    flags: BisFlags
    burst_count_per_min: int
    impedance_raw_ohm: int
    counter: int = dataclasses.field(default=0, kw_only=True)

    def __post_init__(self) -> None:
        # the common case first: every field already of its type and in range (no call)
        if (
            type(self.flags) is BisFlags
            and self.flags >= 0
            and not int(self.flags) & ~_BIS_FLAG_BITS
            and type(self.burst_count_per_min) is int
            and 0 <= self.burst_count_per_min <= _U8
            and type(self.impedance_raw_ohm) is int
            and 0 <= self.impedance_raw_ohm <= _U16  # 0..0xFFFE, or NO_VALUE
            and type(self.counter) is int
            and 0 <= self.counter <= COUNTER_MAX
        ):
            return
        object.__setattr__(self, "flags", _flags(self.NAME, "flags", self.flags, BisFlags))
        _int(self.NAME, "burst_count_per_min", self.burst_count_per_min, 0, _U8, "/min")
        _measure(self.NAME, "impedance_raw_ohm", self.impedance_raw_ohm, _U16 - 1, "ohm")
        _counter(self.NAME, self.counter)

    @property
    def cob_id(self) -> int:
        """0x3B0."""
        return COB_BIS_PROC3

    @property
    def impedance_ohm(self) -> int | None:
        """Electrode impedance in ohm, None if not measured."""
        return None if self.impedance_raw_ohm == NO_VALUE else self.impedance_raw_ohm

    def encode(self) -> bytes:
        """The 8 data bytes, E2E header included (bytes 6-7 reserved, 0)."""
        return _e2e_encode(
            COB_BIS_PROC3,
            self.counter,
            _BIS_PROC3,
            self.flags,
            self.burst_count_per_min,
            self.impedance_raw_ohm,
            0,
        )

    @classmethod
    def decode(cls, cob_id: int, data: bytes | bytearray) -> BisProc3:
        """Decode and verify BIS_PROC3 data bytes received on ``cob_id``."""
        _expect_cob_id(cob_id, cls.NAME, (COB_BIS_PROC3,))
        counter, (flags, bursts, impedance, reserved) = _e2e_open(cob_id, data, _BIS_PROC3)
        if reserved:
            raise DecodeError(cob_id, "reserved", reserved, "must be 0")
        return _build(
            cob_id,
            cls,
            flags=flags,
            burst_count_per_min=bursts,
            impedance_raw_ohm=impedance,
            counter=counter,
        )


# ---------------------------------------------------------------------------------------------
# management frames, plain CiA 301 (no E2E header)


_EMCY_COBS: Final = range(EMCY_BASE + NODE_ID_MIN, EMCY_BASE + NODE_ID_MAX + 1)
_HEARTBEAT_COBS: Final = range(HEARTBEAT_BASE + NODE_ID_MIN, HEARTBEAT_BASE + NODE_ID_MAX + 1)


@dataclasses.dataclass(frozen=True, slots=True)
class Emcy:
    """EMCY (0x080 + node id), CiA 301 layout, DLC 8.

    Attributes
    ----------
    node_id
        The producer.
    error_code
        u16, e.g. :class:`EmcyCode` (0x0000 is the error reset).
    error_register
        The producer's object 0x1001, u8.
    manufacturer
        Manufacturer-specific bytes 3-7 (5 bytes).
    """

    NAME: ClassVar[str] = "EMCY"
    node_id: int
    error_code: int
    error_register: int = 0
    manufacturer: bytes = bytes(5)

    def __post_init__(self) -> None:
        _node_id(self.NAME, self.node_id)
        _int(self.NAME, "error_code", self.error_code, 0, _U16)
        _int(self.NAME, "error_register", self.error_register, 0, _U8)
        if not isinstance(self.manufacturer, bytes) or len(self.manufacturer) != 5:
            raise EncodeError(self.NAME, "manufacturer", "5 bytes", self.manufacturer)

    @property
    def cob_id(self) -> int:
        """0x080 + node id."""
        return EMCY_BASE + self.node_id

    def encode(self) -> bytes:
        """The 8 data bytes."""
        return _EMCY.pack(self.error_code, self.error_register, self.manufacturer)

    @classmethod
    def decode(cls, cob_id: int, data: bytes | bytearray) -> Emcy:
        """Decode EMCY data bytes received on ``cob_id``."""
        _expect_cob_id(cob_id, cls.NAME, _EMCY_COBS)
        _check_dlc(cob_id, data, _EMCY_LENGTH)
        code, register, manufacturer = _EMCY.unpack(data)
        return cls(cob_id - EMCY_BASE, code, register, manufacturer)


@dataclasses.dataclass(frozen=True, slots=True)
class Nmt:
    """NMT node control (0x000), controller -> all, DLC 2.

    Attributes
    ----------
    command
        The command specifier.
    node_id
        The addressed node, 0 for all nodes.
    """

    NAME: ClassVar[str] = "NMT"
    command: NmtCommand
    node_id: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "command", _enum(self.NAME, "command", self.command, NmtCommand))
        _int(self.NAME, "node_id", self.node_id, 0, NODE_ID_MAX)

    @property
    def cob_id(self) -> int:
        """0x000."""
        return COB_NMT

    def encode(self) -> bytes:
        """The 2 data bytes."""
        return _NMT.pack(self.command, self.node_id)

    @classmethod
    def decode(cls, cob_id: int, data: bytes | bytearray) -> Nmt:
        """Decode NMT data bytes received on ``cob_id``."""
        _expect_cob_id(cob_id, cls.NAME, (COB_NMT,))
        _check_dlc(cob_id, data, _NMT.size)
        command, node_id = _NMT.unpack(data)
        return _build(cob_id, cls, command=command, node_id=node_id)


@dataclasses.dataclass(frozen=True, slots=True)
class Heartbeat:
    """Heartbeat (0x700 + node id), every node, DLC 1.

    Attributes
    ----------
    node_id
        The producer.
    state
        Its NMT state (BOOTUP for the boot-up message).
    """

    NAME: ClassVar[str] = "HEARTBEAT"
    node_id: int
    state: NmtState

    def __post_init__(self) -> None:
        if (  # the common case first (no call)
            type(self.node_id) is int
            and NODE_ID_MIN <= self.node_id <= NODE_ID_MAX
            and type(self.state) is NmtState
        ):
            return
        _node_id(self.NAME, self.node_id)
        object.__setattr__(self, "state", _enum(self.NAME, "state", self.state, NmtState))

    @property
    def cob_id(self) -> int:
        """0x700 + node id."""
        return HEARTBEAT_BASE + self.node_id

    def encode(self) -> bytes:
        """The 1 data byte."""
        return _HEARTBEAT.pack(self.state)

    @classmethod
    def decode(cls, cob_id: int, data: bytes | bytearray) -> Heartbeat:
        """Decode heartbeat data received on ``cob_id``."""
        _expect_cob_id(cob_id, cls.NAME, _HEARTBEAT_COBS)
        _check_dlc(cob_id, data, _HEARTBEAT.size)
        (state,) = _HEARTBEAT.unpack(data)
        return _build(cob_id, cls, node_id=cob_id - HEARTBEAT_BASE, state=state)


Frame: TypeAlias = (
    SimClock
    | SimAck
    | PumpCmd
    | PumpStatus
    | PumpVolume
    | BisProc1
    | BisProc2
    | BisProc3
    | Emcy
    | Nmt
    | Heartbeat
)

_DECODERS: Final[dict[int, Callable[[int, bytes | bytearray], Frame]]] = {
    COB_NMT: Nmt.decode,
    COB_SIM_CLOCK: SimClock.decode,
    COB_SIM_ACK: SimAck.decode,
    COB_BIS_PROC1: BisProc1.decode,
    COB_BIS_PROC2: BisProc2.decode,
    COB_BIS_PROC3: BisProc3.decode,
    **dict.fromkeys(_PUMP_CMD_COBS, PumpCmd.decode),
    **dict.fromkeys(_PUMP_STATUS_COBS, PumpStatus.decode),
    **dict.fromkeys(_PUMP_VOLUME_COBS, PumpVolume.decode),
    **dict.fromkeys(_EMCY_COBS, Emcy.decode),
    **dict.fromkeys(_HEARTBEAT_COBS, Heartbeat.decode),
}


def decode(cob_id: int, data: bytes | bytearray) -> Frame:
    """Decode the data bytes of a frame received on ``cob_id``.

    Raises
    ------
    UnknownCobIdError
        No TIVA-CAN frame lives on ``cob_id`` (SDO included: the canopen package handles it).
    DecodeError
        Wrong DLC, bad E2E header, or a field out of range (E2ECrcError for the CRC).
    """
    try:
        decoder = _DECODERS[cob_id]
    except KeyError:
        raise UnknownCobIdError(cob_id) from None
    return decoder(cob_id, data)
