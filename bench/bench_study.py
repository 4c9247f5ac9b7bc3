"""Benchmark of the study: wall and CPU time of the default 3-controller study on a small
population, with the compiled SQP solver, with SQP and single-threaded BLAS in the workers, and
(unless ``--no-ipopt``) with the IPOPT reference solver, all in the same run.

Every run is the full ``tiva_hil.study.run_study`` (fresh output folders, same patients, same
number of worker processes), so the ratios are study-level speed-ups: IPOPT / SQP is the solver
choice, default / single-threaded BLAS is what OpenBLAS's thread pool costs on the tiny matrices
of the loop (its threads wake up and spin for every call, e.g. the patient's ``expm``; with 2
workers on 2 cores they only compete). The single-threaded run sets ``OPENBLAS_NUM_THREADS=1``
for the worker processes it spawns, so it needs ``--jobs`` >= 2 (with 1 job the study runs in
this process, whose BLAS is already loaded). Since the study runs on dask, whose nannies start
their workers with ``OPENBLAS_NUM_THREADS=1`` by default, the two SQP runs measure the same
set-up (a ratio near 1); the pair is kept to catch a change of that default. Prints each run's
per-patient wall and CPU time per controller (from study.json), the extrapolation to 500
patients from the CPU time (what an otherwise idle machine would take; the wall time depends on
what else runs), the load average, and the tables (which must be equal: the runs differ in speed
only).

Run: ``.venv/bin/python bench/bench_study.py [--patients 20] [--jobs 2] [--minutes 10]
[--no-ipopt]``
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

from tiva_hil.study import StudyConfig, run_study

CONTROLLERS = ("pid", "nmpc", "mmpc")
#: (label, solver, single-threaded BLAS in the workers)
RUNS = (("sqp", "sqp", False), ("sqp-blas1", "sqp", True), ("ipopt", "ipopt", False))


@contextlib.contextmanager
def _environment(name: str, value: str | None) -> Iterator[None]:
    """``name`` set to ``value`` (unchanged if None) for the processes spawned inside."""
    old = os.environ.get(name)
    if value is not None:
        os.environ[name] = value
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = old


def _one(
    label: str, solver: str, blas1: bool, patients: int, jobs: int, minutes: float, root: Path
) -> tuple[float, dict, str]:
    out = root / label
    start = time.perf_counter()
    with _environment("OPENBLAS_NUM_THREADS", "1" if blas1 else None):
        outcome = run_study(
            StudyConfig(seed=0, minutes=minutes, solver=solver),  # type: ignore[arg-type]
            CONTROLLERS,
            patients,
            out,
            jobs,
            progress=False,
            command_line=["bench_study.py", label],
        )
    wall = time.perf_counter() - start
    info = json.loads((out / "study.json").read_text())
    print(f"\n{label}: {wall:.1f} s wall for {patients} patients x {len(CONTROLLERS)} controllers")
    print(outcome.table, end="")
    return wall, info, outcome.table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--patients", type=int, default=20)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--no-ipopt", action="store_true", help="skip the IPOPT run")
    args = parser.parse_args()
    if args.jobs < 2:
        print("note: with --jobs 1 the sqp-blas1 run does not limit BLAS (see the docstring)")
    runs = [r for r in RUNS if not (args.no_ipopt and r[1] == "ipopt")]
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        results = {
            label: _one(label, solver, blas1, args.patients, args.jobs, args.minutes, root)
            for label, solver, blas1 in runs
        }
    print("\nper patient, s (mean; wall in a worker, and that worker's CPU time):")
    print(f"{'controller':<12}" + "".join(f"{k + ' wall':>16}{k + ' cpu':>16}" for k in results))
    t = {k: v[1]["timings"] for k, v in results.items()}
    for c in CONTROLLERS:
        print(
            f"{c:<12}"
            + "".join(
                f"{t[k]['per_patient_wall_s_mean'][c]:>16.3f}"
                f"{t[k]['per_patient_cpu_s_mean'][c]:>16.3f}"
                for k in results
            )
        )
    wall = {k: v[0] for k, v in results.items()}
    cpu = {k: sum(v["per_patient_cpu_s_sum"].values()) for k, v in t.items()}
    print(
        f"\nstudy wall time ({args.patients} patients, {args.jobs} jobs): "
        + ", ".join(f"{k} {w:.1f} s" for k, w in wall.items())
    )
    print("simulation CPU time: " + ", ".join(f"{k} {c:.1f} s" for k, c in cpu.items()))
    print(
        f"ratio default / single-threaded BLAS (sqp): wall {wall['sqp'] / wall['sqp-blas1']:.2f}, "
        f"CPU {cpu['sqp'] / cpu['sqp-blas1']:.2f}"
    )
    if "ipopt" in results:
        print(
            f"ratio ipopt / sqp: wall {wall['ipopt'] / wall['sqp']:.1f}, "
            f"CPU {cpu['ipopt'] / cpu['sqp']:.1f}"
        )
    for label, total in cpu.items():
        print(
            f"500 patients with {args.jobs} jobs on an idle machine ({label}, from CPU time): "
            f"{total / args.patients * 500 / args.jobs / 60:.1f} min"
        )
    tables = {v[2] for v in results.values() if v[1]["config"]["solver"] == "sqp"}
    print(f"sqp tables equal with and without single-threaded BLAS: {len(tables) == 1}")
    print(f"load average during the run (1, 5, 15 min): {os.getloadavg()}")


if __name__ == "__main__":
    main()
