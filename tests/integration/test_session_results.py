"""What a user meets after ``tiva-hil run``: the summary it prints, the sessions folder listed by
``tiva-hil sessions`` and compared by ``tiva-hil report``, the simulated-time CAN log beside the
wall-clock one, a DBC that names every frame of it, and ``session.json``'s hub. Two short PID
sessions run once through the real command line, one into the default sessions folder."""

from __future__ import annotations

import csv
import json
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import can
import cantools
import pytest

from protocols.descriptions import DBC

#: liveness bound of one command (not a speed requirement)
TIMEOUT_S = 120.0
TIVA_HIL = (sys.executable, "-m", "tiva_hil.cli")
CANTOOLS = (str(Path(sys.executable).with_name("cantools")),)


def tiva_hil(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*TIVA_HIL, *args], capture_output=True, text=True, timeout=TIMEOUT_S, cwd=cwd
    )


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Two sessions in ``<cwd>/sessions``: the default patient (no --out) and patient 3 of
    population 2 (--out), 2 simulated minutes of PID each."""
    cwd = tmp_path_factory.mktemp("user")
    first = tiva_hil("run", "--controller", "pid", "--minutes", "2", cwd=cwd)
    assert first.returncode == 0, first.stdout + first.stderr
    (default,) = (cwd / "sessions").iterdir()
    other = cwd / "sessions" / "seed2"
    args = ("--seed", "2", "--index", "3", "--out", str(other))
    second = tiva_hil("run", "--controller", "pid", "--minutes", "2", *args, cwd=cwd)
    assert second.returncode == 0, second.stdout + second.stderr
    return {"cwd": cwd, "default": default, "other": other, "stdout": first.stdout}


def test_run_prints_the_result(sessions: dict[str, Any]) -> None:
    out: Path = sessions["default"]
    printed: str = sessions["stdout"]
    induction = json.loads((out / "metrics.json").read_text())["induction"]
    assert induction["tt_min"] is not None  # PID reaches BIS 55 within 2 min
    line = (
        f"TT {induction['tt_min']:.2f} min, BIS_NADIR {induction['bis_nadir']:.2f}, "
        f"ST10 {induction['st10_min']:.2f} min, ST20 {induction['st20_min']:.2f} min, "
        f"US {induction['us']:.2f}"
    )
    assert f"\n  {line}\n" in printed, printed
    # the drugs: each tick's delivered rate over the tick (1 s), from the emulator's record
    rows = _rows(out / "emulator" / "emulator.csv")
    propofol = sum(float(r["delivered_propofol_mg_s"]) for r in rows[:-1])
    remifentanil = sum(float(r["delivered_remifentanil_ug_s"]) for r in rows[:-1])
    assert propofol > 0 and remifentanil > 0
    assert (
        f"  propofol {propofol:.1f} mg, remifentanil {remifentanil:.1f} ug; 0 pump alarms, "
        "0 safety events\n"
    ) in printed
    assert f"  figure: {Path('sessions') / out.name / 'session.png'}\n" in printed
    assert printed.index("completed") < printed.index("TT ") < printed.index("wrote ")


def test_session_json_names_the_hub_port_actually_used(sessions: dict[str, Any]) -> None:
    out: Path = sessions["default"]
    bus = json.loads((out / "session.json").read_text())["bus"]
    assert bus["hub_started"]
    ports = re.findall(r"ws://127\.0\.0\.1:(\d+)/", bus["reason"])
    assert ports == [bus["channel"].rsplit(":", 1)[1].rstrip("/")], bus


def test_bus_sim_log_is_the_can_log_on_the_simulation_clock(sessions: dict[str, Any]) -> None:
    out: Path = sessions["default"]
    wall = list(can.LogReader(str(out / "bus.log")))
    sim = list(can.LogReader(str(out / "bus_sim.log")))
    assert [(m.arbitration_id, bytes(m.data)) for m in sim] == [
        (m.arbitration_id, bytes(m.data)) for m in wall
    ]
    db = cantools.database.load_file(str(DBC))
    for m in sim:
        if m.arbitration_id == 0x010:  # SIM_CLOCK: stamped with its own time
            assert m.timestamp == db.decode_message(0x010, m.data)["t_ms"] / 1000.0
    assert [m.timestamp for m in sim] == sorted(m.timestamp for m in sim)
    assert (sim[0].timestamp, sim[-1].timestamp) == (0.0, 120.0)
    assert wall[-1].timestamp - wall[0].timestamp < 60.0  # a lockstep session: much faster
    # cantools plot reads the sim-time log (its own parser) over the session's 2 simulated min
    plot = subprocess.run(
        [*CANTOOLS, "plot", str(DBC), "*SIM_CLOCK.t_ms", "-o", str(out / "plot.png")],
        stdin=(out / "bus_sim.log").open(),
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
    )
    assert plot.returncode == 0, plot.stderr
    assert (out / "plot.png").read_bytes().startswith(b"\x89PNG")


@pytest.mark.parametrize("log", ["bus.log", "bus_sim.log"])
def test_every_frame_of_a_recorded_session_decodes_with_the_dbc(
    sessions: dict[str, Any], log: str
) -> None:
    out: Path = sessions["default"]
    decoded = subprocess.run(
        [*CANTOOLS, "decode", str(DBC)],
        stdin=(out / log).open(),
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
    )
    assert decoded.returncode == 0, decoded.stderr
    assert "Unknown frame id" not in decoded.stdout
    ids = {m.arbitration_id for m in can.LogReader(str(out / log))}
    # the CiA 301 frames are there and named: NMT, heartbeats, SDO both ways
    assert {0x000, 0x701, 0x721, 0x722, 0x730, 0x5A1, 0x621, 0x5A2, 0x622} <= ids
    for name in ("NMT(", "HEARTBEAT_CONTROLLER(", "SDO_RX_PROPOFOL(", "SDO_TX_REMIFENTANIL("):
        assert name in decoded.stdout
    named = [line for line in decoded.stdout.splitlines() if line.endswith(" ::")]
    assert len(named) == len((out / log).read_text().splitlines())  # every line decoded


def test_sessions_lists_the_default_folder_one_line_each(sessions: dict[str, Any]) -> None:
    cwd: Path = sessions["cwd"]
    (cwd / "sessions" / "notes").mkdir()
    try:
        listed = tiva_hil("sessions", cwd=cwd)
    finally:
        (cwd / "sessions" / "notes").rmdir()
    assert listed.returncode == 0, listed.stderr
    lines = listed.stdout.splitlines()
    assert len(lines) == 2, listed.stdout
    default, other = sessions["default"], sessions["other"]
    assert lines[0].startswith(f"{default.name}  pid 2 min, default: completed; TT ")
    assert lines[1].startswith("seed2  pid 2 min, seed 2 #3: completed; TT ")
    for line, out in zip(lines, (default, other), strict=True):
        induction = json.loads((out / "metrics.json").read_text())["induction"]
        assert f"BIS_NADIR {induction['bis_nadir']:.2f}" in line
        assert line.endswith("alarms 0, safety events 0")
    assert "tiva-hil sessions: skipped sessions/notes: is not a session folder" in listed.stderr
    # --out: another folder; a folder that is not there is named
    assert tiva_hil("sessions", "--out", str(cwd / "sessions"), cwd=cwd).stdout == listed.stdout
    missing = tiva_hil("sessions", "--out", "nowhere", cwd=cwd)
    assert missing.returncode == 2
    assert "tiva-hil sessions: error: nowhere: is not a folder" in missing.stderr


def test_report_compares_sessions_side_by_side(sessions: dict[str, Any]) -> None:
    cwd: Path = sessions["cwd"]
    default, other = sessions["default"], sessions["other"]
    done = tiva_hil("report", str(default), str(other), "--out", "cmp.md", cwd=cwd)
    assert done.returncode == 0, done.stderr
    table = (cwd / "cmp.md").read_text().splitlines()
    assert table[0].startswith("| session | controller | patient | verdict | TT min | BIS_NADIR")
    assert len(table) == 4
    for row, out in zip(table[2:], (default, other), strict=True):
        cells = [c.strip() for c in row.strip("|").split("|")]
        induction = json.loads((out / "metrics.json").read_text())["induction"]
        assert cells[0] == str(out) and cells[1] == "pid" and cells[3] == "completed"
        assert cells[4] == f"{induction['tt_min']:.2f}"
        assert cells[5] == f"{induction['bis_nadir']:.2f}"
    assert table[2] != table[3]  # two patients, two results
    assert (cwd / "cmp.png").read_bytes().startswith(b"\x89PNG")
    # to stdout, the same table
    printed = tiva_hil("report", str(default), str(other), "--figure", "f.png", cwd=cwd)
    assert printed.stdout.splitlines() == table
    assert (cwd / "f.png").is_file()


def test_report_names_a_folder_that_is_not_a_session(sessions: dict[str, Any]) -> None:
    cwd: Path = sessions["cwd"]
    (cwd / "empty").mkdir(exist_ok=True)
    done = tiva_hil("report", str(sessions["default"]), "empty", cwd=cwd)
    assert done.returncode == 2
    assert "tiva-hil report: error: SESSION: empty: is not a session folder" in done.stderr
    assert done.stdout == ""


def test_an_mpc_without_a_c_compiler_is_said_at_the_end_of_the_run(tmp_path: Path) -> None:
    """gcc is a prerequisite of the MPCs' fast solver: without any C compiler (on a PATH of
    the venv's scripts alone) and with an empty solver cache, the session still runs, and says
    why it was slow."""
    env = {k: v for k, v in os.environ.items() if k != "CC"}
    env |= {"PATH": str(Path(sys.executable).parent), "XDG_CACHE_HOME": str(tmp_path / "cache")}
    done = subprocess.run(
        [*TIVA_HIL, "run", "--controller", "nmpc", "--minutes", "0.5", "--out", "s"],
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        cwd=tmp_path,
        env=env,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert (
        "tiva-hil run: warning from the controller: nmpc solver: no C compiler (gcc/cc) found"
        in done.stderr
    )
    assert not list((tmp_path / "cache").rglob("*.so"))  # nothing was compiled
