"""BIS Vista monitor, binary serial dialect (PROTOCOL.md section 7).

Pure encode/decode: L1 packets, L2 data messages, the processed-variables message 0x34, and an
incremental parser. No pyserial here; the serial drivers live in ``bridge/``.

Line: 57600 baud, 8 data bits, no parity, 1 stop bit (8N1). All integers little-endian.

The public facts (Aspect/Medtronic host protocol as used by published readers) give the sync
word, the L1 directives, the L2 header fields, message 0x34 and its 120-byte layout; where they
are silent, the definitions below are this dialect's own.

L1 packet
---------
=======  =====  =================================================================
offset   type   field
=======  =====  =================================================================
0        u16    sync 0xABBA, on the wire ``BA AB``
2        u16    packet_number: the sender's packet counter, wraps 65535 -> 0
4        u16    data_length N: 0 .. 1024 (:data:`MAX_DATA_BYTES`, our limit)
6        u16    directive: 1 DATA, 2 ACK, 3 NAK (ACK and NAK carry N = 0, our rule;
                their packet_number is the one acknowledged)
8        N      data: for DATA, one L2 message
8 + N    u16    checksum: sum of the bytes at offsets 2 .. 7 + N (the body: header after
                the sync, and data), modulo 65536
=======  =====  =================================================================

L2 message (the data of a DATA packet)
--------------------------------------
=======  =====  =================================================================
0        u32    routing_id (:data:`ROUTING_ID_EEG` for EEG messages)
4        u32    message_id (0x34 processed variables, 0x73 / 0x74 start / stop them)
8        u16    sequence: the sender's message counter, wraps 65535 -> 0
10       u16    length M = N - 12
12       M      message payload
=======  =====  =================================================================

Processed variables, message 0x34 (1 per second)
------------------------------------------------
120 bytes, or 156 with the extra variables (burst count): a 24-byte DSC/PIC block (we send
dsc_id_legal = pic_id_legal = 1, 2 channels, gain and offset 0/1, all else 0), two 4-byte
impedance blocks (u16 impedance in 100 ohm, u16 test result: bit 0x1 high, 0x2 noise, 0x4 lead
off), four u32 settings (filters, smoothing, two artifact masks; we send 0), then three trend
blocks (channel 1, channel 2, channels 1+2) of 24 bytes (36 with extra variables):

=======  =====  =================================================================
+0       i16    suppression ratio SR, 0.1 %       (0 .. 1000)
+2       i16    SEF95, 0.01 Hz                    (0 .. 3000)
+4       i16    BIS bits (we send 0)
+6       i16    BIS, 0.1                          (0 .. 1000)
+8, +10  i16    alternate BIS indices (we send the BIS)
+12      i16    total power, 0.01 dB              (0 .. 10000)
+14      i16    EMG, 0.01 dB                      (0 .. 10000)
+16      i32    SQI, 0.1 %                        (0 .. 1000)
+20      u32    artifact bits of the last second
+24      i16    bursts per minute (extra variables only, 0 .. 30), then 5 reserved i16
=======  =====  =================================================================

Units match PROTOCOL.md section 5. Our encoder writes the same values to all three trend blocks
and both impedance blocks; the decoder reads trend block 0 and impedance block 0.

Invalid values: the Vista's own convention, a signed value at or below -3277
(:data:`INVALID_LIMIT`) means "no value". We send -32768 (:data:`INVALID`) and decode any value
<= -3277 as ``None``. (The CAN side uses 0xFFFF; the bridge maps ``None`` to it.)
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum
from typing import ClassVar

from protocols.errors import ProtocolError
from protocols.serial_framing import BadChecksumError, BadFrameError, FrameScanner

__all__ = [
    "BAUD_RATE",
    "INVALID",
    "INVALID_LIMIT",
    "MAX_DATA_BYTES",
    "MSG_PROCESSED_VARS",
    "MSG_START_PROCESSED_VARS",
    "MSG_STOP_PROCESSED_VARS",
    "ROUTING_ID_EEG",
    "SYNC",
    "Directive",
    "ProcessedVariables",
    "VistaError",
    "VistaMessage",
    "VistaPacket",
    "VistaParser",
    "body_checksum",
]

BAUD_RATE = 57600
SYNC = b"\xba\xab"
MAX_DATA_BYTES = 1024
ROUTING_ID_EEG = 4
MSG_PROCESSED_VARS = 0x34
MSG_START_PROCESSED_VARS = 0x73
MSG_STOP_PROCESSED_VARS = 0x74
INVALID_LIMIT = -3277
INVALID = -32768

_L1_HEADER = struct.Struct("<2sHHH")
_L1_CHECKSUM = struct.Struct("<H")
_L2_HEADER = struct.Struct("<IIHH")
# dsc_id, dsc_id_legal, pic_id, pic_id_legal, numofchan, quick_test, gain num/div, offset num/div
_DSC_INFO = struct.Struct("<BBBBHHiiii")
_IMPEDANCE = struct.Struct("<HH")
_SETTINGS = struct.Struct("<IIII")
_TREND = struct.Struct("<hhhhhhhhiI")
_TREND_EXTRA = struct.Struct("<h5h")
_SIZE = _DSC_INFO.size + 2 * _IMPEDANCE.size + _SETTINGS.size + 3 * _TREND.size
_SIZE_EXTRA = _SIZE + 3 * _TREND_EXTRA.size
assert (_SIZE, _SIZE_EXTRA) == (120, 156)

IMPEDANCE_LEAD_OFF = 0x4
IMPEDANCE_UNIT_OHM = 100


class VistaError(ProtocolError):
    """A packet, message or payload that is not valid in this dialect."""


class Directive(IntEnum):
    """L1 directive."""

    DATA = 1
    ACK = 2
    NAK = 3


def body_checksum(body: bytes) -> int:
    """16-bit additive checksum: the sum of the bytes modulo 65536."""
    return sum(body) & 0xFFFF


def _check_u16(value: int, field: str) -> None:
    if not 0 <= value <= 0xFFFF:
        raise ValueError(f"{field}: {value} outside 0..65535")


@dataclass(frozen=True)
class VistaPacket:
    """One L1 packet.

    Attributes
    ----------
    packet_number : int
        0..65535.
    directive : Directive
        DATA, ACK or NAK.
    data : bytes
        For DATA, an L2 message (:class:`VistaMessage`); empty for ACK and NAK.
    """

    packet_number: int
    directive: Directive
    data: bytes = b""

    def __post_init__(self) -> None:
        _check_u16(self.packet_number, "packet_number")
        try:
            object.__setattr__(self, "directive", Directive(self.directive))
        except ValueError:
            raise ValueError(
                f"directive: {self.directive!r} is not 1 DATA, 2 ACK or 3 NAK"
            ) from None
        if len(self.data) > MAX_DATA_BYTES:
            raise ValueError(
                f"data: {len(self.data)} bytes exceed the maximum {MAX_DATA_BYTES} bytes"
            )
        if self.directive is not Directive.DATA and self.data:
            raise ValueError(f"data: {self.directive.name} packets carry no data")

    def encode(self) -> bytes:
        """The packet's bytes, sync and checksum included."""
        head = _L1_HEADER.pack(SYNC, self.packet_number, len(self.data), self.directive)
        body = head[len(SYNC) :] + self.data
        return SYNC + body + _L1_CHECKSUM.pack(body_checksum(body))

    @classmethod
    def decode(cls, frame: bytes) -> VistaPacket:
        """Check and decode one complete packet.

        Raises
        ------
        BadFrameError
            If the sync, length or directive is wrong.
        BadChecksumError
            If the checksum does not match.
        """
        if len(frame) < _L1_HEADER.size + _L1_CHECKSUM.size:
            raise BadFrameError(f"packet: {len(frame)} bytes are fewer than the minimum 10")
        sync, number, length, directive = _L1_HEADER.unpack_from(frame)
        if sync != SYNC:
            raise BadFrameError(f"packet sync: {sync.hex(' ')} is not ba ab")
        _check_header(length, directive)
        if len(frame) != _L1_HEADER.size + length + _L1_CHECKSUM.size:
            raise BadFrameError(f"packet: data_length {length} but {len(frame)} bytes")
        body = frame[len(SYNC) : -_L1_CHECKSUM.size]
        (received,) = _L1_CHECKSUM.unpack_from(frame, len(frame) - _L1_CHECKSUM.size)
        computed = body_checksum(body)
        if received != computed:
            raise BadChecksumError(
                f"packet checksum: received 0x{received:04x}, computed 0x{computed:04x}"
            )
        return cls(number, Directive(directive), frame[_L1_HEADER.size : -_L1_CHECKSUM.size])


def _check_header(length: int, directive: int) -> None:
    if directive not in Directive.__members__.values():
        raise BadFrameError(f"packet directive: {directive} is not 1 DATA, 2 ACK or 3 NAK")
    if length > MAX_DATA_BYTES:
        raise BadFrameError(
            f"packet data_length: {length} exceeds the maximum {MAX_DATA_BYTES} bytes"
        )
    if directive != Directive.DATA and length:
        raise BadFrameError(f"packet data_length: {length} in an ACK/NAK packet (must be 0)")


class VistaParser(FrameScanner[VistaPacket]):
    """Incremental parser: ``feed(chunk)`` returns the checksum-valid packets completed.

    Rules and counters: :mod:`protocols.serial_framing`. The buffer holds at most 1033 bytes
    between calls (largest packet 1034 bytes).
    """

    sync: ClassVar[bytes] = SYNC
    max_frame_bytes: ClassVar[int] = _L1_HEADER.size + MAX_DATA_BYTES + _L1_CHECKSUM.size

    def _candidate_length(self, candidate: bytes) -> int | None:
        if len(candidate) < _L1_HEADER.size:
            return None
        _, _, length, directive = _L1_HEADER.unpack_from(candidate)
        _check_header(length, directive)
        return _L1_HEADER.size + length + _L1_CHECKSUM.size

    def _decode_frame(self, frame: bytes) -> VistaPacket:
        return VistaPacket.decode(frame)


@dataclass(frozen=True)
class VistaMessage:
    """One L2 message (the data of a DATA packet).

    Attributes
    ----------
    routing_id : int
        u32, :data:`ROUTING_ID_EEG` for EEG messages.
    message_id : int
        u32, e.g. :data:`MSG_PROCESSED_VARS`.
    sequence : int
        Message counter 0..65535.
    payload : bytes
        Message payload, at most 1012 bytes.
    """

    routing_id: int
    message_id: int
    sequence: int
    payload: bytes = b""

    def __post_init__(self) -> None:
        for field, value in (("routing_id", self.routing_id), ("message_id", self.message_id)):
            if not 0 <= value <= 0xFFFFFFFF:
                raise ValueError(f"{field}: {value} outside 0..4294967295")
        _check_u16(self.sequence, "sequence")
        limit = MAX_DATA_BYTES - _L2_HEADER.size
        if len(self.payload) > limit:
            raise ValueError(f"payload: {len(self.payload)} bytes exceed the maximum {limit}")

    def encode(self) -> bytes:
        """The message bytes (the data of a DATA packet)."""
        head = _L2_HEADER.pack(self.routing_id, self.message_id, self.sequence, len(self.payload))
        return head + self.payload

    @classmethod
    def decode(cls, data: bytes) -> VistaMessage:
        """Decode the data of a DATA packet.

        Raises
        ------
        VistaError
            If the data is shorter than the header or its length field disagrees.
        """
        if len(data) < _L2_HEADER.size:
            raise VistaError(f"message: {len(data)} bytes are fewer than the header's 12")
        routing_id, message_id, sequence, length = _L2_HEADER.unpack_from(data)
        if length != len(data) - _L2_HEADER.size:
            raise VistaError(
                f"message length: field says {length}, data holds {len(data) - _L2_HEADER.size}"
            )
        return cls(routing_id, message_id, sequence, data[_L2_HEADER.size :])

    def to_packet(self, packet_number: int) -> VistaPacket:
        """This message in a DATA packet."""
        return VistaPacket(packet_number, Directive.DATA, self.encode())


_RANGES = {
    "bis_tenths": 1000,
    "sqi_permille": 1000,
    "sr_permille": 1000,
    "sef95_centihz": 3000,
    "emg_centidb": 10000,
    "total_power_centidb": 10000,
}
IMPEDANCE_MAX_OHM = 0xFFFF * IMPEDANCE_UNIT_OHM
BURSTS_MAX_PER_MIN = 30


def _from_wire(raw: int, field: str) -> int | None:
    if raw <= INVALID_LIMIT:
        return None
    if not 0 <= raw <= _RANGES[field]:
        raise VistaError(f"{field}: {raw} outside 0..{_RANGES[field]}")
    return raw


@dataclass(frozen=True)
class ProcessedVariables:
    """Processed variables (message 0x34), in the units of PROTOCOL.md section 5.

    Attributes
    ----------
    bis_tenths : int or None
        BIS in 0.1 (0..1000); None: no value.
    sqi_permille : int or None
        Signal quality index in 0.1 % (0..1000).
    sr_permille : int or None
        Suppression ratio in 0.1 % (0..1000).
    sef95_centihz : int or None
        Spectral edge frequency 95 % in 0.01 Hz (0..3000).
    emg_centidb : int or None
        EMG power in 0.01 dB (0..10000).
    total_power_centidb : int or None
        Total power in 0.01 dB (0..10000).
    impedance_ohm : int
        Electrode impedance in ohm, sent in steps of 100 ohm (rounded half to even).
    lead_off : bool
        Lead-off bit of the impedance test result.
    artifact_bits : int
        Artifact bits of the last second (u32); non-zero means artifact.
    bursts_per_min : int or None
        Burst count per minute (0..30); when given, the 156-byte layout with extra variables is
        sent, otherwise the 120-byte one (and decoding that gives None).
    """

    bis_tenths: int | None
    sqi_permille: int | None
    sr_permille: int | None
    sef95_centihz: int | None
    emg_centidb: int | None
    total_power_centidb: int | None
    impedance_ohm: int = 0
    lead_off: bool = False
    artifact_bits: int = 0
    bursts_per_min: int | None = None

    def __post_init__(self) -> None:
        for field, limit in _RANGES.items():
            value = getattr(self, field)
            if value is not None and not 0 <= value <= limit:
                raise ValueError(f"{field}: {value} outside 0..{limit}")
        if not 0 <= self.impedance_ohm <= IMPEDANCE_MAX_OHM:
            raise ValueError(f"impedance_ohm: {self.impedance_ohm} outside 0..{IMPEDANCE_MAX_OHM}")
        if not 0 <= self.artifact_bits <= 0xFFFFFFFF:
            raise ValueError(f"artifact_bits: {self.artifact_bits} outside 0..4294967295")
        if self.bursts_per_min is not None and not 0 <= self.bursts_per_min <= BURSTS_MAX_PER_MIN:
            raise ValueError(
                f"bursts_per_min: {self.bursts_per_min} outside 0..{BURSTS_MAX_PER_MIN}"
            )

    def encode(self) -> bytes:
        """The message payload (120 bytes, or 156 with ``bursts_per_min``)."""

        def wire(value: int | None) -> int:
            return INVALID if value is None else value

        bis = wire(self.bis_tenths)
        trend = _TREND.pack(
            wire(self.sr_permille),
            wire(self.sef95_centihz),
            0,
            bis,
            bis,
            bis,
            wire(self.total_power_centidb),
            wire(self.emg_centidb),
            wire(self.sqi_permille),
            self.artifact_bits,
        )
        if self.bursts_per_min is not None:
            trend += _TREND_EXTRA.pack(self.bursts_per_min, 0, 0, 0, 0, 0)
        impedance = _IMPEDANCE.pack(
            round(self.impedance_ohm / IMPEDANCE_UNIT_OHM),
            IMPEDANCE_LEAD_OFF if self.lead_off else 0,
        )
        dsc = _DSC_INFO.pack(0, 1, 0, 1, 2, 0, 0, 1, 0, 1)
        return dsc + impedance * 2 + _SETTINGS.pack(0, 0, 0, 0) + trend * 3

    @classmethod
    def decode(cls, payload: bytes) -> ProcessedVariables:
        """Decode a 120- or 156-byte payload.

        Raises
        ------
        VistaError
            If the length is neither, or a value is outside its range.
        """
        if len(payload) not in (_SIZE, _SIZE_EXTRA):
            raise VistaError(
                f"processed variables: {len(payload)} bytes, expected {_SIZE} or {_SIZE_EXTRA}"
            )
        offset = _DSC_INFO.size
        impedance, test_result = _IMPEDANCE.unpack_from(payload, offset)
        offset += 2 * _IMPEDANCE.size + _SETTINGS.size
        sr, sef95, _bits, bis, _alt, _alt2, tp, emg, sqi, artifact = _TREND.unpack_from(
            payload, offset
        )
        bursts: int | None = None
        if len(payload) == _SIZE_EXTRA:
            bursts = _TREND_EXTRA.unpack_from(payload, offset + _TREND.size)[0]
            if not 0 <= bursts <= BURSTS_MAX_PER_MIN:
                raise VistaError(f"bursts_per_min: {bursts} outside 0..{BURSTS_MAX_PER_MIN}")
        return cls(
            bis_tenths=_from_wire(bis, "bis_tenths"),
            sqi_permille=_from_wire(sqi, "sqi_permille"),
            sr_permille=_from_wire(sr, "sr_permille"),
            sef95_centihz=_from_wire(sef95, "sef95_centihz"),
            emg_centidb=_from_wire(emg, "emg_centidb"),
            total_power_centidb=_from_wire(tp, "total_power_centidb"),
            impedance_ohm=impedance * IMPEDANCE_UNIT_OHM,
            lead_off=bool(test_result & IMPEDANCE_LEAD_OFF),
            artifact_bits=artifact,
            bursts_per_min=bursts,
        )

    def to_message(self, sequence: int) -> VistaMessage:
        """This payload as message 0x34 (routing :data:`ROUTING_ID_EEG`)."""
        return VistaMessage(ROUTING_ID_EEG, MSG_PROCESSED_VARS, sequence, self.encode())
