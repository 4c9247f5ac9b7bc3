"""Faults on demand on any python-can bus: a wrapper that drops, duplicates, delays, reorders,
corrupts or silences the frames a process sends, from a seed, so that a faulty session can be
run again exactly.

``--faults SPEC`` (on ``tiva-emulator`` and ``tiva-controller``) wraps the process's bus in a
:class:`FaultyBus`. SPEC is a comma-separated list of ``name=value`` terms:

==================  ==========================================================================
``seed=N``          the random stream (default 0)
``drop=P``          each sent frame is lost with probability P
``duplicate=P``     each sent frame is sent twice with probability P
``corrupt=P``       each sent frame has one data bit flipped with probability P (E2E catches it)
``delay=P:S``       each sent frame is held S seconds of wall time with probability P
``reorder=P``       each sent frame is held back and sent after the next one with probability P
``burst=P:N``       with probability P a sent frame starts a burst: it and the next N-1 are lost
``silence=T:D``     nothing is sent from simulation time T for D seconds (s)
``from=T``          no fault before simulation time T (s), so that the boot is clean
``ids=A-B``         only frames with COB-IDs in A..B (hex or decimal) are faulted
==================  ==========================================================================

Simulation time is read from the SIM_CLOCK frames the wrapper sees (sent or received). Every
injected fault is logged (simulation time, COB-ID, what was done) and counted
(:attr:`FaultyBus.injected`). Received frames pass untouched.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import random
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import can

from protocols.errors import TivaHilError
from protocols.frames import SimClock
from protocols.ids import COB_SIM_CLOCK

__all__ = ["FaultSpec", "FaultyBus", "add_fault_arguments", "wrap_faulty"]

#: a reordered frame waits at most this long for the frame it is to follow, s of wall time
_REORDER_HOLD_S = 0.02

logger = logging.getLogger(__name__)


class FaultSpecError(TivaHilError, ValueError):
    """A ``--faults`` term that does not parse (names the term and what it accepts)."""


def _probability(term: str, text: str) -> float:
    try:
        p = float(text)
    except ValueError:
        raise FaultSpecError(f"faults: {term!r}: {text!r} is not a probability") from None
    if not 0.0 <= p <= 1.0:
        raise FaultSpecError(f"faults: {term!r}: probability {p} is outside 0..1")
    return p


def _number(term: str, text: str, what: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise FaultSpecError(f"faults: {term!r}: {text!r} is not a {what}") from None
    if not x >= 0.0:
        raise FaultSpecError(f"faults: {term!r}: {what} {x} must be >= 0")
    return x


@dataclass(frozen=True)
class FaultSpec:
    """The faults of one process (see the module docstring); all off by default."""

    seed: int = 0
    drop: float = 0.0
    duplicate: float = 0.0
    corrupt: float = 0.0
    delay: float = 0.0
    delay_s: float = 0.0
    reorder: float = 0.0
    burst: float = 0.0
    burst_frames: int = 0
    silence_t_s: float | None = None
    silence_s: float = 0.0
    from_t_s: float = 0.0
    ids: tuple[int, int] = (0x000, 0x7FF)

    @classmethod
    def parse(cls, text: str) -> FaultSpec:
        fields: dict[str, Any] = {}
        for term in (t.strip() for t in text.split(",") if t.strip()):
            name, sep, value = term.partition("=")
            if not sep:
                raise FaultSpecError(f"faults: {term!r} is not name=value")
            first, _, second = value.partition(":")
            if name in ("drop", "duplicate", "corrupt", "reorder"):
                fields[name] = _probability(term, value)
            elif name == "seed":
                fields["seed"] = int(_number(term, value, "seed"))
            elif name == "delay":
                fields["delay"] = _probability(term, first)
                fields["delay_s"] = _number(term, second or "0.5", "delay in s")
            elif name == "burst":
                fields["burst"] = _probability(term, first)
                fields["burst_frames"] = max(1, int(_number(term, second or "5", "frame count")))
            elif name == "silence":
                fields["silence_t_s"] = _number(term, first, "time in s")
                fields["silence_s"] = _number(term, second or "10", "duration in s")
            elif name == "from":
                fields["from_t_s"] = _number(term, value, "time in s")
            elif name == "ids":
                lo, _, hi = value.partition("-")
                try:
                    span = (int(lo, 0), int(hi or lo, 0))
                except ValueError:
                    raise FaultSpecError(f"faults: {term!r}: not a COB-ID range A-B") from None
                fields["ids"] = span
            else:
                raise FaultSpecError(
                    f"faults: unknown fault {name!r}, expected one of seed, drop, duplicate, "
                    "corrupt, delay, reorder, burst, silence, from, ids"
                )
        return cls(**fields)

    @property
    def active(self) -> bool:
        return any(
            (self.drop, self.duplicate, self.corrupt, self.delay, self.reorder, self.burst)
        ) or (self.silence_t_s is not None and self.silence_s > 0.0)


class FaultyBus(can.BusABC):  # type: ignore[misc]
    """``bus`` with the faults of ``spec`` on every frame sent through it (see the module
    docstring). Shutting it down shuts ``bus`` down."""

    def __init__(
        self,
        bus: can.BusABC,
        spec: FaultSpec,
        name: str = "bus",
        wall_clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._bus = bus
        self.spec = spec
        self.name = name
        self._rng = random.Random(spec.seed)
        self._wall = wall_clock
        self.sim_t_s = 0.0
        self._burst_left = 0
        self._held: list[tuple[float, can.Message]] = []  # (release wall time, frame)
        self._reordered: tuple[float, can.Message] | None = None
        #: injected faults by kind
        self.injected: Counter[str] = Counter()
        self.channel_info = f"faulty {getattr(bus, 'channel_info', bus)}"
        super().__init__(channel=self.channel_info)

    # ---------------------------------------------------------------- python-can interface

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        self._release()
        msg = self._bus.recv(timeout)
        if msg is not None:
            self._clock(msg)
        return msg, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._clock(msg)
        self._release()
        lo, hi = self.spec.ids
        if self.sim_t_s < self.spec.from_t_s or not lo <= msg.arbitration_id <= hi:
            self._bus.send(msg, timeout)
            return
        for out in self._faulted(msg):
            self._bus.send(out, timeout)

    def shutdown(self) -> None:
        if self.injected:
            logger.warning("%s: faults injected: %s", self.name, dict(self.injected))
        self._bus.shutdown()
        super().shutdown()

    def __getattr__(self, name: str) -> Any:  # e.g. HubBus.sending_together
        return getattr(self._bus, name)

    # ---------------------------------------------------------------- the faults

    def _clock(self, msg: can.Message) -> None:
        if msg.arbitration_id == COB_SIM_CLOCK and len(msg.data) == 8:
            with contextlib.suppress(ValueError):
                self.sim_t_s = SimClock.decode(COB_SIM_CLOCK, msg.data).t_s

    def _log(self, kind: str, msg: can.Message, detail: str = "") -> None:
        self.injected[kind] += 1
        logger.warning(
            "%s: t = %g s: fault %s on 0x%03X%s",
            self.name,
            self.sim_t_s,
            kind,
            msg.arbitration_id,
            f" ({detail})" if detail else "",
        )

    def _silent(self) -> bool:
        start = self.spec.silence_t_s
        return start is not None and start <= self.sim_t_s < start + self.spec.silence_s

    def _faulted(self, msg: can.Message) -> list[can.Message]:
        spec, rng = self.spec, self._rng
        if self._silent():
            self._log("silence", msg)
            return []
        if self._burst_left > 0:
            self._burst_left -= 1
            self._log("burst", msg, f"{self._burst_left} left")
            return []
        if spec.burst and rng.random() < spec.burst:
            self._burst_left = spec.burst_frames - 1
            self._log("burst", msg, f"{spec.burst_frames} frames")
            return []
        if spec.drop and rng.random() < spec.drop:
            self._log("drop", msg)
            return []
        if spec.corrupt and rng.random() < spec.corrupt and msg.dlc:
            data = bytearray(msg.data)
            bit = rng.randrange(8 * len(data))
            data[bit // 8] ^= 1 << (bit % 8)
            self._log("corrupt", msg, f"bit {bit}")
            msg = _copy(msg, bytes(data))
        if spec.delay and rng.random() < spec.delay:
            self._held.append((self._wall() + spec.delay_s, msg))
            self._log("delay", msg, f"{spec.delay_s:g} s")
            return []
        out = [msg]
        if spec.duplicate and rng.random() < spec.duplicate:
            self._log("duplicate", msg)
            out.append(msg)
        if self._reordered is not None:
            out.append(self._reordered[1])
            self._reordered = None
        elif spec.reorder and rng.random() < spec.reorder:
            self._log("reorder", msg)
            self._reordered = (self._wall() + _REORDER_HOLD_S, msg)
            return out[1:]
        return out

    def _release(self) -> None:
        if self._reordered is not None and self._reordered[0] <= self._wall():
            # nothing followed it soon: a reordered frame is late, not lost
            self._bus.send(self._reordered[1])
            self._reordered = None
        if not self._held:
            return
        now = self._wall()
        due = [m for t, m in self._held if t <= now]
        self._held = [(t, m) for t, m in self._held if t > now]
        for msg in due:
            self._bus.send(msg)


def _copy(msg: can.Message, data: bytes) -> can.Message:
    return can.Message(
        arbitration_id=msg.arbitration_id,
        is_extended_id=msg.is_extended_id,
        data=data,
        is_fd=msg.is_fd,
        timestamp=msg.timestamp,
    )


def add_fault_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--faults",
        type=_spec_arg,
        default=None,
        metavar="SPEC",
        help="inject faults into the frames this process sends, e.g. "
        "'seed=3,drop=0.05,corrupt=0.01,from=30' (see bridge.faults)",
    )


def _spec_arg(text: str) -> FaultSpec:
    try:
        return FaultSpec.parse(text)
    except FaultSpecError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def wrap_faulty(bus: can.BusABC, spec: FaultSpec | None, name: str) -> can.BusABC:
    """``bus``, wrapped in a :class:`FaultyBus` when ``spec`` injects anything."""
    if spec is None or not spec.active:
        return bus
    logger.warning("%s: fault injection on: %s", name, spec)
    return FaultyBus(bus, spec, name)
