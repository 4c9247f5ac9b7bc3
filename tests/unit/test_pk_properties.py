"""Properties of the PK/PD models that hold whatever the parameters: mass balance, steady state,
the semigroup property of the exact ZOH, monotonicity of the BIS surface, covariate validity."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.integrate
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from patient_emulator.models.pd import BouillonParameters, bis_from_ce
from patient_emulator.models.pk import (
    PROPOFOL_MODELS,
    REFERENCE_MAN,
    REMIFENTANIL_MODELS,
    CovariateError,
    Covariates,
    Drug,
    PKModel,
    PKParameters,
    Sex,
    continuous_matrices,
    discrete_matrices,
)
from patient_emulator.models.spec import nominal_spec

ALL_MODELS: list[PKModel] = [*PROPOFOL_MODELS.values(), *REMIFENTANIL_MODELS.values()]
MODEL_IDS = [f"{m.drug.value}-{m.name}" for m in ALL_MODELS]
PATIENTS = [
    REFERENCE_MAN,
    Covariates(70.0, 160.0, 55.0, Sex.FEMALE),
    Covariates(20.0, 190.0, 100.0, Sex.MALE),
    Covariates(55.0, 175.0, 80.0, Sex.FEMALE),
]


@st.composite
def covariates(draw: st.DrawFn) -> Covariates:
    """The study's population box (18..69 y, 150..189 cm, 50..99 kg), continuous."""
    return Covariates(
        draw(st.floats(18.0, 69.0)),
        draw(st.floats(150.0, 189.0)),
        draw(st.floats(50.0, 99.0)),
        draw(st.sampled_from(list(Sex))),
    )


def _params(model: PKModel, cov: Covariates) -> PKParameters:
    try:
        return model.parameters(cov)
    except CovariateError:
        assume(False)  # e.g. beyond the James LBM limit: tested separately below
        raise


def _volumes(p: PKParameters) -> np.ndarray:
    return np.array([p.v1_l, p.v2_l, p.v3_l])


# --------------------------------------------------------------------------------------------
# Mass balance: d/dt (V1 C1 + V2 C2 + V3 C3) = u - CL1 C1
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("model", ALL_MODELS, ids=MODEL_IDS)
@settings(max_examples=40, deadline=None)
@given(cov=covariates())
def test_continuous_model_conserves_mass(model: PKModel, cov: Covariates) -> None:
    p = _params(model, cov)
    A, B = continuous_matrices(p)
    V = _volumes(p)
    # for every state x and rate u: V . (A x + B u)[:3] = u - CL1/60 C1, i.e. row by row
    np.testing.assert_allclose(V @ A[:3], [-p.cl1_l_min / 60.0, 0.0, 0.0, 0.0], atol=1e-15)
    assert V @ B[:3] == pytest.approx(1.0, rel=1e-14)


def test_legacy_transposed_coupling_does_not_conserve_mass() -> None:
    """The replication preset's defect is visible to the same check (so the check can fail)."""
    p = PROPOFOL_MODELS["schnider"].parameters(REFERENCE_MAN)
    A, _ = continuous_matrices(p, coupling="legacy-transposed")
    residual = _volumes(p) @ A[:3] - np.array([-p.cl1_l_min / 60.0, 0.0, 0.0, 0.0])
    assert np.max(np.abs(residual)) > 1e-3


def _ode_mass_and_clearance(
    p: PKParameters, segments: list[tuple[float, float]]
) -> tuple[np.ndarray, np.ndarray]:
    """solve_ivp (DOP853) of C1..C3 plus q = integral of C1 dt, at every whole second."""
    A, B = continuous_matrices(p)
    A3, B3 = A[:3, :3], B[:3]
    y = np.zeros(4)
    out_t, out_y = [0.0], [y.copy()]
    t0 = 0.0
    for duration_s, u in segments:
        t_eval = np.arange(t0 + 1.0, t0 + duration_s + 0.5)

        def rhs(_t: float, z: np.ndarray, u: float = u) -> np.ndarray:
            return np.append(A3 @ z[:3] + B3 * u, z[0])

        sol = scipy.integrate.solve_ivp(
            rhs, (t0, t0 + duration_s), y, method="DOP853", t_eval=t_eval, rtol=1e-12, atol=1e-14
        )
        assert sol.success
        out_t.extend(sol.t)
        out_y.extend(sol.y.T)
        y, t0 = sol.y[:, -1], t0 + duration_s
    return np.array(out_t), np.array(out_y)


@pytest.mark.parametrize("model", ALL_MODELS, ids=MODEL_IDS)
def test_discrete_trajectory_mass_balance_against_the_integral(model: PKModel) -> None:
    cov = PATIENTS[1]
    p = model.parameters(cov)
    segments = [(60.0, 2.0), (540.0, 0.1)]  # (duration s, rate per s)
    u = np.concatenate([np.full(int(d), r) for d, r in segments])
    Ad, Bd = discrete_matrices(p, 1.0)
    x = np.zeros(4)
    mass = [0.0]
    for uk in u:
        x = Ad @ x + Bd * uk
        mass.append(_volumes(p) @ x[:3])
    t, ode = _ode_mass_and_clearance(p, segments)
    assert len(t) == len(mass) == 601
    dose = np.concatenate([[0.0], np.cumsum(u)])  # rate x 1 s
    expected = dose - p.cl1_l_min / 60.0 * ode[:, 3]
    np.testing.assert_allclose(mass, expected, rtol=1e-8, atol=1e-12)
    # and the discrete states are the ODE's states at the sample times
    np.testing.assert_allclose(x[:3], ode[-1, :3], rtol=1e-8)
    # the eliminated amount is a real part of the balance (the check is not vacuous)
    assert p.cl1_l_min / 60.0 * ode[-1, 3] > 0.05 * dose[-1]


# --------------------------------------------------------------------------------------------
# Steady state and ZOH
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("model", ALL_MODELS, ids=MODEL_IDS)
@pytest.mark.parametrize("cov", PATIENTS, ids=["p1", "p2", "p3", "p4"])
def test_discrete_steady_state_is_the_continuous_one(model: PKModel, cov: Covariates) -> None:
    p = model.parameters(cov)
    A, B = continuous_matrices(p)
    u = 0.37
    x_cont = -np.linalg.solve(A, B * u)
    # by hand: at steady state every compartment is at u / CL1 (CL1 in L/s)
    np.testing.assert_allclose(x_cont, np.full(4, u / (p.cl1_l_min / 60.0)), rtol=1e-12)
    for ts_s in (1.0, 2.0, 5.0):
        Ad, Bd = discrete_matrices(p, ts_s)
        x_disc = np.linalg.solve(np.eye(4) - Ad, Bd * u)
        np.testing.assert_allclose(x_disc, x_cont, rtol=1e-9)
        np.testing.assert_allclose(Ad @ x_disc + Bd * u, x_disc, rtol=1e-12)


@pytest.mark.parametrize("model", ALL_MODELS, ids=MODEL_IDS)
@pytest.mark.parametrize("coupling", ["exact", "legacy-transposed"])
def test_zoh_at_ts2_is_two_steps_at_ts1(model: PKModel, coupling: str) -> None:
    p = model.parameters(PATIENTS[2])
    Ad1, Bd1 = discrete_matrices(p, 1.0, coupling)  # type: ignore[arg-type]
    Ad2, Bd2 = discrete_matrices(p, 2.0, coupling)  # type: ignore[arg-type]
    np.testing.assert_allclose(Ad2, Ad1 @ Ad1, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(Bd2, Ad1 @ Bd1 + Bd1, rtol=1e-12, atol=1e-15)


def test_patient_at_ts2_equals_every_other_step_at_ts1() -> None:
    from patient_emulator.patient import Patient

    spec = nominal_spec(PATIENTS[3], "eleveld", "eleveld")
    p1, p2 = Patient(spec, ts_s=1.0), Patient(spec, ts_s=2.0)
    rng = np.random.default_rng(7)
    for _ in range(150):
        u_p, u_r = rng.uniform(0.0, 3.0), rng.uniform(0.0, 1.0)
        p1.step(u_p, u_r)
        p1.step(u_p, u_r)
        bis2 = p2.step(u_p, u_r)
        assert p1.t_s == p2.t_s
        np.testing.assert_allclose(p2.x_propofol_ug_ml, p1.x_propofol_ug_ml, rtol=1e-12)
        np.testing.assert_allclose(p2.x_remifentanil_ng_ml, p1.x_remifentanil_ng_ml, rtol=1e-12)
        assert bis2 == pytest.approx(p1.bis, rel=1e-12)


# --------------------------------------------------------------------------------------------
# The Bouillon surface is strictly decreasing in each concentration
# --------------------------------------------------------------------------------------------


@st.composite
def bouillon(draw: st.DrawFn) -> BouillonParameters:
    e0 = draw(st.floats(80.0, 100.0))
    return BouillonParameters(
        c50p_ug_ml=draw(st.floats(2.0, 8.0)),
        c50r_ng_ml=draw(st.floats(5.0, 40.0)),
        gamma=draw(st.floats(1.0, 5.0)),
        # dI/dUp has the sign of Up^2 + 2(1-beta) Up Ur + (1+beta) Ur^2: positive iff beta < 3
        beta=draw(st.floats(0.0, 2.9)),
        e0=e0,
        emax=draw(st.floats(50.0, e0)),
    )


def _bis(pd: BouillonParameters, ce_p: float, ce_r: float) -> float:
    return float(
        bis_from_ce(ce_p, ce_r, pd.c50p_ug_ml, pd.c50r_ng_ml, pd.gamma, pd.beta, pd.e0, pd.emax)
    )


@settings(max_examples=300, deadline=None)
@given(
    pd=bouillon(),
    ce_p=st.floats(0.1, 20.0),
    ce_r=st.one_of(st.just(0.0), st.floats(0.5, 60.0)),
    factor=st.floats(1.01, 3.0),
)
def test_bis_strictly_decreasing_in_propofol(
    pd: BouillonParameters, ce_p: float, ce_r: float, factor: float
) -> None:
    assert _bis(pd, ce_p * factor, ce_r) < _bis(pd, ce_p, ce_r)


@settings(max_examples=300, deadline=None)
@given(
    pd=bouillon(),
    ce_p=st.one_of(st.just(0.0), st.floats(0.1, 20.0)),
    ce_r=st.floats(0.5, 60.0),
    factor=st.floats(1.01, 3.0),
)
def test_bis_strictly_decreasing_in_remifentanil(
    pd: BouillonParameters, ce_p: float, ce_r: float, factor: float
) -> None:
    assert _bis(pd, ce_p, ce_r * factor) < _bis(pd, ce_p, ce_r)


def test_bis_not_monotone_beyond_beta_3() -> None:
    """The bound above is real: at beta = 3.5, Up = 2.5, Ur = 1 more propofol raises BIS."""
    pd = BouillonParameters(c50p_ug_ml=1.0, c50r_ng_ml=1.0, beta=3.5)
    assert _bis(pd, 2.6, 1.0) > _bis(pd, 2.5, 1.0)


def test_bis_hand_values() -> None:
    pd = BouillonParameters()
    assert _bis(pd, 0.0, 0.0) == 97.4
    # Up = 1, Ur = 0: I = 1/(1 - 0) = 1 (beta 0), BIS = E0 - Emax / 2
    assert _bis(pd, 4.47, 0.0) == pytest.approx(97.4 / 2.0, rel=1e-6)
    # Up = Ur = 0.5 at beta 0: I = 1 again (additive)
    assert _bis(pd, 4.47 / 2, 19.3 / 2) == pytest.approx(97.4 / 2.0, rel=1e-6)


# --------------------------------------------------------------------------------------------
# Covariates outside a model's validity
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("model", ALL_MODELS, ids=MODEL_IDS)
def test_covariates_outside_validity_name_the_field(model: PKModel) -> None:
    assert model.validity  # every model declares its envelope
    for v in model.validity:
        for value in (v.low - 1.0, v.high + 1.0):
            cov = Covariates(
                **{
                    "age_yr": REFERENCE_MAN.age_yr,
                    "height_cm": REFERENCE_MAN.height_cm,
                    "weight_kg": 60.0,
                    "sex": Sex.MALE,
                    v.field: value,
                }
            )
            with pytest.raises(CovariateError) as info:
                model.parameters(cov)
            message = str(info.value)
            assert message.startswith(f"{v.field}: ")
            assert repr(value) in message and model.name in message
        # the limits themselves are inside
        model.check(Covariates(**{**_ref_kwargs(), v.field: v.low}))


def _ref_kwargs() -> dict[str, object]:
    return {"age_yr": 35.0, "height_cm": 170.0, "weight_kg": 60.0, "sex": Sex.MALE}


@pytest.mark.parametrize("model_name", ["schnider", "minto"])
def test_james_lbm_limit_is_refused(model_name: str) -> None:
    drug = Drug.PROPOFOL if model_name == "schnider" else Drug.REMIFENTANIL
    cov = Covariates(40.0, 150.0, 120.0, Sex.FEMALE)  # James LBM peaks at 81.3 kg here
    with pytest.raises(CovariateError, match=r"^weight_kg: 120.0 kg exceeds 81.3 kg"):
        nominal_spec(
            cov,
            propofol_model=model_name if drug is Drug.PROPOFOL else "eleveld",
            remifentanil_model=model_name if drug is Drug.REMIFENTANIL else "eleveld",
        )
