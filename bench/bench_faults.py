"""Benchmark of what safety costs: campaign throughput and recordings that survive a kill.

In one run, on this machine:

1. **Campaign sessions per minute.** ``--sessions`` fault sessions (one per fault class of
   ``tiva_hil.campaign``, cycling; 1 simulated minute, PID, lockstep over the embedded hub)
   through the campaign's own runner and assessment, against the same number of plain sessions
   of the same patients (no fault, no assessment) run side by side: sessions per minute of
   each, and their ratio.
2. **Write-through of the recording.** The per-step cost of logging an emulator row into an
   ``.rrd`` with rerun's writing started at every send (``RecordingOptions.write_through``, the
   default: what a killed process sent is in its file) against the same without it.
3. **Recovery after a kill.** The time the session takes to complete a killed process's
   recording from its CSV (``tiva_hil.recovery``), for a 60-minute record, per recovered row.

Wall time on the monotonic clock, CPU time of this process and its children beside it.

Run: ``.venv/bin/python bench/bench_faults.py [--sessions 8] [--log-steps 3000]``
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import os
import tempfile
import time
from pathlib import Path

from bridge.recording import RecordingOptions, SessionRecorder
from patient_emulator.emulator_core import EmulatorCore
from patient_emulator.models.spec import DEFAULT_COVARIATES, nominal_spec
from protocols.session import EMULATOR_CSV_FILE, EMULATOR_DIR
from tiva_hil.campaign import FAULT_CLASSES, _one_session
from tiva_hil.recovery import recover_recordings
from tiva_hil.session import SessionConfig, run_session


def _cpu_s() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def campaign_rate(root: Path, n: int) -> None:
    faults = [FAULT_CLASSES[1 + i % (len(FAULT_CLASSES) - 1)] for i in range(n)]
    rows = []
    for label, run in (
        (
            "plain sessions",
            lambda i, out: run_session(SessionConfig(out, minutes=1.0, seed=1, index=i), ["bench"]),
        ),
        ("campaign sessions", lambda i, out: _one_session(faults[i], out, 1, i, 1.0, 30.0)),
    ):
        wall0, cpu0 = time.monotonic(), _cpu_s()
        for i in range(n):
            run(i, root / label.replace(" ", "_") / f"{i:03d}")
        wall, cpu = time.monotonic() - wall0, _cpu_s() - cpu0
        rows.append((label, n / wall * 60.0, wall, cpu))
    print(f"{'':24s} {'sessions/min':>12s} {'wall s':>8s} {'CPU s':>8s}")
    for label, rate, wall, cpu in rows:
        print(f"{label:24s} {rate:12.1f} {wall:8.1f} {cpu:8.1f}")
    print(
        f"campaign / plain throughput: {rows[1][1] / rows[0][1]:.2f} "
        f"({', '.join(sorted(set(faults)))})"
    )


def write_through_cost(root: Path, steps: int) -> None:
    core = EmulatorCore(nominal_spec(DEFAULT_COVARIATES))
    core.boot()
    core.advance(0.0)
    record = core.record()
    costs = {}
    for write_through in (False, True):
        folder = root / f"write_through_{write_through}"
        folder.mkdir()
        with SessionRecorder(
            folder, "emulator", RecordingOptions(write_through=write_through)
        ) as rec:
            t0 = time.perf_counter()
            for k in range(steps):
                rec.log_record(dataclasses.replace(record, t_s=float(k)))
            costs[write_through] = (time.perf_counter() - t0) / steps
    off, on = costs[False], costs[True]
    print(
        f"logging an emulator row: {off * 1e6:.1f} us without write-through, "
        f"{on * 1e6:.1f} us with it: {on / off:.2f} x ({steps} steps each)"
    )


def recovery_cost(root: Path) -> None:
    out = root / "killed"
    run_session(SessionConfig(out, minutes=60.0), ["bench"])
    (out / "emulator.rrd").unlink()  # as if killed before anything reached the file
    with (out / EMULATOR_DIR / EMULATOR_CSV_FILE).open(newline="") as f:
        n = sum(1 for _ in csv.DictReader(f))
    wall0, cpu0 = time.monotonic(), _cpu_s()
    recovered = recover_recordings(out, ["emulator"])
    wall, cpu = time.monotonic() - wall0, _cpu_s() - cpu0
    assert recovered["emulator"] == n
    print(
        f"recovery of {n} emulator rows: {wall:.2f} s wall, {cpu:.2f} s CPU, "
        f"{wall / n * 1e6:.0f} us per row; against the 60-min session that wrote them"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sessions", type=int, default=8)
    parser.add_argument("--log-steps", type=int, default=3000)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        campaign_rate(root, args.sessions)
        write_through_cost(root, args.log_steps)
        recovery_cost(root)


if __name__ == "__main__":
    main()
