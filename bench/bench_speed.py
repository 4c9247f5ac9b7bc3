"""Benchmark of the work around the solver: this code against a baseline revision, same run.

Part 1, the MPC step. A nominal patient (35 y, 170 cm, 70 kg, female; Schnider/Minto PK,
nominal Bouillon PD) is induced for 300 steps of 2 s by the MMPC (and the NMPC) of
``make_controller``, as in ``bench/bench_mmpc.py``; each whole ``controller.step`` is timed
(wall: monotonic clock; CPU: ``time.thread_time``). The baseline is the same closed loop run by
the code of ``--baseline`` (a git revision, extracted with ``git archive`` into a temporary
folder and imported from there in a subprocess); the two alternate for ``--rounds`` rounds, each
in a fresh process, so that the machine's load falls on both alike. The IPOPT peer (the solver's
``"ipopt"`` method, this code) runs the same closed loop once. Prints the median step of each
(wall and CPU), the ratios baseline / now, IPOPT / now, the solver's share, and the largest BIS
difference between the baseline's loop and this one (0: the same floats).

Part 2 (``--study-patients N``, 0 to skip): ``tiva-hil study --controllers pid,nmpc,mmpc
--patients N --preset aubouin2023 --jobs 2`` (10-min inductions; the corrected population, the
default one when the work began, under each revision's name for it), run by the baseline's
code and by this code, one after the other, each in a fresh output folder. Prints the wall
time, the CPU time of the study and all its processes (``getrusage`` of the reaped children),
their ratio, and whether the two ``table.md`` are byte-identical (they must be: the work
differs in speed only). The load average is printed before and after each part.

Part 3 (``--devices-ticks N``, 0 to skip): the devices link of the in-process closed loop
(``tiva_hil.closed_loop``: the emulator core, the controller core, the frames between them)
with the PID (its step is a few us, so the tick is nearly all devices), the same nominal
patient, N ticks of 1 s. Each round runs it in a fresh process on the baseline's code, then on
this code, and times the N ticks as a whole (CPU: ``time.process_time``, wall:
``time.perf_counter``).
Prints the median over the rounds of the CPU and wall time per tick of each, their ratios
baseline / now, and whether the records are identical (``bis_true``, the delivered and the
commanded rates: the same floats). ``--no-step`` skips part 1.

Run: ``.venv/bin/python bench/bench_speed.py [--baseline 02b254d] [--rounds 3]
[--study-patients 500] [--devices-ticks 600] [--no-step]``
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
#: the revision before the work on the overhead around the solver
DEFAULT_BASELINE = "02b254d"
STEPS = 300

#: the closed loop of ``bench/bench_mmpc.py``, on the code its ``PYTHONPATH`` names
_WORKER = r"""
import json, sys
sys.path.insert(0, sys.argv[4])
import controllers
from bench_mmpc import closed_loop

name, method, steps = sys.argv[1], sys.argv[2], int(sys.argv[3])
data = closed_loop(method, steps, "corrected", name)
json.dump({"code": controllers.__file__, **{k: v.tolist() for k, v in data.items()}}, sys.stdout)
"""

#: the devices link's closed loop with the PID, on the code its ``PYTHONPATH`` names
_DEVICES_WORKER = r"""
import json, sys, time
import controllers
from controllers.registry import make_controller
from patient_emulator.models.pk import Covariates, Sex
from patient_emulator.models.spec import nominal_spec
from tiva_hil.closed_loop import ClosedLoop, LoopSettings

ticks, columns = int(sys.argv[1]), sys.argv[2].split(",")
spec = nominal_spec(Covariates(age_yr=35, height_cm=170, weight_kg=70, sex=Sex.FEMALE))
loop = ClosedLoop(spec, make_controller("pid", spec, "corrected"), LoopSettings(duration_s=ticks))
c0, t0 = time.process_time(), time.perf_counter()
record = loop.run()
cpu, wall = time.process_time() - c0, time.perf_counter() - t0
json.dump(
    {
        "code": controllers.__file__,
        "cpu_s": cpu / ticks,
        "wall_s": wall / ticks,
        **{c: record.column(c).tolist() for c in columns},
    },
    sys.stdout,
)
"""
#: the record columns the devices part compares
DEVICE_COLUMNS = (
    "bis_true",
    "bis_measured",
    "delivered_propofol_ul_h",
    "delivered_remifentanil_ul_h",
    "commanded_propofol_ul_h",
    "commanded_remifentanil_ul_h",
    "commanded_propofol_mg_s",
    "commanded_remifentanil_ug_s",
)


def _environment(code: Path) -> dict[str, str]:
    """The workers' environment: imports from ``code``, and one OpenBLAS thread, as in the
    study's workers (with its default threads, the small matrix products of the patient's
    discretisation and the EKFs leave BLAS threads spinning on the other core, CPU time that
    is not the loop's)."""
    return {
        **os.environ,
        "PYTHONPATH": str(code),
        "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", "1"),
    }


def extract(revision: str, into: Path) -> Path:
    """The revision's tree in ``into`` (git archive), for import from there."""
    archive = subprocess.run(
        ["git", "-C", str(REPO), "archive", revision], check=True, capture_output=True
    ).stdout
    into.mkdir(parents=True)
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


def _in_fresh_process(code: Path, script: str, *args: str) -> dict:
    """What ``script`` prints as JSON, run in a fresh process importing the code of ``code``
    (checked: its ``code`` entry names the module file it imported)."""
    run = subprocess.run(
        [sys.executable, "-c", script, *args],
        cwd=code,
        env=_environment(code),
        check=True,
        capture_output=True,
        text=True,
    )
    data = json.loads(run.stdout)
    if not Path(data["code"]).resolve().is_relative_to(code.resolve()):
        raise RuntimeError(f"the loop of {code} imported {data['code']}")
    return data


def closed_loop(code: Path, name: str, method: str) -> dict[str, np.ndarray]:
    """The closed loop in a fresh process importing the code of ``code``."""
    data = _in_fresh_process(code, _WORKER, name, method, str(STEPS), str(REPO / "bench"))
    return {k: np.asarray(v) for k, v in data.items() if k != "code"}


def load() -> str:
    return "load average " + " ".join(f"{v:.2f}" for v in os.getloadavg())


def step_part(baseline: Path, rounds: int) -> None:
    print(f"MPC step, {STEPS} steps of 2 s, nominal patient; {load()}")
    for name in ("mmpc", "nmpc"):
        runs: dict[str, list[dict[str, np.ndarray]]] = {"before": [], "now": []}
        for _ in range(rounds):
            runs["before"].append(closed_loop(baseline, name, "sqp"))
            runs["now"].append(closed_loop(REPO, name, "sqp"))
        ipopt = closed_loop(REPO, name, "ipopt")

        def pooled(which: str, key: str, runs: dict = runs) -> np.ndarray:
            return np.concatenate([r[key] for r in runs[which]])

        medians = {}
        for which in ("before", "now"):
            wall, cpu = pooled(which, "step_s"), pooled(which, "cpu_s")
            share = np.median(pooled(which, "solve_s") / wall)
            medians[which] = (np.median(wall), np.median(cpu))
            print(
                f"  {name} {which:6s}: median step {1e3 * medians[which][0]:.3f} ms wall, "
                f"{1e3 * medians[which][1]:.3f} ms CPU ({rounds} x {STEPS} steps; solver "
                f"{share:.0%} of the step)"
            )
        medians["ipopt"] = (np.median(ipopt["step_s"]), np.median(ipopt["cpu_s"]))
        print(
            f"  {name} ipopt : median step {1e3 * medians['ipopt'][0]:.3f} ms wall, "
            f"{1e3 * medians['ipopt'][1]:.3f} ms CPU (this code, {STEPS} steps)"
        )
        now_wall, now_cpu = medians["now"]
        for which in ("before", "ipopt"):
            wall, cpu = medians[which]
            print(
                f"  {name} ratio {which} / now: {wall / now_wall:.2f} x (wall), "
                f"{cpu / now_cpu:.2f} x (CPU)"
            )
        gap = max(float(np.max(np.abs(r["bis"] - runs["now"][0]["bis"]))) for r in runs["before"])
        gap_ipopt = float(np.max(np.abs(ipopt["bis"] - runs["now"][0]["bis"])))
        print(
            f"  {name} max |BIS(before) - BIS(now)| {gap:.1e}; |BIS(ipopt) - BIS(now)| "
            f"{gap_ipopt:.1e}"
        )
    print(f"  {load()}")


def _corrected_preset(code: Path) -> str:
    """The name of the corrected study's population in the tree ``code``: ``aubouin2023``,
    called ``default`` (then the default preset) in the revisions before its rename. Both
    studies draw the same patients whichever preset is now the default."""
    population = (code / "patient_emulator" / "models" / "population.py").read_text()
    return "aubouin2023" if '"aubouin2023"' in population else "default"


def study(code: Path, patients: int, out: Path) -> tuple[float, float]:
    """Wall and CPU time (s) of the 3-controller study run by the code of ``code``."""
    args = ["study", "--controllers", "pid,nmpc,mmpc", "--patients", str(patients)]
    args += ["--preset", _corrected_preset(code)]
    args += ["--jobs", "2", "--seed", "0", "--no-progress", "--out", str(out)]
    script = f"import sys; from tiva_hil import cli; sys.exit(cli.main({args!r}))"
    env = _environment(code)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(
        [sys.executable, "-c", script], cwd=code, env=env, check=True, stdout=subprocess.DEVNULL
    )
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def study_part(baseline: Path, patients: int, tmp: Path) -> None:
    print(f"study pid,nmpc,mmpc x {patients} patients, 10-min inductions, --jobs 2; {load()}")
    got = {}
    for which, code in (("before", baseline), ("now", REPO)):
        got[which] = study(code, patients, tmp / f"study-{which}")
        wall, cpu = got[which]
        print(f"  {which:6s}: {wall:7.1f} s wall, {cpu:7.1f} s CPU (all its processes); {load()}")
    (bw, bc), (nw, nc) = got["before"], got["now"]
    print(f"  ratio before / now: {bw / nw:.2f} x (wall), {bc / nc:.2f} x (CPU)")
    same = (tmp / "study-before" / "table.md").read_bytes() == (
        tmp / "study-now" / "table.md"
    ).read_bytes()
    print(f"  table.md identical: {same}")


def devices_loop(code: Path, ticks: int) -> dict:
    """The devices link's loop in a fresh process importing the code of ``code``."""
    return _in_fresh_process(code, _DEVICES_WORKER, str(ticks), ",".join(DEVICE_COLUMNS))


def devices_part(baseline: Path, rounds: int, ticks: int) -> None:
    print(f"devices link, PID, {ticks} ticks of 1 s, nominal patient; {load()}")
    runs: dict[str, list[dict]] = {"before": [], "now": []}
    for _ in range(rounds):
        for which, code in (("before", baseline), ("now", REPO)):
            runs[which].append(devices_loop(code, ticks))
    medians = {}
    for which in ("before", "now"):
        cpu = float(np.median([r["cpu_s"] for r in runs[which]]))
        wall = float(np.median([r["wall_s"] for r in runs[which]]))
        medians[which] = (cpu, wall)
        print(
            f"  {which:6s}: {1e6 * cpu:7.1f} us CPU, {1e6 * wall:7.1f} us wall per tick "
            f"(median of {rounds} rounds)"
        )
    (bc, bw), (nc, nw) = medians["before"], medians["now"]
    print(f"  ratio before / now: {bc / nc:.2f} x (CPU), {bw / nw:.2f} x (wall)")
    reference = runs["now"][0]
    same = all(
        np.array_equal(np.asarray(r[c]), np.asarray(reference[c]), equal_nan=True)
        for r in runs["before"] + runs["now"]
        for c in DEVICE_COLUMNS
    )
    print(f"  records identical ({', '.join(DEVICE_COLUMNS)}): {same}")
    print(f"  {load()}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", default=DEFAULT_BASELINE, help="git revision")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--study-patients", type=int, default=0, metavar="N")
    parser.add_argument("--devices-ticks", type=int, default=0, metavar="N")
    parser.add_argument("--no-step", action="store_true", help="skip part 1 (the MPC step)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-speed-") as tmp_name:
        tmp = Path(tmp_name)
        baseline = extract(args.baseline, tmp / "baseline")
        print(f"baseline: {args.baseline} (in {baseline}); now: {REPO}")
        if not args.no_step:
            step_part(baseline, args.rounds)
        if args.study_patients:
            study_part(baseline, args.study_patients, tmp)
        if args.devices_ticks:
            devices_part(baseline, args.rounds, args.devices_ticks)


if __name__ == "__main__":
    main()
