"""Speed of the patient model: one Patient.step, and a PatientBatch step of 500 patients, in
microseconds per patient-step, with the ratio against the baseline measured in the same run: a
plain Python loop stepping 500 Patient objects.

Run: ``.venv/bin/python bench/bench_patient.py``
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from patient_emulator.models.pk import CovariateError, Covariates, Sex
from patient_emulator.models.spec import PatientSpec, nominal_spec
from patient_emulator.patient import Patient, PatientBatch

N_PATIENTS = 500


def _population(n: int, seed: int = 0) -> list[PatientSpec]:
    """The study's covariate box (18..69 y, 150..189 cm, 50..99 kg), skipping patients beyond
    the James LBM limit."""
    rng = np.random.default_rng(seed)
    specs: list[PatientSpec] = []
    while len(specs) < n:
        cov = Covariates(
            float(rng.integers(18, 70)),
            float(rng.integers(150, 190)),
            float(rng.integers(50, 100)),
            Sex.MALE if rng.random() < 0.5 else Sex.FEMALE,
        )
        try:
            specs.append(nominal_spec(cov))
        except CovariateError:
            continue
    return specs


def _best_seconds(fn: Callable[[], object], repeats: int, number: int) -> float:
    """Best of ``repeats`` of the mean time of ``number`` calls (s per call)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, (time.perf_counter() - t0) / number)
    return best


def main() -> None:
    specs = _population(N_PATIENTS)
    rng = np.random.default_rng(1)
    u_p = rng.uniform(0.0, 2.0, N_PATIENTS)
    u_r = rng.uniform(0.0, 0.5, N_PATIENTS)
    u_p_list, u_r_list = u_p.tolist(), u_r.tolist()

    single = Patient(specs[0])
    t_single = _best_seconds(lambda: single.step(1.0, 0.2), repeats=5, number=20000)

    patients = [Patient(s) for s in specs]
    batch = PatientBatch(specs)
    # the batch and the loop do the same work: check it before timing it
    for _ in range(10):
        bis = batch.step(u_p, u_r)
        expected = [p.step(u_p_list[i], u_r_list[i]) for i, p in enumerate(patients)]
        np.testing.assert_allclose(bis, expected, rtol=1e-12, atol=1e-12)

    def loop() -> None:
        for i, p in enumerate(patients):
            p.step(u_p_list[i], u_r_list[i])

    t_loop = _best_seconds(loop, repeats=5, number=40) / N_PATIENTS

    t_batch = _best_seconds(lambda: batch.step(u_p, u_r), repeats=5, number=2000) / N_PATIENTS

    print(f"Patient.step, one patient:        {t_single * 1e6:8.3f} us per patient-step")
    print(f"baseline, loop of {N_PATIENTS} Patients:    {t_loop * 1e6:8.3f} us per patient-step")
    print(f"PatientBatch.step, {N_PATIENTS} patients:   {t_batch * 1e6:8.3f} us per patient-step")
    print(f"ratio baseline / batch:           {t_loop / t_batch:8.1f} (batch is that much faster)")
    print(f"ratio baseline / single:          {t_loop / t_single:8.2f}")


if __name__ == "__main__":
    main()
