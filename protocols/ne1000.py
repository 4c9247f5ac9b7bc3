"""New Era NE-1000 syringe pump, RS-232 "safe mode" dialect (PROTOCOL.md section 7).

Pure encode/decode: value types for commands and replies, the number format, the rate and volume
units, and an incremental frame parser. No pyserial here; the serial drivers live in ``bridge/``.

Line: 9600 baud, 8 data bits, no parity, 1 stop bit (8N1).

Safe-mode frame
---------------
::

    STX | length | payload ...       | CRC hi | CRC lo | ETX
    02  | N + 4  | N ASCII bytes      | CRC-16/XMODEM    | 03

``length`` counts every byte after STX: itself, the payload, the two CRC bytes and ETX
(so ``length = N + 4``). The CRC is CRC-16/XMODEM (polynomial 0x1021, initial value 0, no
reflection, no final XOR) over the payload only, sent big-endian. Reference vectors
(PROTOCOL.md): ``RUN`` at address 0 is ``02 08 30 52 55 4e 44 07 03``; ``SAF10`` is
``02 0a 30 53 41 46 31 30 63 be 03``. The payload is printable ASCII (0x20..0x7e), at most
251 bytes (``length`` is one byte).

Command payload: ``[<address>][<command>[<argument>]]``, the address in decimal without leading
zeros (0..99), e.g. ``0RAT12.5MH``. Both parts are optional (the manual's own example returns a
pump to basic mode with the payload ``SAF0``: ``02 08 53 41 46 30 55 43 03``); a payload without
a command polls the status. Commands are upper case.

Reply payload: ``<address as 2 digits><status character><data>``, e.g. ``00S12.50MH``; status
``I`` infusing, ``W`` withdrawing, ``S`` stopped, ``P`` paused, ``X`` purging, ``T`` pause phase
of a program, ``U`` waiting for user input, ``A`` alarm. An alarm reply is ``00A?<code>``
(:class:`AlarmCode`; ``A?T`` is the safe-mode communication timeout). An error reply is the
status followed by ``?`` and an :class:`ErrorCode` (``?`` alone: unrecognised command; ``?NA``
not applicable now; ``?OOR`` out of range; ``?COM`` the command frame failed its CRC;
``?IGN`` ignored, a new program phase started meanwhile). A failed communication is the ``?COM``
error, not an alarm. In safe mode the pump also sends an alarm reply unprompted when an alarm
occurs (auto-alarm), and it discards an incomplete packet after 0.5 s without a byte
(:data:`INTER_BYTE_TIMEOUT_S`; a receive loop calls ``flush()`` after that idle time).

Numbers
-------
At most 4 digits and one decimal point, at most 3 digits after the point: 0.001 .. 9999, with a
resolution of 0.001 below 10, 0.01 below 100, 0.1 below 1000 and 1 from 1000 to 9999 (about 4
significant digits). :func:`quantise_number` rounds to that grid (half to even). Commands carry
the shortest form (``12.5``, ``10``); replies carry the pump's fixed 4-digit form with a decimal
point (``12.50``, ``0.500``, ``1200.``), which is what third-party drivers (``nesp-lib``) parse.

Rates travel as a value and a unit (:class:`RateUnit`: MM mL/min, MH mL/h, UM uL/min, UH uL/h).
:func:`encode_rate` picks, for an integer rate in uL/h, the unit whose quantised value decodes
closest to it: rates up to 9999 uL/h are exact (UH); above, the error is at most half a unit in
the last digit of the chosen value, at most 0.05 % of the rate (1/2000). The range is
1 .. 599,940,000 uL/h (9999 mL/min). :func:`decode_rate` gives the exact rate in uL/h as a
``Decimal``.

Compatibility facts (checked against ``nesp-lib`` 2.0.0, the third-party driver used as oracle):
status queries use the empty command; VER replies ``NE<model>V<major>.<minor>`` (e.g.
``NE1000V3.928``); DIS replies ``I<infused>W<withdrawn><ML|UL>``; CLD takes ``INF`` or ``WDR``;
DIA, RAT and VOL replies carry a number with a decimal point; SAF replies a plain integer.

Basic mode
----------
With a safe-mode timeout of 0 (``SAF0``, nesp-lib's default) the pump is in basic mode: commands
are the bare payload followed by CR (0x0d; :meth:`Run.encode_basic`), from which the pump strips
spaces and control characters and which it converts to upper case; replies are
``STX payload ETX`` without length or CRC (:meth:`Reply.encode_basic`). nesp-lib sends SAF in a
safe-mode frame whatever the mode, so a pump accepts safe-mode frames in either mode; in safe mode
it must ignore basic lines. :class:`Ne1000PumpParser` tells the two apart. Basic lines have no
framing: a line runs from a printable byte to the next CR, so the remainder of a damaged frame or
printable noise before a line glues onto it (our rule: an STX always starts a safe-mode frame and
ends a line candidate, so basic lines never swallow a frame).
"""

from __future__ import annotations

import binascii
import re
from dataclasses import dataclass
from decimal import ROUND_HALF_EVEN, Decimal
from enum import StrEnum
from typing import ClassVar

from protocols.errors import ProtocolError
from protocols.serial_framing import BadChecksumError, BadFrameError, FrameScanner

__all__ = [
    "ADDRESS_MAX",
    "BAUD_RATE",
    "CR",
    "ETX",
    "INTER_BYTE_TIMEOUT_S",
    "NUMBER_MAX",
    "NUMBER_MIN",
    "PAYLOAD_MAX_BYTES",
    "RATE_MAX_UL_H",
    "RATE_MIN_UL_H",
    "SAFE_MODE_TIMEOUT_MAX_S",
    "STX",
    "AlarmCode",
    "ClearDispensed",
    "Command",
    "Diameter",
    "Direction",
    "Dispensed",
    "DispensedData",
    "ErrorCode",
    "Ne1000CommandError",
    "Ne1000Error",
    "Ne1000Parser",
    "Ne1000PumpParser",
    "Ne1000Status",
    "PumpDirection",
    "Rate",
    "RateData",
    "RateUnit",
    "Received",
    "Reply",
    "Run",
    "SafeMode",
    "Status",
    "Stop",
    "Version",
    "VersionData",
    "Volume",
    "VolumeData",
    "VolumeUnit",
    "crc16_xmodem",
    "decode_command",
    "decode_frame",
    "decode_rate",
    "decode_reply",
    "decode_volume",
    "encode_frame",
    "encode_rate",
    "format_command_number",
    "format_reply_number",
    "parse_number",
    "quantise_number",
]

BAUD_RATE = 9600
STX = 0x02
ETX = 0x03
CR = 0x0D
ADDRESS_MAX = 99
PAYLOAD_MAX_BYTES = 255 - 4
SAFE_MODE_TIMEOUT_MAX_S = 255
INTER_BYTE_TIMEOUT_S = 0.5

NUMBER_MAX_DIGITS = 4
NUMBER_MAX_DECIMALS = 3
NUMBER_MIN = Decimal("0.001")
NUMBER_MAX = Decimal("9999")


class Ne1000Error(ProtocolError):
    """A payload that is not valid NE-1000 text."""


class Ne1000CommandError(Ne1000Error):
    """A command payload the pump cannot accept; ``reply_error`` is what a pump answers."""

    def __init__(self, message: str, reply_error: ErrorCode) -> None:
        super().__init__(message)
        self.reply_error = reply_error


class Ne1000Status(StrEnum):
    """Status character of a reply."""

    INFUSING = "I"
    WITHDRAWING = "W"
    STOPPED = "S"
    PAUSED = "P"
    PURGING = "X"
    PAUSE_PHASE = "T"
    USER_WAIT = "U"
    ALARM = "A"


class AlarmCode(StrEnum):
    """Alarm code after ``A?`` in an alarm reply."""

    RESET = "R"
    STALLED = "S"
    SAFE_MODE_TIMEOUT = "T"
    PROGRAM_ERROR = "E"
    PHASE_OUT_OF_RANGE = "O"


class ErrorCode(StrEnum):
    """Error text after ``?`` in an error reply (``SYNTAX`` is the bare ``?``)."""

    SYNTAX = ""
    NOT_APPLICABLE = "NA"
    OUT_OF_RANGE = "OOR"
    COMMUNICATION = "COM"
    IGNORED = "IGN"


class PumpDirection(StrEnum):
    """Pumping direction argument (``REV`` reverses; only for DIR, never reported)."""

    INFUSE = "INF"
    WITHDRAW = "WDR"
    REVERSE = "REV"


class RateUnit(StrEnum):
    """Units of a RAT value."""

    ML_MIN = "MM"
    ML_H = "MH"
    UL_MIN = "UM"
    UL_H = "UH"

    @property
    def ul_h(self) -> int:
        """uL/h in one of this unit."""
        return _RATE_UL_H_PER_UNIT[self]


_RATE_UL_H_PER_UNIT = {
    RateUnit.UL_H: 1,
    RateUnit.UL_MIN: 60,
    RateUnit.ML_H: 1000,
    RateUnit.ML_MIN: 60000,
}


class VolumeUnit(StrEnum):
    """Units of a VOL or DIS value."""

    ML = "ML"
    UL = "UL"

    @property
    def ul(self) -> int:
        """uL in one of this unit."""
        return 1000 if self is VolumeUnit.ML else 1


RATE_MIN_UL_H = 1
RATE_MAX_UL_H = int(NUMBER_MAX) * RateUnit.ML_MIN.ul_h


# --------------------------------------------------------------------------------------------
# Numbers


def _digits_before_point(value: Decimal) -> int:
    return len(str(int(value)))


def quantise_number(value: Decimal | int, field: str) -> Decimal:
    """Round a non-negative number to the NE-1000 grid (4 digits, at most 3 decimals).

    Parameters
    ----------
    value : Decimal or int
        The number in the units it will be sent in.
    field : str
        Name used in error messages.

    Returns
    -------
    Decimal
        The nearest representable number (half to even), with its decimals as exponent.

    Raises
    ------
    ValueError
        If the rounded value is below 0.001 or above 9999.
    """
    value = Decimal(value)
    if not value.is_finite():
        raise ValueError(f"{field}: {value} is not a finite number")
    for decimals in range(NUMBER_MAX_DECIMALS, -1, -1):
        rounded = value.quantize(Decimal(1).scaleb(-decimals), rounding=ROUND_HALF_EVEN)
        if _digits_before_point(rounded) + decimals <= NUMBER_MAX_DIGITS:
            break
    else:
        raise ValueError(f"{field}: {value} exceeds the maximum {NUMBER_MAX} (4 digits)")
    if rounded < NUMBER_MIN:
        raise ValueError(f"{field}: {value} is below the minimum {NUMBER_MIN} (3 decimals)")
    return rounded


def _check_representable(value: Decimal, field: str) -> None:
    if not isinstance(value, Decimal):
        raise TypeError(f"{field}: {value!r} is not a Decimal")
    if quantise_number(value, field) != value:
        raise ValueError(
            f"{field}: {value} has more than 4 digits or 3 decimals; nearest is "
            f"{quantise_number(value, field)}"
        )


def format_command_number(value: Decimal, field: str) -> str:
    """Shortest text of a representable number, as a command argument (``12.5``, ``10``; zero,
    which only VOL takes, as ``0``)."""
    if value != 0:
        _check_representable(value, field)
    return f"{value.normalize():f}"


def format_reply_number(value: Decimal, field: str) -> str:
    """Fixed 4-digit text with a decimal point, as the pump replies (``12.50``, ``1200.``; zero,
    a volume never dispensed or no volume target, as ``0.000``)."""
    if value == 0:
        return "0.000"
    _check_representable(value, field)
    decimals = min(NUMBER_MAX_DECIMALS, NUMBER_MAX_DIGITS - _digits_before_point(value))
    text = f"{value:.{decimals}f}"
    return text if decimals else text + "."


_NUMBER_RE = re.compile(r"(\d*)(?:\.(\d*))?")


def parse_number(text: str, field: str) -> Decimal:
    """Parse an NE-1000 number (``12.5``, ``0.500``, ``1200.``, ``.5``).

    Raises
    ------
    Ne1000Error
        If the text is not a number of at most 4 digits with at most 3 decimals.
    """
    match = _NUMBER_RE.fullmatch(text)
    if match is None or not (match[1] or match[2]):
        raise Ne1000Error(f"{field}: {text!r} is not a number")
    whole, fraction = match[1], match[2] or ""
    if len(whole) + len(fraction) > NUMBER_MAX_DIGITS:
        raise Ne1000Error(f"{field}: {text!r} has more than the maximum 4 digits")
    if len(fraction) > NUMBER_MAX_DECIMALS:
        raise Ne1000Error(f"{field}: {text!r} has more than the maximum 3 decimals")
    return Decimal(f"{whole or '0'}.{fraction}" if fraction else whole)


def encode_rate(rate_ul_h: int) -> tuple[Decimal, RateUnit]:
    """Best NE-1000 RAT value and unit for a rate.

    Every unit's value is quantised (:func:`quantise_number`); the unit whose value decodes
    closest to ``rate_ul_h`` wins, ties going to the smaller unit (UH, UM, MH, MM). Rates up to
    9999 uL/h are exact; above, the error is at most 0.05 % of the rate.

    Parameters
    ----------
    rate_ul_h : int
        Rate in uL/h, 1 .. 599,940,000 (9999 mL/min).

    Returns
    -------
    (Decimal, RateUnit)
        The value to send and its unit.
    """
    if isinstance(rate_ul_h, bool) or not isinstance(rate_ul_h, int):
        raise TypeError(f"rate_ul_h: {rate_ul_h!r} is not an int")
    if rate_ul_h < RATE_MIN_UL_H:
        raise ValueError(f"rate_ul_h: {rate_ul_h} is below the minimum {RATE_MIN_UL_H} uL/h")
    if rate_ul_h > RATE_MAX_UL_H:
        raise ValueError(
            f"rate_ul_h: {rate_ul_h} exceeds the maximum {RATE_MAX_UL_H} uL/h (9999 mL/min)"
        )
    best: tuple[Decimal, RateUnit] | None = None
    best_error: Decimal | None = None
    for unit in (RateUnit.UL_H, RateUnit.UL_MIN, RateUnit.ML_H, RateUnit.ML_MIN):
        try:
            value = quantise_number(Decimal(rate_ul_h) / unit.ul_h, "rate_ul_h")
        except ValueError:
            continue
        error = abs(value * unit.ul_h - rate_ul_h)
        if best_error is None or error < best_error:
            best, best_error = (value, unit), error
    assert best is not None  # the range checks above guarantee one unit fits
    return best


def decode_rate(value: Decimal, unit: RateUnit) -> Decimal:
    """Exact rate in uL/h of a RAT value and unit (``round()`` it for an integer uL/h)."""
    return value * unit.ul_h


def decode_volume(value: Decimal, unit: VolumeUnit) -> Decimal:
    """Exact volume in uL of a VOL or DIS value and unit."""
    return value * unit.ul


# --------------------------------------------------------------------------------------------
# Frames


def crc16_xmodem(data: bytes) -> int:
    """CRC-16/XMODEM (poly 0x1021, init 0, no reflection, no final XOR) of ``data``."""
    return binascii.crc_hqx(data, 0)


def _check_payload(payload: bytes, field: str) -> None:
    if len(payload) > PAYLOAD_MAX_BYTES:
        raise ValueError(
            f"{field}: {len(payload)} bytes exceed the maximum {PAYLOAD_MAX_BYTES} bytes"
        )
    bad = [b for b in payload if not 0x20 <= b <= 0x7E]
    if bad:
        raise ValueError(f"{field}: byte 0x{bad[0]:02x} is not printable ASCII (0x20..0x7e)")


def encode_frame(payload: bytes) -> bytes:
    """Safe-mode frame around a payload: STX, length, payload, CRC-16/XMODEM big-endian, ETX."""
    _check_payload(payload, "payload")
    crc = crc16_xmodem(payload)
    return bytes([STX, len(payload) + 4]) + payload + crc.to_bytes(2, "big") + bytes([ETX])


def decode_frame(frame: bytes) -> bytes:
    """Payload of one complete safe-mode frame.

    Raises
    ------
    BadFrameError
        If STX, length, ETX or the payload's characters are wrong.
    BadChecksumError
        If the CRC does not match.
    """
    if len(frame) < 5 or frame[0] != STX:
        raise BadFrameError(f"frame: {frame.hex(' ')} does not start with STX and a length")
    if frame[1] + 1 != len(frame):
        raise BadFrameError(f"frame length: byte says {frame[1]}, frame has {len(frame) - 1}")
    if frame[-1] != ETX:
        raise BadFrameError(f"frame: last byte 0x{frame[-1]:02x} is not ETX (0x03)")
    payload = frame[2:-3]
    try:
        _check_payload(payload, "frame payload")
    except ValueError as error:
        raise BadFrameError(str(error)) from None
    received = int.from_bytes(frame[-3:-1], "big")
    computed = crc16_xmodem(payload)
    if received != computed:
        raise BadChecksumError(f"frame CRC: received 0x{received:04x}, computed 0x{computed:04x}")
    return payload


class Ne1000Parser(FrameScanner[bytes]):
    """Incremental safe-mode parser: ``feed(chunk)`` returns the payloads of complete frames.

    Payloads are CRC-checked printable ASCII; decode them with :func:`decode_command` (pump
    side) or :func:`decode_reply` (host side). Rules and counters: :mod:`protocols.serial_framing`.
    A pump that answers ``?COM`` to a damaged command watches ``counters.bad_checksum``.
    The buffer holds at most 255 bytes between calls. An incomplete candidate is rejected as
    soon as a non-printable byte arrives inside its payload (e.g. the next frame's STX), so a
    damaged length byte rarely delays the frames after it.
    """

    sync: ClassVar[bytes] = bytes([STX])
    max_frame_bytes: ClassVar[int] = 256

    def _candidate_length(self, candidate: bytes) -> int | None:
        return _safe_candidate_length(candidate)

    def _decode_frame(self, frame: bytes) -> bytes:
        return decode_frame(frame)


@dataclass(frozen=True)
class Received:
    """A command payload received by a pump, and whether it came in a safe-mode frame."""

    payload: bytes
    safe: bool


_START_RE = re.compile(rb"[\x02\x20-\x7e]")


class Ne1000PumpParser(FrameScanner[Received]):
    """Pump-side parser for both framings: safe-mode frames and basic lines (``<payload>\\r``).

    A frame starts at STX. A basic line starts at a printable byte (0x20..0x7e) and ends at CR,
    at most 256 bytes; an STX before the CR rejects it (counted in ``bad_frame``). Its payload is
    the line without spaces, control and non-ASCII bytes, in upper case. A pump in safe mode
    ignores ``Received.safe == False``. The buffer holds at most 255 bytes between calls.
    """

    sync: ClassVar[bytes] = bytes([STX])
    max_frame_bytes: ClassVar[int] = 256

    def _find_start(self, buf: bytearray, pos: int) -> tuple[int, int]:
        match = _START_RE.search(buf, pos)
        return (match.start(), 0) if match else (-1, 0)

    def _candidate_length(self, candidate: bytes) -> int | None:
        if candidate[0] == STX:
            return _safe_candidate_length(candidate)
        for index, byte in enumerate(candidate):
            if byte == CR:
                return index + 1
            if byte == STX:
                raise BadFrameError("basic line: STX before CR")
        return None  # the scanner rejects a line with no CR within max_frame_bytes

    def _decode_frame(self, frame: bytes) -> Received:
        if frame[0] == STX:
            return Received(decode_frame(frame), safe=True)
        kept = bytes(b for b in frame[:-1] if 0x20 < b <= 0x7E)
        return Received(kept.upper(), safe=False)


def _safe_candidate_length(candidate: bytes) -> int | None:
    """Length of the safe-mode frame starting ``candidate`` (None: length byte not yet here).

    Rejects as soon as a payload byte received so far is not printable (decode_frame checks the
    same), so that a damaged length byte does not hold back the frames that follow.
    """
    if len(candidate) < 2:
        return None
    length = candidate[1]
    if length < 4:
        raise BadFrameError(f"frame length: {length} is below the minimum 4")
    for byte in candidate[2 : length + 1 - 3]:
        if not 0x20 <= byte <= 0x7E:
            raise BadFrameError(f"frame payload: byte 0x{byte:02x} is not printable ASCII")
    return length + 1


# --------------------------------------------------------------------------------------------
# Commands


def _coerce_enum(obj: object, field: str, enum: type[StrEnum]) -> None:
    """Replace a str field by its enum member (None stays); refuse text outside the enum."""
    value = getattr(obj, field)
    if value is None:
        return
    try:
        member = enum(value)
    except ValueError:
        allowed = ", ".join(repr(m.value) for m in enum)
        raise ValueError(f"{field}: {value!r} is not one of {allowed}") from None
    object.__setattr__(obj, field, member)


def _check_address(address: int | None, *, optional: bool = False) -> None:
    if address is None and optional:
        return
    if isinstance(address, bool) or not isinstance(address, int):
        raise TypeError(f"address: {address!r} is not an int")
    if not 0 <= address <= ADDRESS_MAX:
        raise ValueError(f"address: {address} outside 0..{ADDRESS_MAX}")


@dataclass(frozen=True)
class _CommandBase:
    """Common part of the commands: ``address`` 0..99, or None to send none."""

    address: int | None

    name: ClassVar[str]

    def __post_init__(self) -> None:
        _check_address(self.address, optional=True)

    def argument(self) -> str:
        """Argument text after the command name."""
        return ""

    def text(self) -> str:
        """The command payload, e.g. ``0RAT12.5MH``."""
        address = "" if self.address is None else str(self.address)
        return f"{address}{self.name}{self.argument()}"

    def encode(self) -> bytes:
        """The safe-mode frame of this command."""
        return encode_frame(self.text().encode("ascii"))

    def encode_basic(self) -> bytes:
        """The basic-mode line of this command: the payload and CR."""
        return self.text().encode("ascii") + bytes([CR])


@dataclass(frozen=True)
class Status(_CommandBase):
    """Status poll (empty command); the reply's status character is the answer."""

    name: ClassVar[str] = ""


@dataclass(frozen=True)
class Version(_CommandBase):
    """VER: model and firmware version (reply data :class:`VersionData`)."""

    name: ClassVar[str] = "VER"


@dataclass(frozen=True)
class SafeMode(_CommandBase):
    """SAF: set the safe-mode timeout in s (0 returns to basic mode), or query it (None)."""

    timeout_s: int | None = None
    name: ClassVar[str] = "SAF"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.timeout_s is not None and (
            isinstance(self.timeout_s, bool) or not isinstance(self.timeout_s, int)
        ):
            raise TypeError(f"timeout_s: {self.timeout_s!r} is not an int")
        if self.timeout_s is not None and not 0 <= self.timeout_s <= SAFE_MODE_TIMEOUT_MAX_S:
            raise ValueError(f"timeout_s: {self.timeout_s} outside 0..{SAFE_MODE_TIMEOUT_MAX_S} s")

    def argument(self) -> str:
        return "" if self.timeout_s is None else str(self.timeout_s)


@dataclass(frozen=True)
class Diameter(_CommandBase):
    """DIA: set the syringe inside diameter in mm, or query it (None)."""

    diameter_mm: Decimal | None = None
    name: ClassVar[str] = "DIA"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.diameter_mm is not None:
            _check_representable(self.diameter_mm, "diameter_mm")

    def argument(self) -> str:
        if self.diameter_mm is None:
            return ""
        return format_command_number(self.diameter_mm, "diameter_mm")


@dataclass(frozen=True)
class Direction(_CommandBase):
    """DIR: set the pumping direction, or query it (None; the reply data is INF or WDR)."""

    direction: PumpDirection | None = None
    name: ClassVar[str] = "DIR"

    def __post_init__(self) -> None:
        super().__post_init__()
        _coerce_enum(self, "direction", PumpDirection)

    def argument(self) -> str:
        return "" if self.direction is None else str(self.direction)


@dataclass(frozen=True)
class Rate(_CommandBase):
    """RAT: set the rate (value, optionally its unit; the pump keeps its unit if None), or query
    it (both None; reply data :class:`RateData`)."""

    value: Decimal | None = None
    unit: RateUnit | None = None
    name: ClassVar[str] = "RAT"

    def __post_init__(self) -> None:
        super().__post_init__()
        _coerce_enum(self, "unit", RateUnit)
        if self.value is None and self.unit is not None:
            raise ValueError(f"rate unit: {self.unit} given without a value")
        if self.value is not None:
            _check_representable(self.value, "rate value")

    @classmethod
    def from_rate_ul_h(cls, address: int | None, rate_ul_h: int) -> Rate:
        """The RAT command closest to ``rate_ul_h`` (:func:`encode_rate`)."""
        value, unit = encode_rate(rate_ul_h)
        return cls(address, value, unit)

    def argument(self) -> str:
        if self.value is None:
            return ""
        unit = "" if self.unit is None else str(self.unit)
        return format_command_number(self.value, "rate value") + unit


@dataclass(frozen=True)
class Volume(_CommandBase):
    """VOL: set the volume to dispense (value; 0: no target, the pump infuses until stopped)
    or the volume unit (unit), or query (both None; reply data :class:`VolumeData`). Value and
    unit travel in separate commands."""

    value: Decimal | None = None
    unit: VolumeUnit | None = None
    name: ClassVar[str] = "VOL"

    def __post_init__(self) -> None:
        super().__post_init__()
        _coerce_enum(self, "unit", VolumeUnit)
        if self.value is not None and self.unit is not None:
            raise ValueError(
                f"volume: value {self.value} and unit {self.unit} given; send one per command"
            )
        if self.value is not None and self.value != 0:
            _check_representable(self.value, "volume value")

    def argument(self) -> str:
        if self.value is not None:
            return format_command_number(self.value, "volume value")
        return "" if self.unit is None else str(self.unit)


@dataclass(frozen=True)
class Dispensed(_CommandBase):
    """DIS: volumes infused and withdrawn (reply data :class:`DispensedData`)."""

    name: ClassVar[str] = "DIS"


@dataclass(frozen=True)
class ClearDispensed(_CommandBase):
    """CLD: clear the volume infused (INF) or withdrawn (WDR)."""

    direction: PumpDirection = PumpDirection.INFUSE
    name: ClassVar[str] = "CLD"

    def __post_init__(self) -> None:
        super().__post_init__()
        _coerce_enum(self, "direction", PumpDirection)
        if self.direction is PumpDirection.REVERSE:
            raise ValueError("direction: CLD takes INF or WDR, not REV")

    def argument(self) -> str:
        return str(self.direction)


@dataclass(frozen=True)
class Run(_CommandBase):
    """RUN: start pumping with the current direction, rate and volume."""

    name: ClassVar[str] = "RUN"


@dataclass(frozen=True)
class Stop(_CommandBase):
    """STP: stop pumping."""

    name: ClassVar[str] = "STP"


Command = (
    Status
    | Version
    | SafeMode
    | Diameter
    | Direction
    | Rate
    | Volume
    | Dispensed
    | ClearDispensed
    | Run
    | Stop
)

_COMMAND_RE = re.compile(r"(\d{1,2})?([A-Z]{3})?(.*)", re.DOTALL)
_RATE_ARG_RE = re.compile(r"([0-9.]+)([A-Z]{2})?")


def _syntax(message: str) -> Ne1000CommandError:
    return Ne1000CommandError(message, ErrorCode.SYNTAX)


def _out_of_range(message: str) -> Ne1000CommandError:
    return Ne1000CommandError(message, ErrorCode.OUT_OF_RANGE)


def _number_arg(text: str, field: str) -> Decimal:
    try:
        return parse_number(text, field)
    except Ne1000Error as error:
        raise _out_of_range(str(error)) from None


def decode_command(payload: bytes) -> Command:
    """Command value of a payload (pump side).

    Raises
    ------
    Ne1000CommandError
        With ``reply_error`` SYNTAX for an unknown command or argument text, OUT_OF_RANGE for a
        number outside the format or a value outside its range.
    """
    text = payload.decode("ascii", errors="replace")
    match = _COMMAND_RE.fullmatch(text)
    assert match is not None  # every text matches: all three parts are optional
    address = int(match[1]) if match[1] else None
    name, arg = match[2] or "", match[3]
    if name == "" and arg:
        raise _syntax(f"command: {text!r} has no known command name")
    try:
        if name == "":
            return Status(address)
        if name in ("VER", "DIS", "RUN", "STP") and arg:
            raise _syntax(f"command {name}: unexpected argument {arg!r}")
        if name == "VER":
            return Version(address)
        if name == "DIS":
            return Dispensed(address)
        if name == "RUN":
            return Run(address)
        if name == "STP":
            return Stop(address)
        if name == "SAF":
            if not arg:
                return SafeMode(address)
            if not arg.isdigit():
                raise _syntax(f"command SAF: argument {arg!r} is not an integer")
            timeout_s = int(arg)
            if timeout_s > SAFE_MODE_TIMEOUT_MAX_S:
                raise _out_of_range(
                    f"timeout_s: {timeout_s} exceeds the maximum {SAFE_MODE_TIMEOUT_MAX_S} s"
                )
            return SafeMode(address, timeout_s)
        if name == "DIA":
            return Diameter(address, _number_arg(arg, "diameter_mm") if arg else None)
        if name == "DIR":
            if not arg:
                return Direction(address)
            if arg not in PumpDirection.__members__.values():
                raise _syntax(f"command DIR: argument {arg!r} is not INF, WDR or REV")
            return Direction(address, PumpDirection(arg))
        if name == "CLD":
            if arg not in (PumpDirection.INFUSE, PumpDirection.WITHDRAW):
                raise _syntax(f"command CLD: argument {arg!r} is not INF or WDR")
            return ClearDispensed(address, PumpDirection(arg))
        if name == "RAT":
            if not arg:
                return Rate(address)
            rate_match = _RATE_ARG_RE.fullmatch(arg)
            if rate_match is None:
                raise _syntax(f"command RAT: argument {arg!r} is not <number>[MM|MH|UM|UH]")
            unit_text = rate_match[2]
            if unit_text is not None and unit_text not in RateUnit.__members__.values():
                raise _syntax(f"command RAT: unit {unit_text!r} is not MM, MH, UM or UH")
            value = _number_arg(rate_match[1], "rate value")
            if value < NUMBER_MIN:
                raise _out_of_range(f"rate value: {value} is below the minimum {NUMBER_MIN}")
            return Rate(address, value, RateUnit(unit_text) if unit_text else None)
        if name == "VOL":
            if not arg:
                return Volume(address)
            if arg in VolumeUnit.__members__.values():
                return Volume(address, unit=VolumeUnit(arg))
            return Volume(address, _number_arg(arg, "volume value"))
    except Ne1000CommandError:
        raise
    except ValueError as error:
        raise _out_of_range(str(error)) from None
    raise _syntax(f"command: {name!r} is not a supported command")


# --------------------------------------------------------------------------------------------
# Replies


@dataclass(frozen=True)
class Reply:
    """A pump reply.

    Attributes
    ----------
    address : int
        Pump address 0..99 (sent as 2 digits).
    status : Ne1000Status
        Status character; ALARM exactly when ``alarm`` is set.
    data : str
        Command-specific data (e.g. :meth:`RateData.text`), empty for most set commands.
    error : ErrorCode or None
        Error reply (``?`` + code) instead of data.
    alarm : AlarmCode or None
        Alarm reply ``A?<code>``.
    """

    address: int
    status: Ne1000Status
    data: str = ""
    error: ErrorCode | None = None
    alarm: AlarmCode | None = None

    def __post_init__(self) -> None:
        _check_address(self.address)
        _coerce_enum(self, "status", Ne1000Status)
        _coerce_enum(self, "error", ErrorCode)
        _coerce_enum(self, "alarm", AlarmCode)
        if (self.status is Ne1000Status.ALARM) != (self.alarm is not None):
            raise ValueError(
                f"status: {self.status.name} with alarm {self.alarm}; ALARM needs an alarm code"
            )
        if self.alarm is not None and (self.data or self.error is not None):
            raise ValueError("alarm reply: carries neither data nor an error")
        if self.error is not None and self.data:
            raise ValueError(f"error reply: {self.error!r} with data {self.data!r}")
        if self.data.startswith("?"):
            raise ValueError(f"data: {self.data!r} starts with '?'; use error")
        bad = [c for c in self.data if not 0x20 <= ord(c) <= 0x7E]
        if bad:
            raise ValueError(f"data: {bad[0]!r} is not printable ASCII (0x20..0x7e)")

    def text(self) -> str:
        """The reply payload, e.g. ``00S12.50MH``, ``00A?T``, ``00S?OOR``."""
        head = f"{self.address:02d}{self.status}"
        if self.alarm is not None:
            return f"{head}?{self.alarm}"
        if self.error is not None:
            return f"{head}?{self.error}"
        return head + self.data

    def encode(self) -> bytes:
        """The safe-mode frame of this reply."""
        return encode_frame(self.text().encode("ascii"))

    def encode_basic(self) -> bytes:
        """The basic-mode reply: STX, the payload, ETX (no length, no CRC)."""
        return bytes([STX]) + self.text().encode("ascii") + bytes([ETX])


_REPLY_RE = re.compile(r"(\d{2})([IWSPXTUA])(.*)", re.DOTALL)


def decode_reply(payload: bytes) -> Reply:
    """Reply value of a payload (host side).

    Raises
    ------
    Ne1000Error
        If the payload is not ``<2-digit address><status><data>`` or its alarm or error code is
        unknown.
    """
    text = payload.decode("ascii", errors="replace")
    match = _REPLY_RE.fullmatch(text)
    if match is None:
        raise Ne1000Error(f"reply: {text!r} is not <2-digit address><status><data>")
    address, status, rest = int(match[1]), Ne1000Status(match[2]), match[3]
    if status is Ne1000Status.ALARM:
        if len(rest) != 2 or rest[0] != "?" or rest[1] not in AlarmCode.__members__.values():
            raise Ne1000Error(f"alarm reply: {text!r} is not A? and one of R S T E O")
        return Reply(address, status, alarm=AlarmCode(rest[1]))
    if rest.startswith("?"):
        if rest[1:] not in ErrorCode.__members__.values():
            raise Ne1000Error(f"error reply: {rest!r} is not ?, ?NA, ?OOR, ?COM or ?IGN")
        return Reply(address, status, error=ErrorCode(rest[1:]))
    return Reply(address, status, rest)


@dataclass(frozen=True)
class RateData:
    """Data of a RAT query reply, e.g. ``12.50MH``."""

    value: Decimal
    unit: RateUnit

    def __post_init__(self) -> None:
        _check_representable(self.value, "rate value")

    @classmethod
    def from_rate_ul_h(cls, rate_ul_h: int) -> RateData:
        """The reply data closest to ``rate_ul_h`` (:func:`encode_rate`)."""
        return cls(*encode_rate(rate_ul_h))

    @property
    def rate_ul_h(self) -> Decimal:
        """Exact rate in uL/h."""
        return decode_rate(self.value, self.unit)

    def text(self) -> str:
        return format_reply_number(self.value, "rate value") + str(self.unit)

    @classmethod
    def parse(cls, data: str) -> RateData:
        unit = data[-2:]
        if unit not in RateUnit.__members__.values():
            raise Ne1000Error(f"rate data: {data!r} does not end in MM, MH, UM or UH")
        return cls(parse_number(data[:-2], "rate value"), RateUnit(unit))


@dataclass(frozen=True)
class VolumeData:
    """Data of a VOL query reply, e.g. ``5.000ML`` (``0.000ML``: no target)."""

    value: Decimal
    unit: VolumeUnit

    def __post_init__(self) -> None:
        if self.value != 0:
            _check_representable(self.value, "volume value")

    @property
    def volume_ul(self) -> Decimal:
        """Exact volume in uL."""
        return decode_volume(self.value, self.unit)

    def text(self) -> str:
        return format_reply_number(self.value, "volume value") + str(self.unit)

    @classmethod
    def parse(cls, data: str) -> VolumeData:
        unit = data[-2:]
        if unit not in VolumeUnit.__members__.values():
            raise Ne1000Error(f"volume data: {data!r} does not end in ML or UL")
        return cls(parse_number(data[:-2], "volume value"), VolumeUnit(unit))


_DISPENSED_RE = re.compile(r"I([0-9.]+)W([0-9.]+)(ML|UL)")


@dataclass(frozen=True)
class DispensedData:
    """Data of a DIS reply, e.g. ``I1.234W0.000ML``.

    The values may be 0 (nothing dispensed), which the number format otherwise excludes.
    """

    infused: Decimal
    withdrawn: Decimal
    unit: VolumeUnit

    def __post_init__(self) -> None:
        for field, value in (("infused", self.infused), ("withdrawn", self.withdrawn)):
            if value != 0:
                _check_representable(value, field)

    @property
    def infused_ul(self) -> Decimal:
        """Exact volume infused in uL."""
        return decode_volume(self.infused, self.unit)

    @property
    def withdrawn_ul(self) -> Decimal:
        """Exact volume withdrawn in uL."""
        return decode_volume(self.withdrawn, self.unit)

    def text(self) -> str:
        infused = format_reply_number(self.infused, "infused")
        withdrawn = format_reply_number(self.withdrawn, "withdrawn")
        return f"I{infused}W{withdrawn}{self.unit}"

    @classmethod
    def parse(cls, data: str) -> DispensedData:
        match = _DISPENSED_RE.fullmatch(data)
        if match is None:
            raise Ne1000Error(f"dispensed data: {data!r} is not I<n>W<n><ML|UL>")
        return cls(
            parse_number(match[1], "infused"),
            parse_number(match[2], "withdrawn"),
            VolumeUnit(match[3]),
        )


_VERSION_RE = re.compile(r"NE(\d+)V(\d+)\.(\d+)")


@dataclass(frozen=True)
class VersionData:
    """Data of a VER reply, e.g. ``NE1000V3.928`` (model 1000, firmware 3.928)."""

    model: int
    major: int
    minor: int

    def text(self) -> str:
        return f"NE{self.model}V{self.major}.{self.minor}"

    @classmethod
    def parse(cls, data: str) -> VersionData:
        match = _VERSION_RE.fullmatch(data)
        if match is None:
            raise Ne1000Error(f"version data: {data!r} is not NE<model>V<major>.<minor>")
        return cls(int(match[1]), int(match[2]), int(match[3]))
