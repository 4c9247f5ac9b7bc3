"""Errors: :class:`TivaHilError` is the root of every exception the project defines, each also
keeping its builtin base, so callers that only know the builtin still catch it. The errors of the
wire (this codec, the serial framing and dialects) derive from :class:`ProtocolError`, also a
:class:`ValueError`. Every error names what went wrong precisely enough to act on it without a
debugger: an :class:`EncodeError` names the frame, the field, the limit and the value; a
:class:`DecodeError` names the COB-ID, the field and the value; an unknown COB-ID is an
:class:`UnknownCobIdError`.
"""

from __future__ import annotations

__all__ = [
    "DecodeError",
    "E2ECrcError",
    "EncodeError",
    "ProtocolError",
    "TivaHilError",
    "UnknownCobIdError",
]


class TivaHilError(Exception):
    """Root of every exception the project defines."""


class ProtocolError(TivaHilError, ValueError):
    """Base class of every error of the wire: TIVA-CAN codec, E2E, serial framing and dialects."""


class EncodeError(ProtocolError):
    """A frame was built with a value its wire field cannot hold.

    Parameters
    ----------
    frame
        Frame name as in PROTOCOL.md section 2 (``"PUMP_CMD"``).
    field
        Field name (``"rate_ul_h"``).
    limit
        The violated limit in words (``"at most 4294967295 uL/h"``).
    value
        The offending value.
    """

    def __init__(self, frame: str, field: str, limit: str, value: object) -> None:
        self.frame = frame
        self.field = field
        self.limit = limit
        self.value = value
        super().__init__(f"{frame}.{field}: {value!r} is out of range, must be {limit}")


class DecodeError(ProtocolError):
    """Received bytes do not form a valid frame.

    Parameters
    ----------
    cob_id
        The COB-ID the bytes arrived on.
    field
        The field that is wrong (``"dlc"``, ``"crc"``, ``"command"``...).
    value
        The value found on the wire.
    reason
        What was expected instead, in words.
    """

    def __init__(self, cob_id: int, field: str, value: object, reason: str) -> None:
        self.cob_id = cob_id
        self.field = field
        self.value = value
        self.reason = reason
        shown = value if isinstance(value, str) else repr(value)
        super().__init__(f"COB-ID 0x{cob_id:03X}: {field} = {shown} is invalid, {reason}")


class E2ECrcError(DecodeError):
    """The E2E Profile 11 CRC (byte 0) does not match the frame's contents and DataID."""


class UnknownCobIdError(ProtocolError, LookupError):
    """No TIVA-CAN frame is defined on this COB-ID (SDO frames are the canopen package's)."""

    def __init__(self, cob_id: int) -> None:
        self.cob_id = cob_id
        super().__init__(f"COB-ID 0x{cob_id:03X} is not a TIVA-CAN v1 frame")
