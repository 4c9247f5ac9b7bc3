"""Incremental, resynchronising frame scanner shared by the serial dialects.

Pure code: no pyserial, no clocks, no threads. A receive loop reads whatever bytes the port gives
and passes them to :meth:`FrameScanner.feed`, which returns every frame completed by them.

Scanning rule (the definition the tests check)
----------------------------------------------
The scanner looks for the dialect's start bytes. At a start position it asks the dialect for the
total frame length (from the header; a header the dialect rejects is a *bad frame*), waits until
that many bytes are buffered, then asks the dialect to check and decode the frame. A frame that
fails its checksum (*bad checksum*) or its structure (*bad frame*) is never returned: the
scanner discards only its first byte and searches again from the next byte, so a valid frame
that starts anywhere after the damaged bytes is found, even when a corrupted length field
claimed bytes that belong to it. Bytes before a start position are garbage and discarded.

The result is independent of how the stream is chunked (byte by byte, split frames, several
frames in one chunk): it equals one greedy left-to-right pass over the whole stream.

Buffer bound
------------
A candidate is never longer than the dialect's ``max_frame_bytes`` (a longer length field is a bad
frame), so between calls the scanner holds at most ``max_frame_bytes - 1`` bytes: an incomplete
frame, or a tail that may begin one. Nothing can overflow; every byte given to :meth:`feed` ends up
in exactly one returned frame, in ``discarded_bytes``, or in the buffer (``buffered_bytes``).

A damaged length field can make the scanner wait for bytes that never come (a request/reply link
goes quiet). A dialect may reject an incomplete candidate early when the bytes received so far
already make it invalid (NE-1000: a non-printable byte inside the payload), which resolves most
such waits as soon as the next frame arrives. Otherwise a receive loop that sees the line idle
calls :meth:`flush`, which treats the input as ended: it returns every complete frame still
buffered and discards the rest (counted in ``truncated``).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import ClassVar, Generic, TypeVar

from protocols.errors import ProtocolError

__all__ = [
    "BadChecksumError",
    "BadFrameError",
    "FrameScanner",
    "ScannerCounters",
]

FrameT = TypeVar("FrameT")


class BadChecksumError(ProtocolError):
    """A complete candidate frame whose checksum does not match its contents."""


class BadFrameError(ProtocolError):
    """A candidate frame whose structure is invalid (length, terminator, field values)."""


@dataclass(frozen=True)
class ScannerCounters:
    """Snapshot of a scanner's counters (all counts since construction).

    Attributes
    ----------
    frames_ok : int
        Frames returned.
    bad_checksum : int
        Complete candidates rejected for their checksum (never returned).
    bad_frame : int
        Candidates rejected for their structure (header, length, terminator, field values).
    truncated : int
        Incomplete candidates dropped by :meth:`FrameScanner.flush`.
    resyncs : int
        Runs of discarded bytes, i.e. how often the scanner lost sync and searched for the next
        start bytes (garbage before the first frame counts as one).
    discarded_bytes : int
        Bytes that belong to no returned frame (garbage and the first byte of every rejected
        candidate).
    """

    frames_ok: int = 0
    bad_checksum: int = 0
    bad_frame: int = 0
    truncated: int = 0
    resyncs: int = 0
    discarded_bytes: int = 0


class FrameScanner(abc.ABC, Generic[FrameT]):
    """Template for a dialect's incremental parser.

    A dialect sets the class attributes and fills :meth:`_candidate_length` and
    :meth:`_decode_frame` (and may override :meth:`_find_start`); this class owns buffering,
    resynchronisation and counting.

    Attributes
    ----------
    sync : bytes
        Start bytes of every frame (class attribute, non-empty).
    max_frame_bytes : int
        Largest frame the dialect allows, in bytes; bounds the buffer.
    """

    sync: ClassVar[bytes]
    max_frame_bytes: ClassVar[int]

    def __init__(self) -> None:
        self._buffer = bytearray()
        self._in_garbage_run = False
        self._frames_ok = 0
        self._bad_checksum = 0
        self._bad_frame = 0
        self._truncated = 0
        self._resyncs = 0
        self._discarded_bytes = 0

    def _find_start(self, buf: bytearray, pos: int) -> tuple[int, int]:
        """Index of the next candidate start at or after ``pos``, or ``(-1, keep)`` where ``keep``
        is how many bytes at the end of ``buf`` may begin one (a partial ``sync``)."""
        start = buf.find(self.sync, pos)
        if start >= 0:
            return start, 0
        return -1, _sync_prefix_at_end(buf, pos, self.sync)

    @abc.abstractmethod
    def _candidate_length(self, candidate: bytes) -> int | None:
        """Total length of the frame that starts ``candidate``, or None while still unknown.

        ``candidate`` holds the bytes received from the start position, at most
        ``max_frame_bytes``. A dialect may reject a candidate before it is complete, as soon as
        the bytes so far make it invalid; it must then reject every longer ``candidate`` too and
        :meth:`_decode_frame` must raise :class:`BadFrameError` for it, so that the result does
        not depend on chunking.

        Raises
        ------
        BadFrameError
            If the bytes so far cannot begin a valid frame.
        """

    @abc.abstractmethod
    def _decode_frame(self, frame: bytes) -> FrameT:
        """Check and decode one complete candidate frame (start bytes included).

        Raises
        ------
        BadChecksumError
            If the checksum does not match.
        BadFrameError
            If the structure is invalid.
        """

    @property
    def counters(self) -> ScannerCounters:
        """A snapshot of the counters."""
        return ScannerCounters(
            frames_ok=self._frames_ok,
            bad_checksum=self._bad_checksum,
            bad_frame=self._bad_frame,
            truncated=self._truncated,
            resyncs=self._resyncs,
            discarded_bytes=self._discarded_bytes,
        )

    @property
    def buffered_bytes(self) -> int:
        """Bytes held for a frame not yet complete (at most ``max_frame_bytes - 1``)."""
        return len(self._buffer)

    def feed(self, chunk: bytes) -> list[FrameT]:
        """Add received bytes; return the frames they complete, in stream order.

        Parameters
        ----------
        chunk : bytes
            Any number of bytes (empty is allowed), cut anywhere in the stream.
        """
        self._buffer += chunk
        return self._scan(final=False)

    def flush(self) -> list[FrameT]:
        """Treat the input as ended: return the complete frames still buffered, drop the rest.

        Every incomplete candidate is counted in ``truncated``; the buffer is empty afterwards.
        """
        return self._scan(final=True)

    def _discard(self, count: int) -> None:
        if count <= 0:
            return
        if not self._in_garbage_run:
            self._resyncs += 1
            self._in_garbage_run = True
        self._discarded_bytes += count

    def _scan(self, *, final: bool) -> list[FrameT]:
        buf = self._buffer
        frames: list[FrameT] = []
        pos = 0
        while True:
            start, keep = self._find_start(buf, pos)
            if start < 0:
                keep = 0 if final else keep
                self._discard(len(buf) - pos - keep)
                pos = len(buf) - keep
                break
            self._discard(start - pos)
            pos = start
            candidate = bytes(buf[pos : pos + self.max_frame_bytes])
            try:
                length = self._candidate_length(candidate)
                if length is None and len(candidate) == self.max_frame_bytes:
                    raise BadFrameError(f"frame: no end within {self.max_frame_bytes} bytes")
                if length is not None and not 1 <= length <= self.max_frame_bytes:
                    raise BadFrameError(
                        f"frame length: {length} outside 1..{self.max_frame_bytes} bytes"
                    )
                if length is not None and len(candidate) >= length:
                    frames.append(self._decode_frame(candidate[:length]))
                    self._frames_ok += 1
                    self._in_garbage_run = False
                    pos += length
                    continue
                if not final:
                    break
                self._truncated += 1
            except BadChecksumError:
                self._bad_checksum += 1
            except BadFrameError:
                self._bad_frame += 1
            self._discard(1)
            pos += 1
        del buf[:pos]
        return frames


def _sync_prefix_at_end(buf: bytearray, pos: int, sync: bytes) -> int:
    """Length of the longest proper prefix of ``sync`` that ends ``buf[pos:]``."""
    for keep in range(min(len(sync) - 1, len(buf) - pos), 0, -1):
        if buf.endswith(sync[:keep]):
            return keep
    return 0
