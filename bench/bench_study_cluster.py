"""Benchmark of the study's dask runner: in-process (the baseline, no dask) against a local dask
cluster of 1 and of 2 workers, the same PID study each time (fresh folders, same patients),
all in the same run; then the parent's peak memory for two population sizes.

Prints, per run, the wall time and the CPU time (this process and its worker processes, from
``getrusage``); the scaling from 1 to 2 workers (wall ratio; on a 2-core machine shared with
other work it is bounded by the cores that are free, so the load average is printed too); the
runner's overhead per closed loop (the study's wall time less the closed loops' own, over the
closed loops: in-process and on a 1-worker cluster started beforehand, whose start and stop are
measured alone); the cost of 10^4
patients per worker core, extrapolated from the CPU time of the closed loops (measured in the
tasks) plus the rest of the 1-worker study's CPU time (client, scheduler, worker), per loop;
and, with ``--memory N1,N2``, the peak RSS of the study's parent process (a fresh interpreter
each, 2 workers, 1-minute PID loops) for the two sizes: flat memory is a ratio near 1 for a
size ratio of 4.

Run: ``.venv/bin/python bench/bench_study_cluster.py [--patients 40] [--minutes 10]
[--memory 500,2000]``
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tiva_hil.study import StudyConfig, run_study
from tiva_hil.study_dask import open_client

CONTROLLERS = ("pid",)


def _own_cpu_s() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    return own.ru_utime + own.ru_stime


def _study(label: str, patients: int, minutes: float, root: Path, workers: int) -> dict:
    """The study in this process (``workers`` 0), or sent to a local cluster of ``workers``
    started before (its start is not in the figures: it is measured alone, ``_start_stop``).
    CPU: this process (client, scheduler, nannies) and the workers' processes."""
    out = root / label
    with contextlib.ExitStack() as stack:
        client = stack.enter_context(open_client(workers, None)) if workers else None
        address = client.scheduler.address if client is not None else None
        workers_cpu0 = client.run(time.process_time) if client is not None else {}
        wall0, cpu0 = time.perf_counter(), _own_cpu_s()
        outcome = run_study(
            StudyConfig(seed=0, minutes=minutes),
            CONTROLLERS,
            patients,
            out,
            progress=False,
            command_line=["bench_study_cluster.py", label],
            scheduler=address,
        )
        wall, cpu = time.perf_counter() - wall0, _own_cpu_s() - cpu0
        if client is not None:
            after = client.run(time.process_time)
            cpu += sum(after[w] - workers_cpu0[w] for w in after)
    timings = json.loads((out / "study.json").read_text())["timings"]
    task_cpu = sum(timings["per_patient_cpu_s_sum"].values())
    task_wall = sum(timings["per_patient_wall_s_sum"].values())
    run_wall = timings["simulation_wall_s"]  # the tasks' execution, without the outputs
    print(
        f"{label:<24} wall {wall:7.2f} s   CPU {cpu:7.2f} s   "
        f"(in the closed loops: wall {task_wall:6.2f} s, CPU {task_cpu:6.2f} s)"
    )
    return {
        "wall": wall,
        "cpu": cpu,
        "task_cpu": task_cpu,
        "task_wall": task_wall,
        "run_wall": run_wall,
        "table": outcome.table,
    }


def _start_stop(jobs: int) -> tuple[float, float]:
    """Wall and CPU (this process and the reaped workers) of a local cluster's start, one
    trivial task, and stop."""

    def cpu() -> float:
        kids = resource.getrusage(resource.RUSAGE_CHILDREN)
        return _own_cpu_s() + kids.ru_utime + kids.ru_stime

    wall0, cpu0 = time.perf_counter(), cpu()
    with open_client(jobs, None) as client:
        client.submit(sum, [1, 2]).result()
    return time.perf_counter() - wall0, cpu() - cpu0


_PEAK = """
import resource, sys
from pathlib import Path
from tiva_hil.study import StudyConfig, run_study
if __name__ == "__main__":
    n, out = int(sys.argv[1]), Path(sys.argv[2])
    run_study(StudyConfig(seed=0, minutes=1.0), ("pid",), n, out, 2, progress=False)
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""


def _peak_rss_kib(patients: int, root: Path) -> tuple[int, float]:
    script = root / "peak.py"
    script.write_text(_PEAK)
    start = time.perf_counter()
    done = subprocess.run(
        [sys.executable, str(script), str(patients), str(root / f"mem{patients}")],
        check=True,
        capture_output=True,
        text=True,
    )
    return int(done.stdout.split()[-1]), time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--patients", type=int, default=40)
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--memory", default="", help="two population sizes, e.g. 500,2000")
    args = parser.parse_args()
    n = args.patients * len(CONTROLLERS)
    print(f"PID study, {args.patients} patients, {args.minutes:g} min, load {os.getloadavg()}")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for workers in (1, 2):
            w, c = _start_stop(workers)
            print(f"{f'{workers}-worker cluster start/stop':<24} wall {w:7.2f} s   CPU {c:7.2f} s")
        # the parent's first closed loop pays one-off imports and first calls: not the runner's
        run_study(StudyConfig(minutes=args.minutes), CONTROLLERS, 1, root / "warm", progress=False)
        runs = {
            "in-process": _study("in-process", args.patients, args.minutes, root, 0),
            "dask, 1 worker": _study("dask, 1 worker", args.patients, args.minutes, root, 1),
            "dask, 2 workers": _study("dask, 2 workers", args.patients, args.minutes, root, 2),
        }
        base, one, two = runs["in-process"], runs["dask, 1 worker"], runs["dask, 2 workers"]
        print(f"tables equal: {len({r['table'] for r in runs.values()}) == 1}")
        print(
            f"scaling 1 -> 2 workers: wall {one['wall'] / two['wall']:.2f} x faster, "
            f"CPU (2 / 1 workers) {two['cpu'] / one['cpu']:.2f}"
        )
        print(
            f"dask, 1 worker / in-process: wall {one['wall'] / base['wall']:.2f}, "
            f"CPU {one['cpu'] / base['cpu']:.2f}"
        )
        # what the runner adds to the closed loops, per closed loop: the tasks' execution wall
        # time (the outputs, written once at the end, excluded) less the closed loops' own (one
        # at a time: in-process, or on the one worker)
        over_base = (base["run_wall"] - base["task_wall"]) / n
        over_one = (one["run_wall"] - one["task_wall"]) / n
        loop_cpu = one["task_cpu"] / n
        print(
            f"runner overhead per closed loop (execution wall - closed loops' wall; cluster "
            f"start and outputs excluded): in-process {over_base * 1e3:.2f} ms, dask 1 worker "
            f"{over_one * 1e3:.2f} ms; a closed loop itself: wall "
            f"{one['task_wall'] / n * 1e3:.1f} ms, CPU {loop_cpu * 1e3:.1f} ms"
        )
        outputs = (one["wall"] - one["run_wall"]) / n
        print(f"outputs (table, CSV, figures from disk) per closed loop: {outputs * 1e3:.1f} ms")
        over_cpu = max((one["cpu"] - one["task_cpu"]) / n, 0.0)
        per_loop_cpu = loop_cpu + over_cpu
        print(
            f"10^4 patients ({args.minutes:g}-min PID) per worker core, extrapolated from "
            f"{args.patients}: {per_loop_cpu * 1e4 / 3600:.2f} core-hours "
            f"({per_loop_cpu * 1e4 / 60:.1f} core-minutes)"
        )
        if args.memory:
            sizes = [int(s) for s in args.memory.split(",")]
            peaks = {s: _peak_rss_kib(s, root) for s in sizes}
            for s, (kib, wall) in peaks.items():
                print(f"parent peak RSS, {s} patients: {kib / 1024:.0f} MiB ({wall:.0f} s)")
            (a, (ka, _)), (b, (kb, _)) = list(peaks.items())[:2]
            print(f"peak RSS ratio {b} / {a} patients: {kb / ka:.2f} (size ratio {b / a:g})")
    print(f"load average after (1, 5, 15 min): {os.getloadavg()}")


if __name__ == "__main__":
    main()
