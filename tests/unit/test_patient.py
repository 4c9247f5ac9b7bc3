"""Patient and PatientBatch: the step contract, input refusal, state exposure, and the batch's
identity with n single patients."""

from __future__ import annotations

import math

import numpy as np
import pytest

from patient_emulator.models.pd import BouillonParameters, bis, bis_from_ce
from patient_emulator.models.pk import REFERENCE_MAN, Covariates, Sex, discrete_matrices
from patient_emulator.models.spec import PatientSpec, nominal_spec
from patient_emulator.patient import Patient, PatientBatch

NOMINAL = nominal_spec(REFERENCE_MAN)


def test_initial_row_is_zero_state_and_e0() -> None:
    pd = BouillonParameters(e0=95.0, emax=90.0)
    p = Patient(nominal_spec(REFERENCE_MAN, pd=pd), ts_s=2.0)
    assert p.t_s == 0.0 and p.n_steps == 0
    assert p.bis == 95.0
    assert np.all(p.x_propofol_ug_ml == 0.0) and np.all(p.x_remifentanil_ng_ml == 0.0)
    assert p.x_propofol_ug_ml.shape == (4,)


def test_first_step_is_bd_times_rate_and_time_advances() -> None:
    p = Patient(NOMINAL, ts_s=2.0)
    bis = p.step(1.5, 0.25)
    ad, bd = discrete_matrices(NOMINAL.pk_propofol, 2.0)
    np.testing.assert_array_equal(p.x_propofol_ug_ml, bd * 1.5)
    np.testing.assert_array_equal(p.ad_propofol, ad)
    _, bd_r = discrete_matrices(NOMINAL.pk_remifentanil, 2.0)
    np.testing.assert_array_equal(p.x_remifentanil_ng_ml, bd_r * 0.25)
    assert p.cp_propofol_ug_ml == p.x_propofol_ug_ml[0]
    assert p.ce_propofol_ug_ml == p.x_propofol_ug_ml[3]
    assert p.cp_remifentanil_ng_ml == p.x_remifentanil_ng_ml[0]
    assert p.ce_remifentanil_ng_ml == p.x_remifentanil_ng_ml[3]
    assert bis == p.bis < 97.4
    assert p.t_s == 2.0 and p.n_steps == 1
    for _ in range(9):
        p.step(0.0, 0.0)
    assert p.t_s == 20.0


def test_plasma_after_one_second_matches_hand_value() -> None:
    """Over one second C1 rises almost linearly: u ts / V1, less what already left (first
    order in ts): u ts / V1 (1 - (k10 + k12 + k13) ts / 2)."""
    p = Patient(NOMINAL)
    p.step(2.0, 0.0)
    k = NOMINAL.pk_propofol
    k_out = (k.k10_per_min + k.k12_per_min + k.k13_per_min) / 60.0
    hand = 2.0 / k.v1_l * (1.0 - k_out / 2.0)
    assert p.cp_propofol_ug_ml == pytest.approx(hand, rel=1e-4)
    assert p.cp_remifentanil_ng_ml == 0.0


def test_scalar_surface_is_the_vectorised_one_bit_for_bit() -> None:
    # Patient takes its BIS from pd.bis (floats); it must be bis_from_ce's float exactly
    rng = np.random.default_rng(2)
    for _ in range(2000):
        pd = BouillonParameters(
            c50p_ug_ml=rng.uniform(1.0, 8.0),
            c50r_ng_ml=rng.uniform(5.0, 40.0),
            gamma=rng.uniform(1.0, 5.0),
            beta=rng.choice([0.0, rng.uniform(0.0, 3.0)]),
            e0=rng.uniform(80.0, 100.0),
            emax=rng.uniform(80.0, 100.0),
        )
        ce_p = np.float64(rng.uniform(0.0, 10.0) * (rng.random() < 0.9))
        ce_r = np.float64(rng.uniform(0.0, 30.0) * (rng.random() < 0.7))
        expected = bis_from_ce(
            ce_p, ce_r, pd.c50p_ug_ml, pd.c50r_ng_ml, pd.gamma, pd.beta, pd.e0, pd.emax
        )
        assert bis(pd, ce_p, ce_r) == float(expected)


def test_bis_disturbance_adds_to_bis_and_leaves_state_alone() -> None:
    a, b = Patient(NOMINAL), Patient(NOMINAL)
    for k in range(100):
        d = 5.0 * math.sin(k / 10.0)
        bis_a = a.step(1.0, 0.2)
        bis_b = b.step(1.0, 0.2, bis_disturbance=d)
        assert bis_b == pytest.approx(bis_a + d, abs=1e-12)
        np.testing.assert_array_equal(a.x_propofol_ug_ml, b.x_propofol_ug_ml)


@pytest.mark.parametrize(
    ("u_p", "u_r", "match"),
    [
        (-1.0, 0.0, r"^u_propofol_mg_s: -1.0 is negative"),
        (0.0, -0.001, r"^u_remifentanil_ug_s: -0.001 is negative"),
        (math.nan, 0.0, r"^u_propofol_mg_s: nan is not a finite rate"),
        (0.0, math.inf, r"^u_remifentanil_ug_s: inf is not a finite rate"),
    ],
)
def test_bad_rates_are_refused_and_state_is_unchanged(u_p: float, u_r: float, match: str) -> None:
    p = Patient(NOMINAL)
    p.step(1.0, 1.0)
    before = (p.x_propofol_ug_ml.copy(), p.x_remifentanil_ng_ml.copy(), p.t_s, p.bis)
    with pytest.raises(ValueError, match=match):
        p.step(u_p, u_r)
    np.testing.assert_array_equal(p.x_propofol_ug_ml, before[0])
    np.testing.assert_array_equal(p.x_remifentanil_ng_ml, before[1])
    assert (p.t_s, p.bis) == before[2:]


def test_non_finite_disturbance_is_refused() -> None:
    with pytest.raises(ValueError, match=r"^bis_disturbance: nan"):
        Patient(NOMINAL).step(0.0, 0.0, bis_disturbance=math.nan)


def test_bad_sampling_time_is_refused() -> None:
    with pytest.raises(ValueError, match=r"^ts_s: "):
        Patient(NOMINAL, ts_s=0.0)
    with pytest.raises(ValueError, match=r"^ts_s: "):
        PatientBatch([NOMINAL], ts_s=-1.0)


def test_exposed_arrays_are_read_only_snapshots() -> None:
    p = Patient(NOMINAL)
    p.step(1.0, 1.0)
    x = p.x_propofol_ug_ml
    with pytest.raises(ValueError):
        x[0] = 0.0
    with pytest.raises(ValueError):
        p.ad_propofol[0, 0] = 0.0
    with pytest.raises(ValueError):
        p.bd_remifentanil[0] = 0.0
    first = x.copy()
    p.step(1.0, 1.0)
    np.testing.assert_array_equal(x, first)  # the earlier snapshot did not move
    assert p.cp_propofol_ug_ml > first[0]


# --------------------------------------------------------------------------------------------
# PatientBatch
# --------------------------------------------------------------------------------------------


def _random_specs(n: int, seed: int) -> list[PatientSpec]:
    """Varied covariates, PK models, perturbed PK parameters, PD (incl. beta) and coupling."""
    rng = np.random.default_rng(seed)
    specs = []
    models_p = ["schnider", "marsh-modified", "eleveld", "schuttler", "marsh-initial"]
    while len(specs) < n:
        cov = Covariates(
            float(rng.integers(18, 70)),
            float(rng.integers(150, 190)),
            float(rng.integers(50, 75)),
            Sex.MALE if rng.random() < 0.5 else Sex.FEMALE,
        )
        pd = BouillonParameters(
            c50p_ug_ml=4.47 * math.exp(rng.normal(0, 0.18)),
            c50r_ng_ml=19.3 * math.exp(rng.normal(0, 0.5)),
            gamma=1.43 * math.exp(rng.normal(0, 0.3)),
            beta=float(rng.uniform(0.0, 1.0)),
        )
        spec = nominal_spec(
            cov,
            propofol_model=models_p[len(specs) % len(models_p)],
            remifentanil_model="minto" if rng.random() < 0.5 else "eleveld",
            pd=pd,
            coupling="legacy-transposed" if len(specs) % 7 == 3 else "exact",
        )
        factors = np.exp(rng.normal(0.0, 0.3, size=7))
        names = ["v1_l", "v2_l", "v3_l", "cl1_l_min", "cl2_l_min", "cl3_l_min", "ke0_per_min"]
        spec = PatientSpec(
            covariates=cov,
            pk_propofol=spec.pk_propofol.scaled(**dict(zip(names, factors, strict=True))),
            pk_remifentanil=spec.pk_remifentanil,
            pd=pd,
            coupling=spec.coupling,
            propofol_model=spec.propofol_model,
            remifentanil_model=spec.remifentanil_model,
        )
        specs.append(spec)
    return specs


@pytest.mark.parametrize("ts_s", [1.0, 2.0])
def test_batch_equals_single_patients(ts_s: float) -> None:
    n, steps = 40, 300
    specs = _random_specs(n, seed=11)
    batch = PatientBatch(specs, ts_s=ts_s)
    singles = [Patient(s, ts_s=ts_s) for s in specs]
    assert batch.n_patients == n
    np.testing.assert_array_equal(batch.bis, [p.bis for p in singles])
    for i, p in enumerate(singles):
        np.testing.assert_allclose(batch.ad_propofol[i], p.ad_propofol, rtol=1e-13, atol=1e-16)
        np.testing.assert_allclose(batch.bd_remifentanil[i], p.bd_remifentanil, rtol=1e-13)
    rng = np.random.default_rng(5)
    for _ in range(steps):
        u_p = rng.uniform(0.0, 4.0, n) * (rng.random(n) < 0.8)  # some exact zeros
        u_r = rng.uniform(0.0, 1.0, n)
        d = rng.normal(0.0, 3.0, n)
        bis = batch.step(u_p, u_r, d)
        expected = [p.step(u_p[i], u_r[i], d[i]) for i, p in enumerate(singles)]
        np.testing.assert_allclose(bis, expected, rtol=1e-12, atol=1e-12)
    assert batch.t_s == singles[0].t_s == steps * ts_s
    xp = np.array([p.x_propofol_ug_ml for p in singles])
    xr = np.array([p.x_remifentanil_ng_ml for p in singles])
    np.testing.assert_allclose(batch.x_propofol_ug_ml, xp, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(batch.x_remifentanil_ng_ml, xr, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(batch.cp_propofol_ug_ml, batch.x_propofol_ug_ml[:, 0])
    np.testing.assert_array_equal(batch.ce_propofol_ug_ml, batch.x_propofol_ug_ml[:, 3])
    np.testing.assert_array_equal(batch.cp_remifentanil_ng_ml, batch.x_remifentanil_ng_ml[:, 0])
    np.testing.assert_array_equal(batch.ce_remifentanil_ng_ml, batch.x_remifentanil_ng_ml[:, 3])
    # the patients really differ (a batch that mixed them up would not pass the above)
    assert np.ptp(batch.ce_propofol_ug_ml) > 0.5


def test_batch_broadcasts_scalar_rates() -> None:
    specs = _random_specs(5, seed=3)
    a, b = PatientBatch(specs), PatientBatch(specs)
    for _ in range(20):
        a.step(1.0, 0.3)
        b.step(np.full(5, 1.0), np.full(5, 0.3), np.zeros(5))
    np.testing.assert_array_equal(a.x_propofol_ug_ml, b.x_propofol_ug_ml)
    np.testing.assert_array_equal(a.bis, b.bis)


def test_batch_refuses_bad_input_naming_the_patient() -> None:
    batch = PatientBatch([NOMINAL] * 3)
    with pytest.raises(ValueError, match=r"^u_propofol_mg_s\[2\]: -0.5 is negative"):
        batch.step([1.0, 1.0, -0.5], 0.0)
    with pytest.raises(ValueError, match=r"^u_remifentanil_ug_s\[0\]: nan is not a finite rate"):
        batch.step(0.0, [math.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"^u_propofol_mg_s: -1.0 is negative"):
        batch.step(-1.0, 0.0)
    with pytest.raises(ValueError, match=r"^u_propofol_mg_s: expected a scalar or shape \(3,\)"):
        batch.step([1.0, 1.0], 0.0)
    with pytest.raises(ValueError, match=r"^bis_disturbance: "):
        batch.step(0.0, 0.0, [0.0, math.inf, 0.0])
    assert batch.n_steps == 0 and np.all(batch.x_propofol_ug_ml == 0.0)
    with pytest.raises(ValueError, match=r"^specs: at least one patient"):
        PatientBatch([])


def test_batch_arrays_are_read_only() -> None:
    batch = PatientBatch([NOMINAL] * 2)
    batch.step(1.0, 1.0)
    for arr in (batch.bis, batch.x_propofol_ug_ml, batch.ce_remifentanil_ng_ml, batch.ad_propofol):
        with pytest.raises(ValueError):
            arr.flat[0] = 0.0
