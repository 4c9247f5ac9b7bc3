"""Benchmark of session logging: the per-step cost of the rerun recorder against the MMPC step.

In one run:

1. the MMPC (``make_controller("mmpc", ...)``, default preset and solver) induces a nominal
   patient (35 y, 170 cm, 70 kg, female) for ``--mmpc-steps`` steps of 2 s; the time of each
   ``controller.step`` is measured with the monotonic clock (the first ``--warmup`` steps left
   out) and its diagnostics are kept: 45 criterion values and the predicted BIS over the horizon;
2. those diagnostics are logged, cycled for ``--log-steps`` controller steps, through
   ``SessionRecorder.log_controller_output`` into an ``.rrd`` in a temporary folder, batched
   (``send_columns`` every ``--flush-every`` steps) and unbatched (one ``log`` per scalar), and
   the emulator side's ``log_emulator_step`` the same way. The loop time includes the periodic
   flushes; the close (final flush, footer) is reported apart.

Prints the per-step logging cost in microseconds, batched and unbatched side by side, their
ratio, and each as a fraction of the median MMPC step measured in step 1.

Run: ``.venv/bin/python bench/bench_recording.py [--mmpc-steps 40] [--log-steps 3000]``
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from bridge.recording import DEFAULT_FLUSH_EVERY_STEPS, RecordingOptions, SessionRecorder
from controllers.base import Diagnostics
from controllers.registry import make_controller
from patient_emulator.models.pk import Covariates, Sex
from patient_emulator.models.spec import nominal_spec
from patient_emulator.patient import Patient
from protocols import PumpState


def mmpc_steps(n: int, warmup: int) -> tuple[np.ndarray, list[tuple[Diagnostics, float, float]]]:
    """Step times (s, after the warm-up) and (diagnostics, rates) of an MMPC induction."""
    spec = nominal_spec(Covariates(age_yr=35, height_cm=170, weight_kg=70, sex=Sex.FEMALE))
    controller = make_controller("mmpc", spec)
    patient = Patient(spec, ts_s=controller.ts_s)
    rates = controller.first_rates
    times, outputs = [], []
    for k in range(n):
        bis = patient.step(rates.propofol_mg_s, rates.remifentanil_ug_s)
        t0 = time.perf_counter()
        out = controller.step(bis, (k + 1) * controller.ts_s)
        times.append(time.perf_counter() - t0)
        rates = out.rates
        outputs.append((out.diagnostics, rates.propofol_mg_s, rates.remifentanil_ug_s))
    return np.array(times[warmup:]), outputs


def timed(
    log: Callable[[SessionRecorder, int], None], steps: int, batched: bool, flush_every: int
) -> tuple[float, float]:
    """(mean loop time per step, close time), s."""
    with tempfile.TemporaryDirectory() as folder:
        options = RecordingOptions(batched=batched, flush_every_steps=flush_every)
        rec = SessionRecorder(Path(folder), "controller", options)
        log(rec, 0)  # first row: series styles, buffers
        t0 = time.perf_counter()
        for k in range(1, steps + 1):
            log(rec, k)
        loop_s = time.perf_counter() - t0
        t1 = time.perf_counter()
        rec.close()
        return loop_s / steps, time.perf_counter() - t1


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mmpc-steps", type=int, default=40)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--log-steps", type=int, default=3000)
    parser.add_argument("--flush-every", type=int, default=DEFAULT_FLUSH_EVERY_STEPS)
    args = parser.parse_args()

    step_s, outputs = mmpc_steps(args.mmpc_steps, args.warmup)
    mmpc_median = float(np.median(step_s))
    d0 = outputs[-1][0]
    n_crit = len(d0.criterion or ())
    n_pred = len(d0.predicted_bis or ())
    ts = 2.0

    def controller_step(rec: SessionRecorder, k: int) -> None:
        d, up, ur = outputs[k % len(outputs)]
        rec.log_controller_output(
            k * ts,
            d,
            propofol_mg_s=up,
            remifentanil_ug_s=ur,
            propofol_ml_h=up * 180.0,
            remifentanil_ml_h=ur * 72.0,
        )

    def emulator_step(rec: SessionRecorder, k: int) -> None:
        rec.log_emulator_step(
            k * 1.0,
            bis_true=50.0 + k % 7,
            ce_propofol_ug_ml=3.1,
            cp_propofol_ug_ml=3.5,
            ce_remifentanil_ng_ml=2.0,
            cp_remifentanil_ng_ml=2.4,
            theta_true=(4.47, 19.3, 1.43),
            delivered_propofol_mg_s=0.1,
            delivered_remifentanil_ug_s=0.05,
            delivered_propofol_ml_h=18.0,
            delivered_remifentanil_ml_h=3.6,
            propofol_state=PumpState.INFUSING,
            remifentanil_state=PumpState.INFUSING,
            propofol_alarms=0,
            remifentanil_alarms=0,
            monitor_bis=50.1,
            sqi_pct=95.0,
            bis_valid=True,
            propofol_volume_infused_ml=k * 5e-3,
            remifentanil_volume_infused_ml=k * 1e-3,
        )

    print(
        f"MMPC step (baseline, same run): median {mmpc_median * 1e6:,.0f} us over "
        f"{len(step_s)} steps (max {step_s.max() * 1e6:,.0f} us); "
        f"criterion {n_crit} values, predicted BIS {n_pred} points"
    )
    print(f"{'logging per step':40s} {'batched':>12s} {'unbatched':>12s} {'unb./bat.':>10s}")
    for name, log in (
        ("controller step (log_controller_output)", controller_step),
        ("emulator step (log_emulator_step)", emulator_step),
    ):
        b_step, b_close = timed(log, args.log_steps, True, args.flush_every)
        u_step, u_close = timed(log, args.log_steps, False, args.flush_every)
        print(f"{name:40s} {b_step * 1e6:10.1f} us {u_step * 1e6:10.1f} us {u_step / b_step:9.2f}x")
        print(
            f"{'  as a fraction of the MMPC step':40s} {b_step / mmpc_median:12.2%} "
            f"{u_step / mmpc_median:12.2%}"
        )
        print(
            f"{'  close (final flush, footer)':40s} {b_close * 1e3:10.1f} ms "
            f"{u_close * 1e3:10.1f} ms"
        )
    print(f"({args.log_steps} steps each, flush every {args.flush_every} steps when batched)")


if __name__ == "__main__":
    main()
