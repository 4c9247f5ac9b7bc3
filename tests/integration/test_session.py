"""Two-process sessions end to end: the hub, ``tiva-emulator`` and ``tiva-controller`` as real
child processes of a session (``tiva-hil run`` or :func:`tiva_hil.session.run_session` in a
child Python), checked through the session folder they leave.

Independent checks: the CAN log is decoded by cantools with our DBC and by python-can's log
reader; what the controller says it commanded is compared with what the emulator's pumps say
they run; the TT metric is recomputed from the emulator's record.
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import pytest

from bridge.bus import open_bus
from bridge.processes.hub import HubProcess
from controllers.registry import make_controller
from patient_emulator.models.spec import DEFAULT_COVARIATES, nominal_spec
from protocols.descriptions import load_dbc
from protocols.frames import Emcy, Nmt, NmtCommand, PumpCmd, SimClock
from protocols.session import ControllerExit
from tiva_hil.closed_loop import LoopSettings, run_closed_loop

#: liveness bound for one session (not a speed requirement)
SESSION_TIMEOUT_S = 120.0
#: ``tiva-hil run`` (the installed console script's entry point, without reinstalling)
RUN = (sys.executable, "-m", "tiva_hil.cli", "run")

RUNNER = r"""
import json, sys
from pathlib import Path
from tiva_hil.session import SessionConfig, run_session

cfg = json.loads(sys.argv[1])
cfg["out"] = Path(cfg["out"])
for key in ("controller_args", "emulator_args"):
    cfg[key] = tuple(cfg.get(key, ()))
result = run_session(SessionConfig(**cfg), ["test_session", *sys.argv[1:]])
sys.exit(0 if result.ok else 1)
"""


def start_session(out: Path, **config: Any) -> subprocess.Popen[str]:
    """run_session(SessionConfig(out, **config)) in a child Python (it owns its signals)."""
    return subprocess.Popen(
        [sys.executable, "-c", RUNNER, json.dumps({"out": str(out), **config})],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def finish(process: subprocess.Popen[str]) -> int:
    try:
        output, _ = process.communicate(timeout=SESSION_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        process.kill()
        output, _ = process.communicate()
        pytest.fail(f"the session did not end within {SESSION_TIMEOUT_S} s:\n{output}")
    return process.returncode


def rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def session_json(out: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads((out / "session.json").read_text())
    return data


def bus_messages(out: Path) -> list[can.Message]:
    """Every frame of bus.log, read by python-can's candump log reader."""
    return list(can.LogReader(str(out / "bus.log")))


def emcy_codes(messages: list[can.Message], node_id: int) -> list[int]:
    return [
        Emcy.decode(m.arbitration_id, m.data).error_code
        for m in messages
        if m.arbitration_id == 0x080 + node_id
    ]


def assert_complete_folder(out: Path, killed: str | None = None) -> None:
    """The files every session leaves, readable: JSON parses, CSVs have their header, the log
    has only whole frames. A SIGKILLed child (``killed``) leaves no summary of its own."""
    names = ["session.json", "metrics.json"]
    if killed != "controller":
        names.append("controller/controller.json")
    if killed != "emulator":
        names.append("emulator/emulator_summary.json")
    for name in names:
        json.loads((out / name).read_text())
    steps = rows(out / "controller" / "controller_steps.csv")
    if killed != "controller":
        summary = json.loads((out / "controller" / "controller.json").read_text())
        assert len(steps) == summary["ticks"]
    rows(out / "controller" / "controller_events.csv")
    rows(out / "emulator" / "emulator.csv")
    assert bus_messages(out)
    assert (out / "bus.log").read_text().endswith("\n")


def wait_for_rows(out: Path, n: int, process: subprocess.Popen[str]) -> dict[str, int]:
    """The session's pids once the controller has recorded ``n`` ticks."""
    steps = out / "controller" / "controller_steps.csv"
    deadline = time.monotonic() + SESSION_TIMEOUT_S
    while time.monotonic() < deadline:
        assert process.poll() is None, "the session ended early"
        if (out / "processes.json").exists() and steps.exists() and len(rows(steps)) >= n:
            pids: dict[str, int] = json.loads((out / "processes.json").read_text())
            return pids
        time.sleep(0.05)
    pytest.fail(f"fewer than {n} ticks within {SESSION_TIMEOUT_S} s")


def assert_identical_to_the_in_process_loop(out: Path, controller: str, duration_s: float) -> None:
    """The session's records equal tiva_hil.closed_loop's for the same patient and controller,
    bit for bit: commanded uL/h rates (controller side), patient BIS and delivered rates
    (emulator side)."""
    spec = nominal_spec(DEFAULT_COVARIATES)
    loop = run_closed_loop(
        spec, make_controller(controller, spec), LoopSettings(duration_s=duration_s)
    )  # type: ignore[arg-type]
    steps = rows(out / "controller" / "controller_steps.csv")
    emulator = rows(out / "emulator" / "emulator.csv")
    assert len(loop.ticks) == len(steps) == len(emulator)
    for tick, step, emu in zip(loop.ticks, steps, emulator, strict=True):
        assert tick.t_s == float(step["t_s"]) == float(emu["t_s"])
        assert tick.commanded_propofol_ul_h == int(step["propofol_rate_ul_h"]), tick.t_s
        assert tick.commanded_remifentanil_ul_h == int(step["remifentanil_rate_ul_h"]), tick.t_s
        assert tick.commanded_propofol_mg_s == float(step["propofol_mg_s"]), tick.t_s
        assert tick.bis_true == float(emu["bis_true"]), tick.t_s
        assert tick.delivered_propofol_mg_s == float(emu["delivered_propofol_mg_s"]), tick.t_s


# ----------------------------------------------------------------------------------------------


def test_pid_lockstep_session_through_tiva_hil_run(tmp_path: Path) -> None:
    out = tmp_path / "session"
    result = subprocess.run(
        [*RUN, "--controller", "pid", "--minutes", "2", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=SESSION_TIMEOUT_S,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert_complete_folder(out)
    session = session_json(out)
    assert session["ok"] and session["bus"]["hub_started"]
    assert "session.png" in session["files"]  # the figure, drawn before session.json
    assert (out / "session.png").read_bytes().startswith(b"\x89PNG\r\n\x1a\n")
    assert session["command_line"][-4:] == ["--minutes", "2", "--out", str(out)]
    assert session["versions"]["python-can"] and session["versions"]["canopen"]
    assert session["children"]["controller"]["exit_code"] == 0
    assert session["children"]["emulator"]["exit_code"] == 0

    steps = rows(out / "controller" / "controller_steps.csv")
    emulator = {r["t_s"]: r for r in rows(out / "emulator" / "emulator.csv")}
    assert [float(r["t_s"]) for r in steps] == [float(t) for t in range(121)]
    for r in steps:
        e = emulator[r["t_s"]]
        # the rates the controller commanded at t are the rates the pumps run from t on
        assert int(e["propofol_rate_ul_h"]) == int(r["propofol_rate_ul_h"]), r["t_s"]
        assert int(e["remifentanil_rate_ul_h"]) == int(r["remifentanil_rate_ul_h"]), r["t_s"]
        # the BIS the controller received at t is the monitor's reading of t
        assert float(e["bis_measured"]) == float(r["bis"]), r["t_s"]
    assert max(int(r["propofol_rate_ul_h"]) for r in steps) > 0  # it did dose

    # the CAN log: cantools with our DBC decodes every process frame in it
    db = load_dbc()
    messages = bus_messages(out)
    known = {m.frame_id for m in db.messages}
    decoded = [
        (m.arbitration_id, db.decode_message(m.arbitration_id, m.data))
        for m in messages
        if m.arbitration_id in known
    ]
    clocks = [d for cob, d in decoded if cob == 0x010]
    assert [c["t_ms"] for c in clocks] == [1000 * t for t in range(121)] + [120_000]
    assert str(clocks[-1]["state"]) == "FINISHED"
    acks = [d["t_ms"] for cob, d in decoded if cob == 0x011]
    assert acks == [1000 * t for t in range(121)]
    set_rates = [d["rate_ul_h"] for cob, d in decoded if cob == 0x221 and "rate_ul_h" in d]
    commanded = [int(r["propofol_rate_ul_h"]) for r in steps]
    changes = [commanded[0]] + [b for a, b in itertools.pairwise(commanded) if b != a]
    assert set_rates == changes

    assert_identical_to_the_in_process_loop(out, "pid", 120.0)

    # the controller's rerun recording, checked by rerun itself
    rerun = Path(sys.executable).with_name("rerun")
    verify = subprocess.run(
        [str(rerun), "rrd", "verify", str(out / "controller.rrd")],
        capture_output=True,
        text=True,
        timeout=SESSION_TIMEOUT_S,
    )
    assert verify.returncode == 0, verify.stderr

    # TT recomputed from the emulator's record: the first controller instant with BIS < 55
    # (paper.md), stamped k ts_s (the k-th BIS, at (k + 1) ts_s), in min
    metrics = json.loads((out / "metrics.json").read_text())
    first = next(t for t in range(1, 121) if float(emulator[f"{t}.0"]["bis_true"]) < 55.0)
    assert metrics["induction"]["tt_min"] == pytest.approx((first - 1) / 60.0)
    assert metrics["n_samples"] == 120


@pytest.mark.parametrize("controller", ["nmpc", "mmpc"])
def test_mpc_lockstep_session_is_bit_identical_to_the_in_process_loop(
    tmp_path: Path, controller: str
) -> None:
    out = tmp_path / "session"
    assert finish(start_session(out, controller=controller, minutes=1.0)) == 0
    assert_complete_folder(out)
    steps = rows(out / "controller" / "controller_steps.csv")
    assert [r["t_s"] for r in steps if r["controller_ran"] == "True"] == [
        f"{t}.0" for t in range(2, 61, 2)
    ]
    assert_identical_to_the_in_process_loop(out, controller, 60.0)


def test_controller_refuses_a_concentration_mismatch(tmp_path: Path) -> None:
    out = tmp_path / "session"
    # the controller is told 10 mg/mL; the emulator's propofol pump holds its default 20 mg/mL
    process = start_session(
        out,
        minutes=1.0,
        propofol_ug_ml=10_000,
        emulator_args=["--ack-timeout-s", "0.5"],
        grace_s=5.0,
    )
    assert finish(process) == 1
    assert_complete_folder(out)
    summary = json.loads((out / "controller" / "controller.json").read_text())
    assert summary["exit_code"] == ControllerExit.REFUSED
    assert (
        "node 0x21, object 0x2001 (concentration in ug/mL): expected 10000, read 20000"
        in summary["reason"]
    )
    assert "node 0x22" not in summary["reason"]  # the remifentanil pump matches
    assert "expected 10000, read 20000" in (out / "controller.log").read_text()
    messages = bus_messages(out)
    # NMT stop to all nodes, and never a PUMP_CMD
    nmt = [Nmt.decode(m.arbitration_id, m.data) for m in messages if m.arbitration_id == 0]
    assert Nmt(NmtCommand.STOP, 0) in nmt
    assert not [m for m in messages if m.arbitration_id in (0x221, 0x222)]
    infused = [float(r["propofol_infused_ul"]) for r in rows(out / "emulator" / "emulator.csv")]
    assert max(infused) == 0.0


@pytest.fixture
def hub(tmp_path: Path) -> Iterator[HubProcess]:
    with HubProcess(port=0, log_path=tmp_path / "test-hub.log") as h:
        yield h


def test_a_muted_monitor_holds_the_rates_with_emcy_ff10(tmp_path: Path, hub: HubProcess) -> None:
    out = tmp_path / "session"
    mute_at_ms = 40_000
    stop = threading.Event()
    muted: list[int] = []

    def mute_the_monitor() -> None:
        """A third node: NMT Stop to the monitor once the clock passes 40 s (it then sends only
        its heartbeat: no BIS_PROC frames)."""
        with open_bus("remote", hub.url) as bus:
            while not stop.is_set():
                msg = bus.recv(0.1)
                if msg is None or msg.arbitration_id != 0x010:
                    continue
                clock = SimClock.decode(0x010, msg.data)
                if clock.t_ms >= mute_at_ms and not muted:
                    bus.send(
                        can.Message(
                            arbitration_id=0x000,
                            data=Nmt(NmtCommand.STOP, 0x30).encode(),
                            is_extended_id=False,
                        )
                    )
                    muted.append(clock.t_ms)

    thread = threading.Thread(target=mute_the_monitor, daemon=True)
    thread.start()
    try:
        process = start_session(
            out, minutes=1.5, interface="remote", channel=hub.url, can_profile="classic"
        )
        assert finish(process) == 0
    finally:
        stop.set()
        thread.join()
    assert muted
    assert_complete_folder(out)
    steps = rows(out / "controller" / "controller_steps.csv")
    usable = [r["bis_usable"] == "True" for r in steps]
    first_hold = usable.index(False)
    assert all(usable[:first_hold]) and not any(usable[first_hold:])
    assert float(steps[first_hold]["t_s"]) * 1000 > mute_at_ms
    assert float(steps[first_hold]["bis_age_s"]) > 2.0
    assert float(steps[first_hold - 1]["bis_age_s"]) <= 2.0
    # never an increase while holding
    for prev, row in zip(steps[first_hold - 1 :], steps[first_hold:], strict=False):
        for pump in ("propofol", "remifentanil"):
            assert int(row[f"{pump}_rate_ul_h"]) <= int(prev[f"{pump}_rate_ul_h"]), row["t_s"]
    # EMCY 0xFF10 from the controller, once for the one episode
    assert emcy_codes(bus_messages(out), 0x01) == [0xFF10]
    events = rows(out / "controller" / "controller_events.csv")
    holds = [e for e in events if e["kind"] == "bis-hold"]
    assert len(holds) == 1 and "BIS stale" in holds[0]["message"]
    emulator = rows(out / "emulator" / "emulator.csv")
    assert emulator[-1]["monitor_nmt"] == "STOPPED"


def test_killing_the_emulator_is_detected_by_the_controller(tmp_path: Path) -> None:
    out = tmp_path / "session"
    process = start_session(out, minutes=60.0, grace_s=10.0)
    pids = wait_for_rows(out, 30, process)
    os.kill(pids["emulator"], signal.SIGKILL)
    assert finish(process) == 1
    assert_complete_folder(out, killed="emulator")
    summary = json.loads((out / "controller" / "controller.json").read_text())
    assert summary["exit_code"] == ControllerExit.PEER_LOST
    assert summary["reason"].startswith("heartbeat lost: 0x21, 0x22, 0x30 silent for 3 s")
    children = session_json(out)["children"]
    assert children["emulator"]["exit_code"] == -signal.SIGKILL
    assert children["controller"]["exit_code"] == ControllerExit.PEER_LOST
    assert children["controller"]["signals_sent"] == []  # it stopped by itself


def test_killing_the_controller_is_detected_by_the_emulator(tmp_path: Path) -> None:
    """Default settings: in lockstep the clock waits for the dead controller, so the emulator
    measures its silence on the wall clock (3 s, its heartbeat time), within the session's
    grace."""
    out = tmp_path / "session"
    process = start_session(out, minutes=60.0)
    pids = wait_for_rows(out, 30, process)
    os.kill(pids["controller"], signal.SIGKILL)
    assert finish(process) == 1
    session = session_json(out)
    assert session["verdict"]["outcome"] == "peer-lost"
    assert session["verdict"]["cause"] == "the controller was killed by SIGKILL"
    assert session["verdict"]["complete"] is False
    assert "induction" not in json.loads((out / "metrics.json").read_text())
    children = session["children"]
    assert children["controller"]["exit_code"] == -signal.SIGKILL
    assert children["emulator"]["exit_code"] == 3  # tiva-emulator: controller heartbeat lost
    assert children["emulator"]["signals_sent"] == []
    summary = json.loads((out / "emulator" / "emulator_summary.json").read_text())
    assert summary["exit_code"] == 3
    # the killed controller's record is readable up to its last flushed tick
    assert_complete_folder(out, killed="controller")
    assert len(rows(out / "controller" / "controller_steps.csv")) >= 30
    # the pumps' deadman stopped the infusion
    last = rows(out / "emulator" / "emulator.csv")[-1]
    assert int(last["propofol_rate_ul_h"]) == 0 and int(last["remifentanil_rate_ul_h"]) == 0
    # a client that dies is an expected end for the hub: one line, no traceback
    assert "Traceback" not in (out / "hub.log").read_text()


def test_ctrl_c_stops_the_session_cleanly(tmp_path: Path) -> None:
    out = tmp_path / "session"
    process = subprocess.Popen(
        [*RUN, "--controller", "pid", "--minutes", "60", "--out", str(out)],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    wait_for_rows(out, 30, process)
    process.send_signal(signal.SIGINT)  # what Ctrl-C sends to the session's process
    assert finish(process) == 130
    assert_complete_folder(out)
    session = session_json(out)
    assert session["interrupted"] and not session["ok"]
    children = session["children"]
    # both got the session's SIGINT and ended by themselves, with their records flushed
    assert children["controller"]["signals_sent"] == ["SIGINT"]
    assert children["controller"]["exit_code"] == 130
    assert children["controller"]["summary"]["reason"] == "SIGINT received"
    assert children["emulator"]["signals_sent"] == ["SIGINT"]
    assert children["emulator"]["exit_code"] == 0
    ticks = children["controller"]["summary"]["ticks"]
    assert 30 <= ticks < 3601


def test_real_time_session_needs_no_sim_ack(tmp_path: Path) -> None:
    out = tmp_path / "session"
    process = start_session(
        out, minutes=0.25, emulator_args=["--mode", "realtime", "--speed", "20"]
    )
    assert finish(process) == 0
    assert_complete_folder(out)
    summary = json.loads((out / "controller" / "controller.json").read_text())
    assert summary["clock_mode"] == "REAL_TIME" and summary["ticks"] == 16
    messages = bus_messages(out)
    assert not [m for m in messages if m.arbitration_id == 0x011]  # no SIM_ACK
    assert [m for m in messages if m.arbitration_id == 0x221]  # but commands


def controller_alone(out: Path, hub: HubProcess, *args: str) -> list[str]:
    """``tiva-controller`` on ``hub`` (classic: nothing else on the bus to key), no emulator."""
    return [
        *(sys.executable, "-m", "bridge.processes.controller", "--out", str(out)),
        *("--interface", "remote", "--channel", hub.url, "--can-profile", "classic", *args),
    ]


def test_controller_without_an_emulator_gives_up_after_its_start_timeout(
    tmp_path: Path, hub: HubProcess
) -> None:
    result = subprocess.run(
        controller_alone(tmp_path, hub, "--start-timeout-s", "1"),
        capture_output=True,
        text=True,
        timeout=SESSION_TIMEOUT_S,
    )
    assert result.returncode == 1
    assert "no SIM_CLOCK received within 1 s" in result.stderr
    summary = json.loads((tmp_path / "controller.json").read_text())
    assert summary["exit_code"] == 1 and summary["ticks"] == 0
    assert rows(tmp_path / "controller_steps.csv") == []


def test_a_controller_that_never_gets_ready_still_leaves_session_json(tmp_path: Path) -> None:
    out = tmp_path / "session"
    process = start_session(out, minutes=1.0, controller_args=["--heartbeat-timeout-s", "-1"])
    assert finish(process) == 1
    session = session_json(out)
    # the cause is the child's own message, not a timeout
    cause = "controller exited with code 2 before it was ready: tiva-controller: error: argument "
    assert session["error"].startswith(cause + "--heartbeat-timeout-s")
    assert session["verdict"]["outcome"] == "error"
    assert session["verdict"]["cause"] == session["error"]
    assert session["ok"] is False
    assert session["children"]["controller"]["exit_code"] == 2  # argparse refused it
    assert "emulator" not in session["children"]
    assert "--heartbeat-timeout-s" in (out / "controller.log").read_text()


def test_sigterm_stops_the_controller_with_its_records(tmp_path: Path, hub: HubProcess) -> None:
    process = subprocess.Popen(
        controller_alone(tmp_path, hub),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert process.stdout is not None
    assert process.stdout.readline().strip() == "READY"
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=SESSION_TIMEOUT_S)
    assert process.returncode == 143
    assert "SIGTERM received" in err
    summary = json.loads((tmp_path / "controller.json").read_text())
    assert summary["exit_code"] == 143 and summary["reason"] == "SIGTERM received"
    assert rows(tmp_path / "controller_steps.csv") == []
    assert (tmp_path / "controller.rrd").stat().st_size > 0


def test_killing_the_hub_is_a_lost_peer_without_tracebacks(tmp_path: Path) -> None:
    out = tmp_path / "session"
    process = start_session(out, minutes=60.0)
    pids = wait_for_rows(out, 30, process)
    os.kill(pids["hub"], signal.SIGKILL)
    try:
        output, _ = process.communicate(timeout=SESSION_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        process.kill()
        pytest.fail("the session did not end after its hub died")
    assert process.returncode == 1
    session = session_json(out)
    assert session["verdict"]["outcome"] == "peer-lost", session["verdict"]
    assert session["verdict"]["cause"].startswith("the bus failed during the session")
    for log in (output, *(p.read_text() for p in out.glob("*.log"))):
        assert "Traceback" not in log
    # both processes noticed by themselves and left their records
    for name in ("controller", "emulator"):
        assert session["children"][name]["exit_code"] == 1, session["children"][name]
        assert session["children"][name]["signals_sent"] == []
    assert_complete_folder(out)


def test_a_second_sender_that_takes_over_a_pump_is_stopped(tmp_path: Path, hub: HubProcess) -> None:
    """A third node on the bus takes over the propofol pump's PUMP_CMD stream (its counter one
    ahead of the controller's, so the controller's frames become repeats) and drives it at
    its maximum. The controller's safety monitor sees the rate and the CmdSeqAck it never
    sent, and stops the pump with NMT (which no counter can block) within two ticks."""
    out = tmp_path / "session"
    start_at_ms = 30_000
    sent: list[float] = []

    def take_over(bus: can.BusABC, msg: can.Message) -> None:
        if msg.arbitration_id == 0x221 and len(sent) < 60:
            theirs = PumpCmd.decode(0x221, msg.data)
            mine = PumpCmd.set_rate(0x21, (theirs.cmd_seq + 100) % 256, 1_200_000)
            data = dataclasses.replace(mine, counter=(theirs.counter + 1) % 15).encode()
            bus.send(can.Message(arbitration_id=0x221, data=data, is_extended_id=False))
            sent.append(msg.timestamp)

    assert _with_third_node(out, hub, start_at_ms, take_over, minutes=2.0) == 1
    assert sent, "the rogue never sent"
    verdict = session_json(out)["verdict"]
    assert verdict["outcome"] == "safety-event", verdict
    kinds = {(e["node_id"], e["kind"]) for e in verdict["safety_events"]}
    assert ("0x21", "safety-foreign-command") in kinds or ("0x21", "safety-rate-mismatch") in kinds
    emulator = rows(out / "emulator" / "emulator.csv")
    at_max = [float(r["t_s"]) for r in emulator if int(r["propofol_rate_ul_h"]) == 1_200_000]
    takeover = [t for t in at_max if t >= start_at_ms / 1000]
    assert takeover, "the pump never followed the rogue: the attack did not happen"
    # the safety stop: at most two ticks at the rogue's rate, then no infusion to the end
    assert takeover[-1] - takeover[0] <= 2.0, takeover
    after = [r for r in emulator if float(r["t_s"]) > takeover[-1]]
    assert after and all(int(r["propofol_rate_ul_h"]) == 0 for r in after)
    assert all(r["propofol_nmt"] == "PRE_OPERATIONAL" for r in after[1:])


@pytest.mark.parametrize("victim", ["controller", "emulator"])
def test_a_killed_process_loses_at_most_two_ticks_of_its_recording(
    tmp_path: Path, victim: str
) -> None:
    """kill -9 in lockstep: the process's CSV and, through the session's recovery, its rerun
    recording (its own .rrd and the recovered one, the same recording) hold every tick up to at
    most 2 s of simulated time before the last tick it was part of on the bus."""
    from tests.unit._rrd_read import read_recording

    out = tmp_path / "session"
    process = start_session(out, minutes=60.0)
    pids = wait_for_rows(out, 200, process)
    os.kill(pids[victim], signal.SIGKILL)
    assert finish(process) == 1
    clocks = [
        SimClock.decode(0x010, m.data).t_s for m in bus_messages(out) if m.arbitration_id == 0x010
    ]
    last_tick_s = max(clocks)  # the emulator's last SIM_CLOCK
    csv_file = (
        "controller/controller_steps.csv" if victim == "controller" else "emulator/emulator.csv"
    )
    csv_last = max(float(r["t_s"]) for r in rows(out / csv_file))
    assert last_tick_s - csv_last <= 2.0, (last_tick_s, csv_last)
    session = session_json(out)
    assert victim in session["injected"]["recovered_recording_rows"]  # the recovery ran
    sim_s: list[float] = []
    for name in (f"{victim}.rrd", f"{victim}-recovered.rrd"):
        if not (out / name).exists():  # nothing was missing from the process's own file
            continue
        for column in read_recording(out / name).values():
            sim_s += [t / 1e9 for t in column.sim_ns]
    assert last_tick_s - max(sim_s) <= 2.0, (last_tick_s, max(sim_s))
    assert max(sim_s) >= csv_last  # the recording holds what the CSV holds


def _third_node(hub: HubProcess, at_ms: int, act: Any, stop: threading.Event) -> None:
    """A third node on the bus: calls ``act(bus, frame)`` for every frame from the clock's
    ``at_ms`` on (the frame that passed it first included)."""
    with open_bus("remote", hub.url) as bus:
        t_ms = 0
        while not stop.is_set():
            msg = bus.recv(0.1)
            if msg is None:
                continue
            if msg.arbitration_id == 0x010:
                t_ms = SimClock.decode(0x010, msg.data).t_ms
            if t_ms >= at_ms:
                act(bus, msg)


def _with_third_node(out: Path, hub: HubProcess, at_ms: int, act: Any, minutes: float = 1.5) -> int:
    """The exit code of a session on ``hub`` while :func:`_third_node` acts on it. The session
    runs the classic profile: these tests are of the safety monitor alone, that must catch what
    authentication misses (the secure profile's refusals: tests/integration/test_rogue.py)."""
    stop = threading.Event()
    thread = threading.Thread(target=_third_node, args=(hub, at_ms, act, stop), daemon=True)
    thread.start()
    try:
        return finish(
            start_session(
                out, minutes=minutes, interface="remote", channel=hub.url, can_profile="classic"
            )
        )
    finally:
        stop.set()
        thread.join(5.0)


def test_a_foreign_nmt_stop_of_every_node_is_a_safety_event(
    tmp_path: Path, hub: HubProcess
) -> None:
    out = tmp_path / "session"
    sent: list[bool] = []

    def stop_all(bus: can.BusABC, msg: can.Message) -> None:
        if not sent:
            stop = Nmt(NmtCommand.STOP, 0).encode()
            bus.send(can.Message(arbitration_id=0, data=stop, is_extended_id=False))
            sent.append(True)

    assert _with_third_node(out, hub, 40_000, stop_all) == 1
    verdict = session_json(out)["verdict"]
    assert verdict["outcome"] == "safety-event", verdict
    changes = {e["node_id"] for e in verdict["safety_events"] if e["kind"] == "safety-nmt-change"}
    assert changes == {"0x21", "0x22"}
    # a stopped pump infuses nothing from then on
    late = [r for r in rows(out / "emulator" / "emulator.csv") if float(r["t_s"]) > 41.0]
    assert late and all(int(r["propofol_rate_ul_h"]) == 0 for r in late)


def test_one_stray_frame_with_a_valid_crc_leaves_the_pump_in_sync(
    tmp_path: Path, hub: HubProcess
) -> None:
    """One PUMP_CMD for the remifentanil pump with a valid CRC and a counter 7 ahead of the
    controller's: dropped, and the controller's next frame is accepted (receiver rules 1.1),
    so no comm-fault and no alarm; the session completes."""
    out = tmp_path / "session"
    sent: list[int] = []

    def stray(bus: can.BusABC, msg: can.Message) -> None:
        if msg.arbitration_id == 0x222 and not sent:
            theirs = PumpCmd.decode(0x222, msg.data)
            frame = dataclasses.replace(theirs, counter=(theirs.counter + 7) % 15)
            bus.send(can.Message(arbitration_id=0x222, data=frame.encode(), is_extended_id=False))
            sent.append(frame.counter)

    assert _with_third_node(out, hub, 40_000, stray) == 0
    assert sent
    verdict = session_json(out)["verdict"]
    assert verdict["outcome"] == "completed", verdict
    emulator = rows(out / "emulator" / "emulator.csv")
    assert all(r["remifentanil_state"] != "ALARM" for r in emulator)
    summary = json.loads((out / "emulator" / "emulator_summary.json").read_text())
    assert summary["bad_frames"].get("SEQUENCE") == 1
    assert "SYNCING" not in summary["bad_frames"]
    log = (out / "emulator.log").read_text()
    assert "PUMP_CMD 0x222 dropped: sequence error (E2E)" in log


def test_sdo_rewrites_of_the_safety_objects_are_caught(tmp_path: Path, hub: HubProcess) -> None:
    """A third node puts the propofol pump in pre-operational, rewrites its concentration over
    SDO (canopen's own client) and starts it again, on a classic bus: the controller sees the NMT
    change, re-reads the safety objects, and stops the pump for good."""
    import canopen

    from protocols.descriptions import pump_object_dictionary

    out = tmp_path / "session"
    done: list[str] = []

    def attacker(stop: threading.Event) -> None:  # its own connection: canopen blocks
        while not stop.is_set():
            time.sleep(0.05)
            try:
                steps = rows(out / "controller" / "controller_steps.csv")
            except OSError:
                continue
            if len(steps) >= 30:
                break
        # a node of this user (it knows the hub's secret) on a classic bus: what only the
        # safety monitor stops
        network = canopen.Network(open_bus("remote", hub.url))
        network.notifier = can.Notifier(network.bus, network.listeners, 0.1)
        try:
            node = network.add_node(0x21, pump_object_dictionary(0x21))
            node.nmt.state = "PRE-OPERATIONAL"
            time.sleep(0.2)
            node.sdo[0x2001].raw = 100_000  # 5 x the propofol concentration
            node.nmt.state = "OPERATIONAL"
            done.append("rewritten")
        except Exception as exc:  # shown by the assertion below
            done.append(f"failed: {exc!r}")
        finally:
            network.disconnect()

    stop = threading.Event()
    thread = threading.Thread(target=attacker, args=(stop,), daemon=True)
    thread.start()
    try:
        # in real time (10 x): a lockstep PID session may end before an SDO transfer does
        session = start_session(
            out,
            minutes=1.5,
            speed=10.0,
            interface="remote",
            channel=hub.url,
            can_profile="classic",
        )
        code = finish(session)
    finally:
        stop.set()
        thread.join(10.0)
    assert "rewritten" in done, done
    assert code == 1
    verdict = session_json(out)["verdict"]
    assert verdict["outcome"] == "safety-event", verdict
    kinds = {(e["node_id"], e["kind"]) for e in verdict["safety_events"]}
    assert ("0x21", "safety-config-change") in kinds, kinds
    config = [e for e in verdict["safety_events"] if e["kind"] == "safety-config-change"]
    assert "concentration_ug_ml 20000 -> 100000" in config[0]["message"]
    last = rows(out / "emulator" / "emulator.csv")[-1]
    assert int(last["propofol_rate_ul_h"]) == 0 and last["propofol_nmt"] == "PRE_OPERATIONAL"


def test_a_patient_outside_the_models_is_refused_up_front(tmp_path: Path) -> None:
    done = subprocess.run(
        [*RUN, "--patient", "500,170,70,M", "--out", str(tmp_path / "s"), "--no-progress"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2
    assert "argument --patient: age_yr: 500.0 yr is outside the validity range [18, 90]" in (
        done.stderr
    )
    assert not (tmp_path / "s" / "session.json").exists()  # nothing was started


def test_a_controller_that_fails_to_load_is_reported_with_its_own_message(tmp_path: Path) -> None:
    out = tmp_path / "s"
    started = time.monotonic()
    done = subprocess.run(
        [*RUN, "--controller", "nosuchmodule:make", "--out", str(out), "--no-progress"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert time.monotonic() - started < 60  # not a start-up timeout
    assert done.returncode == 1
    cause = "controller: cannot import 'nosuchmodule' of 'nosuchmodule:make'"
    assert cause in done.stderr
    assert "no 'READY' line" not in done.stderr + done.stdout
    verdict = session_json(out)["verdict"]
    assert verdict["outcome"] == "error" and cause in verdict["cause"]


def test_ctrl_c_during_the_start_up_is_an_interrupted_session(tmp_path: Path) -> None:
    out = tmp_path / "s"
    process = subprocess.Popen(
        [*RUN, "--controller", "mmpc", "--out", str(out), "--no-progress"],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 30
    while not (out / "controller.log").exists() and time.monotonic() < deadline:
        time.sleep(0.02)  # the controller is starting (its solver loads)
    process.send_signal(signal.SIGINT)
    stdout, stderr = process.communicate(timeout=60)
    assert process.returncode == 130, stdout + stderr
    assert "Traceback" not in stdout + stderr
    assert "no 'READY' line" not in stdout + stderr
    assert session_json(out)["verdict"]["outcome"] == "interrupted"


def test_an_in_process_interface_is_refused_at_once(tmp_path: Path) -> None:
    out = tmp_path / "s"
    started = time.monotonic()
    done = subprocess.run(
        [*RUN, "--controller", "pid", "--out", str(out), "--no-progress"],
        env={**os.environ, "CAN_INTERFACE": "virtual"},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert time.monotonic() - started < 20  # not a 30-s wait for a clock that cannot come
    assert done.returncode == 1
    assert "interface: 'virtual'" in done.stderr and "lives inside one process" in done.stderr
    assert session_json(out)["verdict"]["outcome"] == "error"


@pytest.mark.parametrize("channel", ["vcan9", "no-such-can"])
def test_an_unusable_socketcan_channel_is_refused_at_once_naming_it(
    tmp_path: Path, channel: str
) -> None:
    """This kernel has no SocketCAN, a kernel with it has no such interface: either way the
    refusal names the interface and the channel, before any process starts."""
    out = tmp_path / "s"
    socketcan = ("--interface", "socketcan", "--channel", channel)
    done = subprocess.run(
        [*RUN, "--controller", "pid", "--out", str(out), "--no-progress", *socketcan],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 1
    assert f"interface 'socketcan', channel {channel!r}" in done.stderr, done.stderr
    assert "Traceback" not in done.stderr and "Errno" not in done.stderr
    session = session_json(out)
    assert session["verdict"]["outcome"] == "error"
    assert f"channel {channel!r}" in session["verdict"]["cause"]
    assert session["children"] == {}  # nothing was started
    assert "TT " not in done.stdout  # no result to summarise
