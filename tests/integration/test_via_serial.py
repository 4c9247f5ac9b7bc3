"""``tiva-hil run --via serial`` end to end: the emulator's devices as an NE-1000 pump per drug
and a BIS Vista monitor on ptys, one ``tiva-bridge`` process per device, the controller
unchanged, against the direct CAN session of the same patient.

PID, 5 simulated minutes, real time at speed 5 (about 80 s of wall time). On this loaded
2-core host (load average 9 to 11) processes and the hub between them are held up for up to
1 s of wall time now and then; faster than real time that is several ticks. The session keeps
the pumps' deadman at 3 s of wall time (``tiva_hil.session.DEADMAN_MS`` times the speed), the
emulator slips rather than bursts when it is held up itself, and the gateways follow its
SIM_CLOCK; a command may still act up to :data:`LATE_TICKS` ticks late, which the timing
allowances below take. Speed 10 (about 45 s) ran through when the host was quieter.

The propofol pump's pty is unplugged at t = 270 s (fault injection of
``tiva-emulator --unplug``), so the comparisons run up to 270 s.

What is compared, and the bound of each:

- The rate each emulated pump holds is the NE-1000 realisation of the controller's command:
  ``quantise_rate_ul_h`` (mL/h, 4 digits), whose error is at most half a step of the grid,
  checked here by hand (1 uL/h steps below 10 mL/h, so exact; 10 uL/h below 100 mL/h; 100 uL/h
  below 1000 mL/h; 1000 uL/h above). In real time a command acts when it arrives, so the rate
  of row t is that of the command of tick t (at least 90 % of the rows), or of an earlier tick
  (at most LATE_TICKS back) when the command came late.
- The delivered rate of each tick is a mix (a convex combination) of those quantised rates of
  the preceding ticks (up to LATE_TICKS + 1 back): the NE-1000 quantisation exactly, plus the
  timing of real time.
- Against the direct (lockstep) CAN session: the patient's BIS within 0.5 at every tick and the
  infused volumes within 1 % (the remaining difference is the command latency of real time; the
  quantisation alone is at most 0.05 % above 10 mL/h).
- Unplugging: the gateway raises the propofol pump's comm-fault (EMCY 0x8130, PUMP_STATUS ALARM
  with Alarms bit3) on the bus within its stated bound
  (:attr:`bridge.processes.gateway.PumpGateway.comm_fault_bound_s`: one gateway period plus
  every reply timeout plus a loop wait), checked in simulation time on the bus log (the fault comes
  before
  the SIM_CLOCK of that bound), not on a stopwatch.
"""

from __future__ import annotations

import csv
import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import can
import pytest

from bridge.processes.gateway import LOOP_S, PERIOD_S
from bridge.serial_ne1000 import quantise_rate_ul_h
from protocols.errors import DecodeError, UnknownCobIdError
from protocols.frames import Emcy, PumpAlarm, PumpState, PumpStatus, SimClock, decode

SPEED = 5.0
MINUTES = 5
UNPLUG_S = 270.0
#: the gateway's defaults: reply timeout 0.5 s, 2 retries
COMM_FAULT_BOUND_WALL_S = PERIOD_S / SPEED + (1 + 2) * 0.5 + LOOP_S
SESSION_TIMEOUT_S = 240.0  # liveness only
#: how many ticks late a command may act (a host held up for 0.8 s of wall time at speed 5)
LATE_TICKS = 4

RUNNER = r"""
import json, sys
from pathlib import Path
from tiva_hil.session import SessionConfig, run_session

cfg = json.loads(sys.argv[1])
cfg["out"] = Path(cfg["out"])
for key in ("controller_args", "emulator_args"):
    cfg[key] = tuple(cfg.get(key, ()))
result = run_session(SessionConfig(**cfg), ["test_via_serial", *sys.argv[1:]])
sys.exit(0 if result.ok else 1)
"""


def _session(out: Path, expected_exit: int = 0, **config: Any) -> None:
    done = subprocess.run(
        [sys.executable, "-c", RUNNER, json.dumps({"out": str(out), **config})],
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        timeout=SESSION_TIMEOUT_S,
    )
    assert done.returncode == expected_exit, f"session {out} failed:\n{done.stdout}\n{done.stderr}"


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("via_serial")
    direct, serial = root / "direct", root / "serial"
    _session(direct, controller="pid", minutes=MINUTES)
    _session(
        serial,
        1,  # not ok: the unplugged pump's alarm is a safety event
        controller="pid",
        minutes=MINUTES,
        via="serial",
        speed=SPEED,
        emulator_args=["--unplug", f"0x21@{UNPLUG_S:g}"],
    )
    return direct, serial


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="", encoding="utf-8") as stream:
        return list(csv.DictReader(stream))


def _emulator(out: Path) -> list[dict[str, str]]:
    return _rows(out / "emulator" / "emulator.csv")


def _commands(out: Path, drug: str) -> dict[float, int]:
    rows = _rows(out / "controller" / "controller_steps.csv")
    return {float(r["t_s"]): int(r[f"{drug}_rate_ul_h"]) for r in rows}


def realised_ul_h(rate_ul_h: int) -> int:
    """What the NE-1000 runs for a commanded rate (0: the pump is stopped)."""
    return 0 if rate_ul_h == 0 else int(quantise_rate_ul_h(rate_ul_h)[1])


def grid_step_ul_h(rate_ul_h: int) -> int:
    """The 4-digit mL/h grid step at a rate, by hand (1 uL/h below 10 mL/h...)."""
    if rate_ul_h < 10_000:
        return 1
    if rate_ul_h < 100_000:
        return 10
    if rate_ul_h < 1_000_000:
        return 100
    return 1000


def test_the_session_ran_through_the_bridges(sessions: tuple[Path, Path]) -> None:
    _, serial = sessions
    session = json.loads((serial / "session.json").read_text())
    assert session["config"]["via"] == "serial"
    verdict = session["verdict"]
    assert verdict["outcome"] == "safety-event" and verdict["complete"], verdict
    # the unplugged pump (fault injection at UNPLUG_S) is the first safety event
    first = verdict["safety_events"][0]
    assert (first["node_id"], first["kind"]) == ("0x21", "pump-alarm")
    assert float(first["t_s"]) >= UNPLUG_S
    children = session["children"]
    for name in ("controller", "emulator", "bridge_0x21", "bridge_0x22", "bridge_0x30"):
        assert children[name]["exit_code"] == 0, name
    faces = json.loads((serial / "emulator" / "serial_faces.json").read_text())
    assert set(faces) == {"0x21", "0x22", "0x30"}
    assert all(path.startswith("/dev/pts/") for path in faces.values())
    # the controller booted the bridged pumps over SDO as it boots the emulated ones
    events = _rows(serial / "controller" / "controller_events.csv")
    boots = [e for e in events if e["kind"] == "boot" and e["node_id"] in ("0x21", "0x22")]
    assert len(boots) == 2
    assert len(_emulator(serial)) == MINUTES * 60 + 1
    # the gateways are the bridged devices' nodes under the secure profile: every frame of
    # theirs verified at the controller (which refuses classic ones), none refused
    assert session["security"]["profile"] == "secure"
    controller = json.loads((serial / "controller" / "controller.json").read_text())
    assert controller["security"]["profile"] == "secure"
    assert controller["security"]["refused"] == 0 and controller["security"]["accepted"] > 1000
    for name in ("bridge_0x21", "bridge_0x22", "bridge_0x30"):
        assert "--key-file" in children[name]["command"], name


@pytest.mark.parametrize("drug", ["propofol", "remifentanil"])
def test_pump_rates_are_the_ne1000_quantisation_of_the_commands(
    sessions: tuple[Path, Path], drug: str
) -> None:
    _, serial = sessions
    commands = _commands(serial, drug)
    on_time = 0
    rows = [r for r in _emulator(serial) if float(r["t_s"]) < UNPLUG_S]
    for row in rows:
        t = float(row["t_s"])
        held = int(row[f"{drug}_rate_ul_h"])
        candidates = [commands[t - k] for k in range(LATE_TICKS + 1) if t - k in commands]
        assert held in {realised_ul_h(c) for c in candidates}, (t, held, candidates)
        on_time += held == realised_ul_h(commands[t])
    assert on_time >= 0.9 * len(rows)
    for rate in set(commands.values()) - {0}:
        assert abs(realised_ul_h(rate) - rate) <= grid_step_ul_h(rate) / 2


@pytest.mark.parametrize("drug", ["propofol", "remifentanil"])
def test_delivered_rates_are_mixes_of_the_quantised_commands(
    sessions: tuple[Path, Path], drug: str
) -> None:
    _, serial = sessions
    commands = _commands(serial, drug)
    for row in _emulator(serial):
        t = float(row["t_s"])
        if not LATE_TICKS + 1 <= t < UNPLUG_S:
            continue
        delivered_ul_h = float(row[f"delivered_{drug}_ml_h"]) * 1000.0
        spanned = [realised_ul_h(commands[t - k]) for k in range(1, LATE_TICKS + 2)]
        assert min(spanned) - 1e-3 <= delivered_ul_h <= max(spanned) + 1e-3, (t, spanned)


def test_bis_and_volumes_match_the_direct_can_session(sessions: tuple[Path, Path]) -> None:
    direct, serial = sessions
    d_rows, s_rows = _emulator(direct), _emulator(serial)
    worst = 0.0
    for d, s in zip(d_rows, s_rows, strict=True):
        assert d["t_s"] == s["t_s"]
        if float(d["t_s"]) >= UNPLUG_S:
            break
        worst = max(worst, abs(float(d["bis_true"]) - float(s["bis_true"])))
    assert worst <= 0.5
    # the BIS fell (an induction happened), so the comparison is not of two flat lines
    assert float(s_rows[int(UNPLUG_S) - 1]["bis_true"]) < 70.0
    last = int(UNPLUG_S) - 1
    for drug in ("propofol", "remifentanil"):
        v_d = float(d_rows[last][f"{drug}_infused_ul"])
        v_s = float(s_rows[last][f"{drug}_infused_ul"])
        assert v_d > 0 and abs(v_s - v_d) <= 0.01 * v_d, (drug, v_d, v_s)


def test_the_controller_receives_the_emulated_monitors_bis_through_the_bridge(
    sessions: tuple[Path, Path],
) -> None:
    # BIS Vista face -> pty -> tiva-bridge monitor -> BIS_PROC1 -> controller: the same value
    _, serial = sessions
    steps = _rows(serial / "controller" / "controller_steps.csv")
    for row, step in zip(_emulator(serial), steps, strict=False):
        assert row["t_s"] == step["t_s"]
        if float(row["t_s"]) >= UNPLUG_S:
            break
        assert row["bis_measured"] != "" and float(step["bis"]) == float(row["bis_measured"])


def _bus_frames(out: Path) -> list[tuple[float, Any]]:
    frames = []
    for msg in can.LogReader(str(out / "bus.log")):
        try:
            frames.append((msg.timestamp, decode(msg.arbitration_id, bytes(msg.data))))
        except (DecodeError, UnknownCobIdError):
            continue  # SDO traffic
    return frames


def test_unplugging_the_pump_pty_raises_its_comm_fault_within_the_bound(
    sessions: tuple[Path, Path],
) -> None:
    _, serial = sessions
    frames = _bus_frames(serial)
    clocks = [(i, f.t_s) for i, (_, f) in enumerate(frames) if isinstance(f, SimClock)]
    unplug_i = next(i for i, t in clocks if t == UNPLUG_S)
    bound_ticks = math.ceil(COMM_FAULT_BOUND_WALL_S * SPEED)
    limit_i = next(i for i, t in clocks if t == UNPLUG_S + bound_ticks)

    def comm_fault(f: Any, node: int) -> bool:
        return isinstance(f, Emcy) and f.node_id == node and f.error_code == 0x8130

    before = [f for _, f in frames[:unplug_i] if comm_fault(f, 0x21)]
    assert not before
    fault_i = next(i for i, (_, f) in enumerate(frames) if i > unplug_i and comm_fault(f, 0x21))
    assert fault_i < limit_i
    status = next(f for _, f in frames[fault_i:] if isinstance(f, PumpStatus) and f.node_id == 0x21)
    assert status.state is PumpState.ALARM and status.alarms & PumpAlarm.COMMAND_TIMEOUT
    assert status.rate_ul_h == 0
    # the remifentanil pump, still plugged, raised no comm-fault until the end (the emulator
    # closes every pty when it exits)
    end_i = next(i for i, (_, f) in enumerate(frames) if isinstance(f, SimClock) and f.state)
    assert not [f for _, f in frames[:end_i] if comm_fault(f, 0x22)]
    wall_s = frames[fault_i][0] - frames[unplug_i][0]
    print(
        f"comm-fault {wall_s:.3f} s of wall time after the unplug's SIM_CLOCK "
        f"(bound {COMM_FAULT_BOUND_WALL_S:.3f} s)"
    )


def test_run_command_line_takes_via_and_speed() -> None:
    bad = subprocess.run(
        [sys.executable, "-m", "tiva_hil.cli", "run", "--via", "serial", "--speed", "0"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "speed: '0' must be finite and > 0" in bad.stderr


def _problems(log: Path) -> list[str]:
    return [
        line
        for line in log.read_text(encoding="utf-8").splitlines()
        if " ERROR " in line or " WARNING " in line or "Traceback" in line
    ]


def test_the_end_of_the_session_is_no_error_of_the_bridges(sessions: tuple[Path, Path]) -> None:
    """The emulator closes its ptys when the session is over: the bridges take that for the
    end it is (INFO), and only the unplugged pump's failure, a real one, is an ERROR."""
    _, serial = sessions
    for name in ("bridge_0x22", "bridge_0x30", "controller"):
        assert _problems(serial / f"{name}.log") == [], name
    (injected,) = _problems(serial / "emulator.log")
    assert "pump 0x21's pty unplugged (fault injection)" in injected
    (unplugged,) = _problems(serial / "bridge_0x21.log")
    assert " ERROR node 0x21: " in unplugged and "serial link failed" in unplugged


def test_ctrl_c_of_a_serial_session_is_a_clean_end(tmp_path: Path) -> None:
    out = tmp_path / "s"
    command = [sys.executable, "-m", "tiva_hil.cli", "run", "--controller", "pid", "--via"]
    command += ["serial", "--speed", f"{SPEED:g}", "--out", str(out), "--no-progress"]
    process = subprocess.Popen(
        command, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    steps = out / "controller" / "controller_steps.csv"
    deadline = time.monotonic() + SESSION_TIMEOUT_S
    while not (steps.exists() and len(_rows(steps)) >= 20):
        assert process.poll() is None and time.monotonic() < deadline, "no 20 ticks"
        time.sleep(0.1)
    process.send_signal(signal.SIGINT)
    stdout, stderr = process.communicate(timeout=SESSION_TIMEOUT_S)
    assert process.returncode == 130, stdout + stderr
    assert "Traceback" not in stdout + stderr
    session = json.loads((out / "session.json").read_text())
    assert session["verdict"]["outcome"] == "interrupted"
    for name in ("bridge_0x21", "bridge_0x22", "bridge_0x30", "controller", "emulator"):
        assert _problems(out / f"{name}.log") == [], name
        assert session["children"][name]["signals_sent"] == ["SIGINT"], name
