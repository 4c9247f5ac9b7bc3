"""The session verdict (tiva_hil.verdict) from hand-made session folders."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from protocols.session import ControllerExit, EmulatorExit
from tiva_hil.verdict import Outcome, session_verdict

EVENTS_HEADER = "t_s,kind,node_id,message\n"


def _folder(
    tmp_path: Path,
    last_tick_s: float | None = 600.0,
    events: str = "",
    controller: dict[str, object] | None = None,
    emulator: dict[str, object] | None = None,
) -> Path:
    (tmp_path / "controller").mkdir(parents=True)
    (tmp_path / "emulator").mkdir()
    (tmp_path / "controller" / "controller_events.csv").write_text(EVENTS_HEADER + events)
    (tmp_path / "controller" / "controller.json").write_text(
        json.dumps({"exit_code": 0, "reason": "SIM_CLOCK finished", **(controller or {})})
    )
    (tmp_path / "emulator" / "emulator_summary.json").write_text(
        json.dumps({"exit_reason": "FINISHED", "last_tick_s": last_tick_s, **(emulator or {})})
    )
    return tmp_path


OK = {"controller": 0, "emulator": 0}


def test_a_full_session_without_events_is_completed(tmp_path: Path) -> None:
    verdict = session_verdict(_folder(tmp_path, events="0.0,boot,0x01,first rates\n"), 600.0, OK)
    assert verdict.outcome is Outcome.COMPLETED and verdict.complete
    assert verdict.outcome.exit_code == 0
    assert verdict.safety_events == ()


def test_a_pump_alarm_is_a_safety_event_named_in_the_cause(tmp_path: Path) -> None:
    events = (
        '12.0,pump-alarm,0x22,"state ALARM, alarms <PumpAlarm.E2E_FAULT: 32>"\n'
        "40.0,safety-rate-mismatch,0x21,reported 1200000 uL/h > commanded 0 uL/h\n"
        "41.0,bis-hold,0x01,stale BIS\n"
    )
    verdict = session_verdict(_folder(tmp_path, events=events), 600.0, OK)
    assert verdict.outcome is Outcome.SAFETY_EVENT and verdict.outcome.exit_code == 3
    assert verdict.cause.startswith("t = 12.0 s, 0x22: pump-alarm: state ALARM")
    assert verdict.cause.endswith("(and 1 more)")
    assert [e["kind"] for e in verdict.safety_events] == ["pump-alarm", "safety-rate-mismatch"]


def test_a_session_cut_short_is_neither_completed_nor_complete(tmp_path: Path) -> None:
    verdict = session_verdict(_folder(tmp_path, last_tick_s=150.0), 600.0, OK)
    assert verdict.outcome is Outcome.ERROR
    assert not verdict.complete
    assert verdict.cause == "the session ended at t = 150 s of 600 s"


@pytest.mark.parametrize(
    ("codes", "controller", "emulator", "cause"),
    [
        ({"controller": -9, "emulator": 3}, {}, {}, "the controller was killed by SIGKILL"),
        (
            {"controller": int(ControllerExit.PEER_LOST), "emulator": 0},
            {"reason": "heartbeat lost: 0x21, 0x22, 0x30 silent for 3 s"},
            {},
            "controller: heartbeat lost: 0x21, 0x22, 0x30 silent for 3 s",
        ),
        (
            {"controller": 0, "emulator": int(EmulatorExit.CONTROLLER_LOST)},
            {},
            {"reason": "controller heartbeat lost"},
            "emulator: controller heartbeat lost",
        ),
    ],
)
def test_a_lost_peer_is_named(
    tmp_path: Path,
    codes: dict[str, int | None],
    controller: dict[str, object],
    emulator: dict[str, object],
    cause: str,
) -> None:
    folder = _folder(tmp_path, 100.0, controller=controller, emulator=emulator)
    verdict = session_verdict(folder, 600.0, codes)
    assert verdict.outcome is Outcome.PEER_LOST and verdict.outcome.exit_code == 4
    assert verdict.cause == cause
    assert not verdict.complete


def test_interrupted_and_error_take_precedence(tmp_path: Path) -> None:
    folder = _folder(tmp_path, 30.0)
    assert session_verdict(folder, 600.0, OK, interrupted=True).outcome is Outcome.INTERRUPTED
    error = session_verdict(folder, 600.0, {"controller": None}, error="the bus did not open")
    assert (error.outcome, error.cause) == (Outcome.ERROR, "the bus did not open")


def test_a_child_that_failed_gives_its_reason(tmp_path: Path) -> None:
    folder = _folder(tmp_path, 0.0, controller={"reason": "refused to start: node 0x21 ..."})
    verdict = session_verdict(folder, 600.0, {"controller": 3, "emulator": 0})
    assert verdict.outcome is Outcome.ERROR
    assert verdict.cause == "controller exited with code 3: refused to start: node 0x21 ..."


def test_an_empty_folder_is_an_error_not_a_crash(tmp_path: Path) -> None:
    verdict = session_verdict(tmp_path, 600.0, {"controller": 0, "emulator": 0})
    assert verdict.outcome is Outcome.ERROR and verdict.simulated_s is None
    assert verdict.as_json()["complete"] is False


REFUSED = {
    "security": {
        "profile": "secure",
        "refused": 3,
        "refused_by_reason": {"bad-mac": 1, "not-secured": 2},
        "first_refusal": {"t_s": 31.0, "cob_id": "0x221", "reason": "not-secured"},
    }
}


def test_refused_frames_are_a_security_event_naming_each_process(tmp_path: Path) -> None:
    controller = {
        "security": {**REFUSED["security"], "refused": 1, "refused_by_reason": {"bad-mac": 1}}
    }
    verdict = session_verdict(_folder(tmp_path, controller=controller, emulator=REFUSED), 600.0, OK)
    assert verdict.outcome is Outcome.SECURITY_EVENT and verdict.outcome.exit_code == 5
    assert verdict.complete
    assert verdict.cause == (
        "4 frames refused by the secure profile: emulator 3 (1 bad-mac, 2 not-secured); "
        "controller 1 (1 bad-mac); the first at t = 31.0 s on 0x221: not-secured"
    )
    assert verdict.as_json()["refused_frames"] == {"emulator": 3, "controller": 1}


def test_a_safety_event_comes_first_and_other_outcomes_name_the_refusals(tmp_path: Path) -> None:
    events = "40.0,safety-rate-mismatch,0x21,reported 1200000 uL/h > commanded 0 uL/h\n"
    first = session_verdict(_folder(tmp_path / "a", events=events, emulator=REFUSED), 600.0, OK)
    assert first.outcome is Outcome.SAFETY_EVENT
    assert "3 frames refused by the secure profile: emulator 3" in first.cause
    lost = session_verdict(
        _folder(tmp_path / "b", emulator=REFUSED), 600.0, {"controller": -9, "emulator": 3}
    )
    assert lost.outcome is Outcome.PEER_LOST
    assert lost.cause.startswith("the controller was killed by SIGKILL; 3 frames refused")


def test_a_classic_session_has_no_refusals(tmp_path: Path) -> None:
    classic = {"security": {"profile": "classic"}}
    verdict = session_verdict(_folder(tmp_path, emulator=classic), 600.0, OK)
    assert verdict.outcome is Outcome.COMPLETED and verdict.refused_frames == {}
