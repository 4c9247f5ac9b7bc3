"""E2E protection of the process frames: AUTOSAR E2E Profile 11 (PROTOCOL.md section 3).

The CRC itself comes from the ``autosar-e2e`` package (module ``e2e.p11``), in DataID mode
NIBBLE with DataID = the frame's COB-ID: byte 0 is the CRC-8 SAE J1850, byte 1's low nibble the
counter 0..14, its high nibble the DataID's high-byte nibble. This module adds what the package
leaves to the application: the sender's counter (:class:`E2ECounter`) and the receiver's
sequence rules (:class:`E2EReceiver`). Pure: no clocks, no I/O.

Receiver rules, made precise (the choices are listed in ``protocols/README.md``):

* A frame whose length is not 8 is dropped (``LENGTH_ERROR``), one whose CRC fails is dropped
  (``CRC_ERROR``); neither changes the reference counter. A counter of 15 fails the check of
  ``e2e.p11`` whatever the CRC, so it is a ``CRC_ERROR`` too.
* ``delta = (counter - reference) mod 15``, the reference being the counter of the last
  *accepted* frame. Delta 0 is a repeat (``REPEATED``), ignored: not delivered, not a drop;
  delta 1 is ``OK``; delta 2..3 is ``OK_SOME_LOST`` (delta - 1 frames counted as lost). Such a
  frame is accepted whatever came before it: one unexpected frame in the stream (a stray or
  foreign frame with a valid CRC) is dropped and leaves the sender's stream in sync.
* Any other delta is ``WRONG_SEQUENCE``: dropped, and its counter starts a *candidate* stream.
  A frame whose delta to the candidate's latest frame is 1..3 continues it: the first is
  dropped (``SYNCING``), the second re-synchronises the receiver on the candidate stream
  (it becomes the reference) and is delivered, so a sender that restarted its counter loses
  two frames. A CRC or length error restarts that count; a repeat of the candidate's latest
  frame neither counts nor breaks; a frame that fits neither stream starts a new candidate.
* A new receiver is in sync with reference 0, the value of a new :class:`E2ECounter`, so the
  first frame of a fresh sender (counter 1) is accepted.
* ``consecutive_drops`` counts dropped frames since the last delivered one (repeats do not
  count); PROTOCOL.md's pump comm-fault triggers at three consecutive dropped ``PUMP_CMD``.
"""

from __future__ import annotations

import dataclasses
import enum
from typing import Final, TypeVar

from e2e.p11 import E2E_P11_DATAID_NIBBLE, e2e_p11_check, e2e_p11_protect

__all__ = [
    "COUNTER_MAX",
    "E2E_LENGTH",
    "E2ECounter",
    "E2EReceiver",
    "E2EStats",
    "RxStatus",
    "e2e_check",
    "e2e_counter",
    "e2e_protect",
]

#: largest counter value; the counter wraps 14 -> 0
COUNTER_MAX: Final = 14
_COUNTER_MODULO: Final = COUNTER_MAX + 1
#: length in bytes of every E2E-protected frame (DLC 8, header included)
E2E_LENGTH: Final = 8
#: largest accepted counter delta (2..3 means 1..2 frames were lost)
_MAX_DELTA: Final = 3
#: consecutive valid frames needed to re-synchronise
_RESYNC_FRAMES: Final = 2


def e2e_protect(buffer: bytearray, cob_id: int, counter: int) -> None:
    """Write the E2E header (byte 1: counter and DataID nibble, byte 0: CRC) in place.

    Parameters
    ----------
    buffer
        The 8-byte frame; bytes 2-7 hold the payload, bytes 0-1 are overwritten.
    cob_id
        The frame's COB-ID, used as DataID.
    counter
        The E2E counter 0..14.
    """
    if not 0 <= counter <= COUNTER_MAX:
        raise ValueError(f"counter: {counter!r} is out of range, must be 0..{COUNTER_MAX}")
    buffer[1] = counter
    e2e_p11_protect(buffer, cob_id, data_id_mode=E2E_P11_DATAID_NIBBLE, increment_counter=False)


def e2e_check(data: bytes | bytearray, cob_id: int) -> bool:
    """True if the Profile 11 CRC and DataID nibble of ``data`` match ``cob_id``."""
    # e2e_p11_check wants a writable buffer; it does not change it, the copy keeps ``data`` safe
    return len(data) == E2E_LENGTH and e2e_p11_check(
        bytearray(data), cob_id, data_id_mode=E2E_P11_DATAID_NIBBLE
    )


def e2e_counter(data: bytes | bytearray) -> int:
    """The E2E counter of a frame (low nibble of byte 1); 15 is invalid on the wire."""
    return data[1] & 0x0F


_F = TypeVar("_F")


class E2ECounter:
    """The sender's counter of one (producer, COB-ID) stream: 1, 2, ..., 14, 0, 1, ...

    A new counter is at 0, so the first frame it stamps carries counter 1, as PROTOCOL.md's
    reference vectors show.
    """

    __slots__ = ("_value",)

    def __init__(self) -> None:
        self._value = 0

    @property
    def value(self) -> int:
        """The counter of the frame sent last (0 before the first)."""
        return self._value

    def next(self) -> int:
        """Advance and return the counter for the next frame."""
        self._value = (self._value + 1) % _COUNTER_MODULO
        return self._value

    def stamp(self, frame: _F) -> _F:
        """A copy of the frame value ``frame`` carrying the next counter."""
        return dataclasses.replace(frame, counter=self.next())  # type: ignore[type-var]


class RxStatus(enum.Enum):
    """Verdict of :meth:`E2EReceiver.check` on one frame."""

    OK = "ok"
    OK_SOME_LOST = "ok, some frames lost"
    REPEATED = "repeated"
    WRONG_SEQUENCE = "wrong sequence"
    CRC_ERROR = "CRC error"
    LENGTH_ERROR = "length error"
    SYNCING = "dropped while re-synchronising"

    @property
    def accepted(self) -> bool:
        """The frame is to be delivered to the application."""
        return self in (RxStatus.OK, RxStatus.OK_SOME_LOST)

    @property
    def dropped(self) -> bool:
        """The frame is discarded and counts as a drop (a repeat is neither)."""
        return not self.accepted and self is not RxStatus.REPEATED


@dataclasses.dataclass(frozen=True, slots=True)
class E2EStats:
    """Counts of one receiver since it was made or reset (numbers of frames)."""

    accepted: int = 0
    lost: int = 0
    repeated: int = 0
    crc_errors: int = 0
    length_errors: int = 0
    sequence_errors: int = 0
    sync_drops: int = 0
    consecutive_drops: int = 0


class E2EReceiver:
    """Receiver state of one (producer, COB-ID) stream implementing PROTOCOL.md section 3.

    Parameters
    ----------
    cob_id
        The COB-ID of the stream, used as DataID.
    """

    def __init__(self, cob_id: int) -> None:
        self.cob_id = cob_id
        self.reset()

    def reset(self) -> None:
        """Return to the initial state (in sync, reference counter 0) and zero the counts."""
        self._reference = 0
        self._candidate: int | None = None
        self._run = 0
        self._counts = {f.name: 0 for f in dataclasses.fields(E2EStats)}

    @property
    def in_sync(self) -> bool:
        """False between a sequence error and the next accepted frame."""
        return self._candidate is None

    @property
    def consecutive_drops(self) -> int:
        """Frames dropped since the last accepted one (repeats excluded)."""
        return self._counts["consecutive_drops"]

    @property
    def stats(self) -> E2EStats:
        """A snapshot of the counts."""
        return E2EStats(**self._counts)

    def check(self, data: bytes | bytearray) -> RxStatus:
        """Apply the receiver rules to one received frame and update the state.

        Parameters
        ----------
        data
            The frame's data bytes as received (any length).

        Returns
        -------
        RxStatus
            ``status.accepted`` tells whether the frame is to be decoded and used.
        """
        status = self._classify(data)
        c = self._counts
        if status.accepted:
            c["accepted"] += 1
            c["consecutive_drops"] = 0
        elif status is RxStatus.REPEATED:
            c["repeated"] += 1
        else:
            c["consecutive_drops"] += 1
            key = {
                RxStatus.CRC_ERROR: "crc_errors",
                RxStatus.LENGTH_ERROR: "length_errors",
                RxStatus.WRONG_SEQUENCE: "sequence_errors",
                RxStatus.SYNCING: "sync_drops",
            }[status]
            c[key] += 1
        return status

    def _classify(self, data: bytes | bytearray) -> RxStatus:
        if len(data) != E2E_LENGTH:
            self._run = 0
            return RxStatus.LENGTH_ERROR
        if not e2e_check(data, self.cob_id):
            self._run = 0
            return RxStatus.CRC_ERROR
        counter = e2e_counter(data)  # 0..14: e2e_p11_check refuses a counter of 15
        delta = (counter - self._reference) % _COUNTER_MODULO
        if delta == 0:
            return RxStatus.REPEATED
        if delta <= _MAX_DELTA:  # the accepted stream goes on, whatever came in between
            self._reference, self._candidate, self._run = counter, None, 0
            return self._accepted(delta)
        if self._candidate is not None:
            chained = (counter - self._candidate) % _COUNTER_MODULO
            if chained == 0:
                return RxStatus.REPEATED
            if chained <= _MAX_DELTA:  # another stream, consistent with itself
                self._candidate = counter
                self._run += 1
                if self._run < _RESYNC_FRAMES:
                    return RxStatus.SYNCING
                self._reference, self._candidate, self._run = counter, None, 0
                return self._accepted(chained)
        self._candidate, self._run = counter, 0
        return RxStatus.WRONG_SEQUENCE

    def _accepted(self, delta: int) -> RxStatus:
        if delta == 1:
            return RxStatus.OK
        self._counts["lost"] += delta - 1
        return RxStatus.OK_SOME_LOST
