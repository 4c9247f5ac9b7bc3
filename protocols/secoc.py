"""The secure profile of TIVA-CAN (PROTOCOL.md section 9): AUTOSAR SecOC-style authentication
of every frame on CAN FD, with AES-128-CMAC from the ``cryptography`` package. Pure: no clocks,
no I/O (the key comes from the caller).

A *secured frame* carries a classic frame of the frame table (its identifier unchanged) in a CAN
FD frame of :data:`SECURED_LENGTH` (20) bytes::

    bytes 0-7    the classic frame's data, padded with 0x00 to 8 bytes
    byte  8      its length n (0..8)
    bytes 9-11   the low 24 bits of the freshness value FV, little-endian
    bytes 12-19  the authenticator: AES-128-CMAC(key, DataID || data[0:n] || FV), first 8 bytes

DataID is the COB-ID as two bytes big-endian, FV the full 64-bit freshness value big-endian.
Each sender keeps one FV per COB-ID (:class:`SecOcSender`: 1 for its first frame, +1 for each
next one); each receiver keeps the last accepted FV per COB-ID (:class:`SecOcReceiver`) and
rebuilds the full FV from the 24 bits sent (SecOC's reconstruction, the profile's
resynchronisation): above the latest accepted low bits the high bits are the latest's, else the
next. So a receiver follows its sender across any loss of fewer than 2**24 frames and across
wraps; a replayed (older) frame is rebuilt with the next high bits and fails its MAC. A frame
that fails is told apart (one more MAC, on failures only): it verifies as an older frame
(``REPLAYED``), or does not verify at all (``BAD_MAC``), or is no secured frame (``NOT_SECURED``:
a classic frame, an FD frame of another length), or has a secured frame's length with a trailer
that cannot be (``MALFORMED``: n > 8, non-zero padding). None of them moves the receiver's state.
"""

from __future__ import annotations

import enum
import struct
from typing import Final, NamedTuple

from cryptography.hazmat.primitives.ciphers import algorithms
from cryptography.hazmat.primitives.cmac import CMAC

from protocols.errors import EncodeError, ProtocolError

__all__ = [
    "FV_BITS_SENT",
    "KEY_BYTES",
    "MAC_BYTES",
    "REASONS",
    "REASON_CODES",
    "SECURED_LENGTH",
    "SECURITY_EMCY",
    "SecOcKey",
    "SecOcReceiver",
    "SecOcSender",
    "SecOcStatus",
    "Verified",
    "authentic_data",
    "secure_frame",
]

#: AES-128 key length, bytes
KEY_BYTES: Final = 16
#: the authentic (classic) part of a secured frame, bytes
AUTHENTIC_BYTES: Final = 8
#: bits of the freshness value a secured frame carries
FV_BITS_SENT: Final = 24
#: bytes of the truncated authenticator (64 bits)
MAC_BYTES: Final = 8
#: CAN FD data length of every secured frame (a valid FD length: 8 + 1 + 3 + 8)
SECURED_LENGTH: Final = AUTHENTIC_BYTES + 1 + FV_BITS_SENT // 8 + MAC_BYTES
_FV_SENT_MASK: Final = (1 << FV_BITS_SENT) - 1
_FV_MAX: Final = (1 << 64) - 1
_FV_AT: Final = AUTHENTIC_BYTES + 1
_MAC_AT: Final = _FV_AT + FV_BITS_SENT // 8
_DATA_ID: Final = struct.Struct(">H")
_FV_FULL: Final = struct.Struct(">Q")
_PADDING: Final = bytes(AUTHENTIC_BYTES)


class SecOcKeyError(ProtocolError):
    """A key that is not :data:`KEY_BYTES` long."""


class SecOcKey:
    """An AES-128 key, ready to authenticate (one CMAC context, copied for each frame)."""

    __slots__ = ("_cmac",)

    def __init__(self, key: bytes) -> None:
        if len(key) != KEY_BYTES:
            raise SecOcKeyError(f"key: {len(key)} bytes, must be {KEY_BYTES} (AES-128)")
        self._cmac = CMAC(algorithms.AES(key))

    def mac(self, cob_id: int, data: bytes, fv: int) -> bytes:
        """The truncated authenticator of ``data`` on ``cob_id`` with freshness ``fv``."""
        cmac = self._cmac.copy()
        cmac.update(_DATA_ID.pack(cob_id) + data + _FV_FULL.pack(fv))
        return cmac.finalize()[:MAC_BYTES]


def secure_frame(key: SecOcKey, cob_id: int, data: bytes, fv: int) -> bytes:
    """The data bytes of the secured frame of ``data`` (at most 8 bytes) on ``cob_id``."""
    if len(data) > AUTHENTIC_BYTES:
        raise EncodeError("SECURED", "n", f"at most {AUTHENTIC_BYTES} bytes", len(data))
    if not 1 <= fv <= _FV_MAX:
        raise EncodeError("SECURED", "fv", f"1..{_FV_MAX}", fv)
    return (
        data
        + _PADDING[len(data) :]
        + bytes((len(data),))
        + (fv & _FV_SENT_MASK).to_bytes(FV_BITS_SENT // 8, "little")
        + key.mac(cob_id, data, fv)
    )


def authentic_data(secured: bytes) -> bytes | None:
    """The classic frame inside a secured frame, unverified (for logs and tools that hold no
    key); None if ``secured`` is no well-formed secured frame."""
    if len(secured) != SECURED_LENGTH:
        return None
    n = secured[AUTHENTIC_BYTES]
    if n > AUTHENTIC_BYTES or any(secured[n:AUTHENTIC_BYTES]):
        return None
    return bytes(secured[:n])


class SecOcSender:
    """The freshness values of the COB-IDs one process sends (one producer per COB-ID)."""

    def __init__(self, key: SecOcKey) -> None:
        self._key = key
        self._fv: dict[int, int] = {}

    def secure(self, cob_id: int, data: bytes) -> bytes:
        """``data`` on ``cob_id`` as a secured frame, with the next freshness value."""
        fv = self._fv.get(cob_id, 0) + 1
        self._fv[cob_id] = fv
        return secure_frame(self._key, cob_id, data, fv)


#: bytes 3-7 of the security EMCY 0xFF20 (PROTOCOL.md 9.4): refused COB-ID, reason, refusals
#: since the previous one (u16, saturating)
SECURITY_EMCY: Final = struct.Struct("<HBH")


class SecOcStatus(enum.Enum):
    """What a receiver made of a frame."""

    ACCEPTED = "accepted"
    NOT_SECURED = "not-secured"
    MALFORMED = "malformed"
    BAD_MAC = "bad-mac"
    REPLAYED = "replayed"

    @property
    def accepted(self) -> bool:
        return self is SecOcStatus.ACCEPTED


#: the reason byte of the security EMCY
REASON_CODES: Final = {
    SecOcStatus.NOT_SECURED: 1,
    SecOcStatus.MALFORMED: 2,
    SecOcStatus.BAD_MAC: 3,
    SecOcStatus.REPLAYED: 4,
}
#: reason byte -> reason
REASONS: Final = {code: status.value for status, code in REASON_CODES.items()}


class Verified(NamedTuple):
    """A receiver's verdict on one frame: the classic data if accepted, and the rebuilt FV."""

    status: SecOcStatus
    data: bytes | None = None
    fv: int | None = None


_NOT_SECURED: Final = Verified(SecOcStatus.NOT_SECURED)
_MALFORMED: Final = Verified(SecOcStatus.MALFORMED)
_BAD_MAC: Final = Verified(SecOcStatus.BAD_MAC)
_ACCEPTED: Final = SecOcStatus.ACCEPTED


class SecOcReceiver:
    """The last accepted freshness value of every COB-ID one process receives."""

    def __init__(self, key: SecOcKey) -> None:
        self._key = key
        self._fv: dict[int, int] = {}

    def latest_fv(self, cob_id: int) -> int:
        """The freshness value of the last frame accepted on ``cob_id`` (0: none yet)."""
        return self._fv.get(cob_id, 0)

    def verify(self, cob_id: int, secured: bytes, is_fd: bool = True) -> Verified:
        """Check one received frame; only an accepted one moves the state of ``cob_id``."""
        if not is_fd or len(secured) != SECURED_LENGTH:
            return _NOT_SECURED
        n = secured[AUTHENTIC_BYTES]
        if n > AUTHENTIC_BYTES or secured[n:AUTHENTIC_BYTES] != _PADDING[n:]:
            return _MALFORMED
        data = secured[:n]
        sent = int.from_bytes(secured[_FV_AT:_MAC_AT], "little")
        mac = secured[_MAC_AT:]
        latest = self._fv.get(cob_id, 0)
        high = latest >> FV_BITS_SENT
        if sent <= latest & _FV_SENT_MASK:
            high += 1
        fv = (high << FV_BITS_SENT) | sent
        if fv <= _FV_MAX and self._key.mac(cob_id, data, fv) == mac:
            self._fv[cob_id] = fv
            return Verified(_ACCEPTED, data, fv)
        older = fv - (1 << FV_BITS_SENT)
        if 1 <= older <= latest and self._key.mac(cob_id, data, older) == mac:
            return Verified(SecOcStatus.REPLAYED, None, older)
        return _BAD_MAC
