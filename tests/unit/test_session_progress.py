"""The progress bar of ``tiva-hil run``: simulated time and BIS read from the session's frames."""

from __future__ import annotations

import io
from pathlib import Path

import can

from protocols.frames import BisProc1, ClockMode, ClockState, SimClock
from protocols.ids import COB_BIS_PROC1, COB_SIM_CLOCK
from tiva_hil.session import SessionConfig, SessionProgress


def _msg(cob_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=cob_id, data=data, is_extended_id=False)


def _clock(t_ms: int, counter: int) -> can.Message:
    frame = SimClock(t_ms, ClockMode.LOCKSTEP, ClockState.RUNNING, counter=counter)
    return _msg(COB_SIM_CLOCK, frame.encode())


def test_the_bar_follows_sim_clock_and_shows_the_monitors_bis(tmp_path: Path) -> None:
    out = io.StringIO()
    config = SessionConfig(out=tmp_path, controller="mmpc", minutes=10)
    with SessionProgress(config, file=out, disable=False) as bar:
        bar.on_message_received(_clock(125_000, 1))
        bis = BisProc1.from_physical(48.3, 90.0, 0.0, counter=1)
        bar.on_message_received(_msg(COB_BIS_PROC1, bis.encode()))
        bar.on_message_received(_clock(60_000, 2))  # never backwards
        bar.on_message_received(_msg(COB_SIM_CLOCK, bytes(8)))  # does not decode: skipped
        bar.on_message_received(_msg(0x7FF, b""))  # not ours: ignored
    last = out.getvalue().rstrip("\n").split("\r")[-1]
    assert last.startswith("mmpc session:  21%")
    assert "125/600 s simulated" in last
    assert last.endswith("BIS 48.3]")


def test_an_invalid_bis_shows_as_dashes(tmp_path: Path) -> None:
    out = io.StringIO()
    with SessionProgress(SessionConfig(out=tmp_path), file=out, disable=False) as bar:
        invalid = BisProc1.from_physical(None, 10.0, 0.0, counter=1)
        bar.on_message_received(_msg(COB_BIS_PROC1, invalid.encode()))
    assert out.getvalue().rstrip("\n").split("\r")[-1].endswith("BIS --]")


def test_the_bar_stays_off_the_logs(tmp_path: Path) -> None:
    out = io.StringIO()  # not a terminal: nothing is written
    with SessionProgress(SessionConfig(out=tmp_path), file=out) as bar:
        bar.on_message_received(_clock(1_000, 1))
    assert out.getvalue() == ""
