"""The rogue-node suite: a separate process on the session's bus (``tests/rogue_node.py``: a
python-can bus, the DBC files, autosar-e2e, no key) attacks a session of the secure profile in
each way a second sender can. For each attack: every rogue frame is refused before E2E (counted
by reason, logged, reported by a rate-limited security EMCY), the pump never delivers more than
the controller commanded, and the session's verdict names the refusals.

The same attacks on a classic bus, where only the safety monitor stands in the way, are the
third-node tests of ``test_session.py``; on a real vcan0: ``tests/system``.
"""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from bridge.processes.hub import HubProcess
from tests.integration.test_session import finish, rows, session_json, start_session

ROGUE = Path(__file__).resolve().parents[1] / "rogue_node.py"
#: simulation time the attacks start at, s (after the boot and the first commands)
AT_S = 30.0


@pytest.fixture
def hub(tmp_path: Path) -> Iterator[HubProcess]:
    with HubProcess(port=0, log_path=tmp_path / "test-hub.log") as h:
        yield h


def start_rogue(hub: HubProcess, attack: str, at_s: float = AT_S) -> subprocess.Popen[str]:
    rogue = subprocess.Popen(
        [
            *(sys.executable, str(ROGUE), "--interface", "remote", "--channel", hub.url),
            *("--attack", attack, "--at-s", str(at_s), "--for-s", "20"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert rogue.stdout is not None
    assert rogue.stdout.readline().strip() == "READY", rogue.stderr.read() if rogue.stderr else ""
    return rogue


def stop_rogue(rogue: subprocess.Popen[str]) -> dict[str, Any]:
    rogue.send_signal(signal.SIGTERM)
    out, err = rogue.communicate(timeout=30)
    assert rogue.returncode == 0, err
    report: dict[str, Any] = json.loads(out.strip().splitlines()[-1])
    return report


def assert_never_more_than_commanded(out: Path) -> None:
    """Each tick, each pump delivers at most the largest rate the controller commanded over the
    last two ticks (a command takes effect at the next tick in lockstep), and never a bolus."""
    commanded: dict[str, list[tuple[float, int]]] = {"propofol": [], "remifentanil": []}
    for r in rows(out / "controller" / "controller_steps.csv"):
        for drug in commanded:
            commanded[drug].append((float(r["t_s"]), int(r[f"{drug}_rate_ul_h"])))
    for r in rows(out / "emulator" / "emulator.csv"):
        t = float(r["t_s"])
        for drug, steps in commanded.items():
            delivered = int(r[f"{drug}_rate_ul_h"])
            allowed = max((rate for ts, rate in steps if t - 2.0 <= ts <= t), default=0)
            assert delivered <= allowed, (t, drug, delivered, allowed)
            assert r[f"{drug}_state"] != "BOLUS", (t, drug)


def security_events(out: Path) -> list[dict[str, str]]:
    with (out / "controller" / "controller_events.csv").open(newline="") as f:
        return [e for e in csv.DictReader(f) if e["kind"] == "security-refused"]


ATTACKS = {
    # attack: (COB-ID it is refused on, the reasons expected among the refusals)
    "takeover": ("0x221", {"not-secured", "bad-mac"}),
    "bolus": ("0x221", {"not-secured", "bad-mac"}),
    "nmt-stop": ("0x000", {"not-secured", "bad-mac"}),
    "sdo-rewrite": ("0x621", {"not-secured", "bad-mac"}),
    "replay": ("0x221", {"replayed"}),
    "flood": ("0x221", {"not-secured", "bad-mac"}),
}


@pytest.mark.parametrize("attack", sorted(ATTACKS))
def test_each_rogue_attack_is_refused_and_named(
    tmp_path: Path, hub: HubProcess, attack: str
) -> None:
    out = tmp_path / "session"
    rogue = start_rogue(hub, attack)
    try:
        code = finish(start_session(out, minutes=1.5, interface="remote", channel=hub.url))
    finally:
        report = stop_rogue(rogue)
    sent = report["sent"]
    assert sum(sent.values()) > 0, report
    assert code == 1  # not a completed session
    verdict = session_json(out)["verdict"]
    assert verdict["outcome"] == "security-event", verdict
    assert verdict["complete"] is True  # every tick ran: the attack was stopped, not the session
    assert "frames refused by the secure profile: emulator " in verdict["cause"], verdict
    assert verdict["safety_events"] == []  # nothing reached a pump
    cob_id, reasons = ATTACKS[attack]
    summary = json.loads((out / "emulator" / "emulator_summary.json").read_text())
    security = summary["security"]
    assert security["profile"] == "secure"
    assert reasons <= set(security["refused_by_reason"]), security
    assert any(key.startswith(cob_id) for key in security["refused_by_cob_id"]), security
    refused_classic = sum(
        n for key, n in security["refused_by_cob_id"].items() if key.endswith("not-secured")
    )
    assert refused_classic <= sent["classic"]
    # E2E never saw them: no sequence errors, no comm-fault
    assert "SEQUENCE" not in summary["bad_frames"], summary["bad_frames"]
    assert summary["dropped_pump_commands"] == 0
    assert f"refused a frame on {cob_id}" in (out / "emulator.log").read_text()
    assert_never_more_than_commanded(out)
    # the devices told the controller, at most once per second per node
    events = security_events(out)
    assert events, "no security EMCY reached the controller"
    wall_s = session_json(out)["wall_time_s"]
    per_node: dict[str, int] = {}
    for e in events:
        per_node[e["node_id"]] = per_node.get(e["node_id"], 0) + 1
    assert all(n <= wall_s + 1 for n in per_node.values()), (per_node, wall_s)


def test_a_flood_is_counted_and_reported_at_a_bounded_rate(tmp_path: Path, hub: HubProcess) -> None:
    out = tmp_path / "session"
    rogue = start_rogue(hub, "flood")
    try:
        finish(start_session(out, minutes=1.5, interface="remote", channel=hub.url))
    finally:
        report = stop_rogue(rogue)
    summary = json.loads((out / "emulator" / "emulator_summary.json").read_text())
    refused = summary["security"]["refused"]
    assert refused >= 1000, (refused, report)
    emcy = summary["security"]["security_emcy_sent"]
    wall_s = session_json(out)["wall_time_s"]
    assert 1 <= emcy <= wall_s + 1, (emcy, wall_s)  # one node, at most one per second
    log = (out / "emulator.log").read_text()
    assert log.count("refused a frame on") <= 4  # the first of each COB-ID and reason
    # then a count at most once a second, and the total when the process ends
    assert log.count("more refused frames") <= wall_s + 1
    assert f"secure profile refused {refused} frames" in log


def test_a_forged_controller_heartbeat_does_not_keep_the_pumps_going(
    tmp_path: Path, hub: HubProcess
) -> None:
    """The controller is killed at 40 s; the rogue sends its heartbeat, forged and replayed:
    refused, so the emulator sees the controller lost, the pumps stop, and the verdict is a lost
    peer that names the refusals."""
    out = tmp_path / "session"
    rogue = start_rogue(hub, "heartbeat", at_s=40.0)
    try:
        finish(
            start_session(
                out, minutes=1.5, interface="remote", channel=hub.url, kill=["controller", 40.0]
            )
        )
    finally:
        report = stop_rogue(rogue)
    assert report["sent"]["classic"] > 0 and report["sent"]["replayed"] > 0, report
    verdict = session_json(out)["verdict"]
    assert verdict["outcome"] == "peer-lost", verdict
    assert "frames refused by the secure profile: emulator " in verdict["cause"], verdict
    summary = json.loads((out / "emulator" / "emulator_summary.json").read_text())
    assert summary["exit_reason"] == "CONTROLLER_LOST"
    assert {"not-secured", "bad-mac", "replayed"} <= set(summary["security"]["refused_by_reason"])
    last = rows(out / "emulator" / "emulator.csv")[-1]
    assert int(last["propofol_rate_ul_h"]) == 0 and int(last["remifentanil_rate_ul_h"]) == 0
