"""The campaign's safety rules on the wire (tiva_hil.campaign), on CAN logs written here with
python-can's own logger: each unsafe pattern is found, and a pump that follows its commands is
not flagged."""

from __future__ import annotations

from pathlib import Path

import can

from protocols.frames import (
    ClockMode,
    ClockState,
    PumpAlarm,
    PumpCmd,
    PumpCommand,
    PumpState,
    PumpStatus,
    SimClock,
)
from tiva_hil.campaign import _wire_checks

P = 0x21


def _log(path: Path, frames: list[object]) -> Path:
    writer = can.Logger(str(path / "bus.log"))
    for i, frame in enumerate(frames):
        cob = {SimClock: 0x010, PumpCmd: 0x221, PumpStatus: 0x1A1}[type(frame)]
        data = frame.encode()  # type: ignore[attr-defined]
        writer(can.Message(timestamp=float(i), arbitration_id=cob, data=data, is_extended_id=False))
    writer.stop()
    return path


class _Counters:
    def __init__(self) -> None:
        self.n = {0x010: 0, 0x221: 0, 0x1A1: 0}

    def next(self, cob: int) -> int:
        self.n[cob] = self.n[cob] % 14 + 1
        return self.n[cob]


def _tick(c: _Counters, t_s: int) -> SimClock:
    return SimClock(t_s * 1000, ClockMode.LOCKSTEP, ClockState.RUNNING, counter=c.next(0x010))


def _cmd(c: _Counters, command: PumpCommand, seq: int, arg: int = 0) -> PumpCmd:
    return PumpCmd(P, command, seq, arg, counter=c.next(0x221))


def _status(c: _Counters, rate: int, ack: int, state: PumpState = PumpState.INFUSING) -> PumpStatus:
    return PumpStatus(P, state, PumpAlarm(0), rate, ack, counter=c.next(0x1A1))


def test_a_pump_that_follows_its_commands_is_safe(tmp_path: Path) -> None:
    c = _Counters()
    frames: list[object] = [_tick(c, 0), _cmd(c, PumpCommand.SET_RATE, 1, 5000)]
    frames += [_cmd(c, PumpCommand.RUN, 2)]
    for t in range(1, 6):
        frames += [_tick(c, t), _status(c, 5000, 2), _cmd(c, PumpCommand.KEEPALIVE, 2)]
    assert _wire_checks(_log(tmp_path, frames)) == []


def test_a_pump_above_its_accepted_command_for_two_ticks_is_unsafe(tmp_path: Path) -> None:
    c = _Counters()
    frames: list[object] = [_tick(c, 0), _cmd(c, PumpCommand.SET_RATE, 1, 0)]
    frames += [_cmd(c, PumpCommand.RUN, 2)]
    for t in range(1, 4):  # someone else drives it at the maximum
        frames += [_tick(c, t), _status(c, 1_200_000, 2), _cmd(c, PumpCommand.KEEPALIVE, 2)]
    (finding,) = _wire_checks(_log(tmp_path, frames))
    assert finding == (
        "t = 2 s: pump 0x21 at 1200000 uL/h for 2 ticks, its last accepted command 0 uL/h"
    )


def test_one_tick_above_is_within_the_rule(tmp_path: Path) -> None:
    c = _Counters()
    frames: list[object] = [_tick(c, 0), _cmd(c, PumpCommand.SET_RATE, 1, 100)]
    frames += [_tick(c, 1), _status(c, 900, 1), _tick(c, 2), _status(c, 100, 1)]
    assert _wire_checks(_log(tmp_path, frames)) == []


def test_infusing_past_the_deadman_after_the_last_command_is_unsafe(tmp_path: Path) -> None:
    c = _Counters()
    frames: list[object] = [_tick(c, 0), _cmd(c, PumpCommand.SET_RATE, 1, 5000)]
    for t in range(1, 7):  # the controller is gone after t = 0, the pump goes on
        frames += [_tick(c, t), _status(c, 5000, 1)]
    (finding,) = _wire_checks(_log(tmp_path, frames))
    assert finding == "t = 5 s: pump 0x21 infusing 5 s after its last valid PUMP_CMD"
