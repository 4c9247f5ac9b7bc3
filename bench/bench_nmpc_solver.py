"""Benchmark of the NMPC solver: a closed-loop-like sequence of warm-started solves.

A nominal patient (35 y, 170 cm, 70 kg, female; Schnider/Minto PK, nominal Bouillon PD) is
simulated for 300 steps of 2 s under the NMPC, the solver seeing the true state (no estimator),
the first applied input 1e-3 for both drugs, and the integrator of the paper on y_ref
(ki = 0.02 from step 90). At each step the compiled SQP (whose input drives the patient) and the
IPOPT reference solve the same problems (same states and references, each from its own
shifted previous solution), so both are timed in the same run, in two passes (SQP first, then
IPOPT on the recorded problems) so that neither evicts the other from the caches.

Time is the wall time of the whole ``NmpcSolver.solve`` call (monotonic clock). The machine is
shared, so each solve is repeated ``--repeats`` times from the same inputs and the fastest
repeat is kept (the repeats are identical computations; the spread is other processes'
preemption). ``--repeats 1`` gives the raw single-shot figures.

Prints median and max solve time of each method, their ratio (IPOPT / SQP), iterations, the
largest input difference between the two, and how many solves each judged converged.

Run: ``.venv/bin/python bench/bench_nmpc_solver.py [--steps 300] [--repeats 3]``
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from controllers.nmpc_solver import NmpcSolver, NmpcStructure, SolveResult
from patient_emulator.models.pd import NOMINAL_PD, bis_from_ce
from patient_emulator.models.pk import Covariates, Sex, continuous_matrices, zoh
from patient_emulator.models.spec import nominal_spec

KI = 0.02
FIRST_INTEGRATOR_STEP = 90
FIRST_INPUT = 1e-3


def shifted(u: np.ndarray) -> np.ndarray:
    """Drop the first input, repeat the last."""
    return np.vstack([u[1:], u[-1:]])


def timed_solve(solver: NmpcSolver, repeats: int, **kwargs) -> tuple[SolveResult, float, float]:
    """The result, the fastest wall time and the fastest process CPU time (s) of ``repeats``
    identical solves."""
    best_wall = best_cpu = np.inf
    result = None
    for _ in range(repeats):
        c0 = time.process_time()
        t0 = time.perf_counter()
        result = solver.solve(**kwargs)
        best_wall = min(best_wall, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    assert result is not None
    return result, best_wall, best_cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    structure = NmpcStructure()
    t0 = time.perf_counter()
    sqp = NmpcSolver(structure, method="sqp")
    t_sqp_init = time.perf_counter() - t0
    t0 = time.perf_counter()
    ipopt = NmpcSolver(structure, method="ipopt")
    t_ipopt_init = time.perf_counter() - t0
    state = "compiled" if sqp.compiled_here else "loaded from the cache"
    print(f"set-up: sqp {t_sqp_init:.3f} s ({state}: {sqp.library_path})")
    print(f"        ipopt {t_ipopt_init:.3f} s")

    spec = nominal_spec(Covariates(age_yr=35, height_cm=170, weight_kg=70, sex=Sex.FEMALE))
    ad_p, bd_p = zoh(*continuous_matrices(spec.pk_propofol), structure.ts_s)
    ad_r, bd_r = zoh(*continuous_matrices(spec.pk_remifentanil), structure.ts_s)
    matrices = {
        "ad_propofol": ad_p,
        "bd_propofol": bd_p,
        "ad_remifentanil": ad_r,
        "bd_remifentanil": bd_r,
    }
    theta = NOMINAL_PD.theta

    n = structure.horizon
    solvers = {"sqp": sqp, "ipopt": ipopt}
    times: dict[str, list[float]] = {"sqp": [], "ipopt": []}
    cpu_times: dict[str, list[float]] = {"sqp": [], "ipopt": []}
    iterations: dict[str, list[int]] = {"sqp": [], "ipopt": []}
    converged = {"sqp": 0, "ipopt": 0}
    inputs: dict[str, list[np.ndarray]] = {"sqp": [], "ipopt": []}
    problems: list[tuple[np.ndarray, float]] = []  # (x0, y_ref) met by the SQP's closed loop
    bis = float("nan")
    # Pass 1: the SQP drives the patient. Pass 2: IPOPT solves the same problems, each from
    # its own shifted previous solution. (Separate passes: each keeps its caches warm, as in
    # a controller that runs only one of them.)
    for name in ("sqp", "ipopt"):
        x = np.zeros(8)
        u_applied = np.array([FIRST_INPUT, FIRST_INPUT])
        warm = np.zeros((n, 2))
        y_ref = 50.0
        for k in range(args.steps):
            if name == "sqp":
                x[:4] = ad_p @ x[:4] + bd_p * u_applied[0]
                x[4:] = ad_r @ x[4:] + bd_r * u_applied[1]
                bis = float(bis_from_ce(x[3], x[7], *theta))
                problems.append((x.copy(), y_ref))
            x0, y_ref_k = problems[k]
            res, wall_s, cpu_s = timed_solve(
                solvers[name],
                args.repeats,
                theta=theta,
                x0=x0,
                y_ref=y_ref_k,
                u_warm=warm,
                **matrices,
            )
            times[name].append(wall_s)
            cpu_times[name].append(cpu_s)
            iterations[name].append(res.iterations)
            converged[name] += res.converged
            inputs[name].append(res.u)
            warm = shifted(res.u)
            u_applied = res.u[0]
            if name == "sqp" and k >= FIRST_INTEGRATOR_STEP:
                y_ref += KI * (50.0 - bis)
    max_diff = max(
        float(np.max(np.abs(a - b))) for a, b in zip(inputs["sqp"], inputs["ipopt"], strict=True)
    )

    print(
        f"{args.steps} closed-loop solves (fastest of {args.repeats} repeats each), "
        f"nominal patient, final BIS {bis:.2f}"
    )
    for label, table in (("wall time", times), ("process CPU time", cpu_times)):
        print(f"{label}:")
        for name in ("sqp", "ipopt"):
            t_ms = np.asarray(table[name]) * 1e3
            worst = int(np.argmax(t_ms))
            print(
                f"  {name:>5}: median {np.median(t_ms):8.3f} ms  max {np.max(t_ms):8.3f} ms "
                f"(step {worst}, {iterations[name][worst]} iterations)"
            )
        median_ratio = np.median(table["ipopt"]) / np.median(table["sqp"])
        max_ratio = np.max(table["ipopt"]) / np.max(table["sqp"])
        print(f"  ratio ipopt/sqp: median {median_ratio:.1f}x, max {max_ratio:.1f}x")
    for name in ("sqp", "ipopt"):
        it = np.asarray(iterations[name])
        print(
            f"{name:>5}: iterations median {np.median(it):.0f} max {np.max(it)}, "
            f"converged (KKT residual <= 1e-6) {converged[name]}/{args.steps}"
        )
    print(f"max |u_sqp - u_ipopt| over all solves: {max_diff:.2e}")


if __name__ == "__main__":
    main()
