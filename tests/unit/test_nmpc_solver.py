"""The NMPC solver against independent truths.

- An independent numpy implementation of the problem (PK by matrix products, BIS by
  ``patient_emulator.models.pd.bis_from_ce``, the cost of paper.md, its gradient by the chain rule,
  itself checked against central finite differences): the SQP solution satisfies the KKT
  conditions of the box-constrained problem, and its predicted BIS is that simulation.
- IPOPT at tolerance 1e-10 (a different algorithm, CasADi's own exact derivatives): the SQP
  matches it to 1e-6 in every input on representative situations.
"""

from __future__ import annotations

import math
import subprocess
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import controllers.nmpc_solver as nmpc_solver
from controllers.nmpc_solver import (
    KKT_TOLERANCE,
    NmpcInputError,
    NmpcSolver,
    NmpcStructure,
    SolveResult,
)
from patient_emulator.models.pd import NOMINAL_PD, bis_from_ce
from patient_emulator.models.pk import Covariates, Sex, continuous_matrices, zoh
from patient_emulator.models.spec import nominal_spec

STRUCTURE = NmpcStructure()
MMPC_STRUCTURE = NmpcStructure(r_weight=(10**0.55 * 10, 10**0.55 * 1), u_max=(6.67, 13.67))
SMALL = NmpcStructure(horizon=5)
# With the paper's weights the quartic term keeps the inputs far below u_max (at u_max it is
# ~3e6, the tracking term ~1e4); a pump limited to low rates makes the upper bounds active.
SATURATING = NmpcStructure(horizon=10, u_max=(0.2, 0.4))
N = STRUCTURE.horizon

# MMPC grid extremes (paper.md: nominal x exp(k w)).
C50P_GRID = (3.1154, 5.3543)
C50R_GRID = (1.9594, 41.3719)
GAMMA_GRID = (0.789, 1.9251)


@dataclass(frozen=True)
class Plant:
    ad_propofol: np.ndarray
    bd_propofol: np.ndarray
    ad_remifentanil: np.ndarray
    bd_remifentanil: np.ndarray

    @classmethod
    def of(cls, covariates: Covariates, ts_s: float = 2.0) -> Plant:
        spec = nominal_spec(covariates)
        ad_p, bd_p = zoh(*continuous_matrices(spec.pk_propofol), ts_s)
        ad_r, bd_r = zoh(*continuous_matrices(spec.pk_remifentanil), ts_s)
        return cls(ad_p, bd_p, ad_r, bd_r)

    def matrices(self) -> dict[str, np.ndarray]:
        return {
            "ad_propofol": self.ad_propofol,
            "bd_propofol": self.bd_propofol,
            "ad_remifentanil": self.ad_remifentanil,
            "bd_remifentanil": self.bd_remifentanil,
        }

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.concatenate(
            [
                self.ad_propofol @ x[:4] + self.bd_propofol * u[0],
                self.ad_remifentanil @ x[4:] + self.bd_remifentanil * u[1],
            ]
        )

    def state_after(self, u: tuple[float, float], steps: int) -> np.ndarray:
        x = np.zeros(8)
        for _ in range(steps):
            x = self.step(x, np.asarray(u))
        return x


WOMAN = Plant.of(Covariates(age_yr=35, height_cm=170, weight_kg=70, sex=Sex.FEMALE))
OLD_MAN = Plant.of(Covariates(age_yr=69, height_cm=160, weight_kg=55, sex=Sex.MALE))
NOMINAL_THETA = NOMINAL_PD.theta


# ---------------------------------------------------------------------------------------------
# The independent numpy implementation
# ---------------------------------------------------------------------------------------------


def simulate_bis(plant: Plant, theta, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
    x = np.asarray(x0, dtype=float)
    out = []
    for k in range(u.shape[0]):
        x = plant.step(x, u[k])
        out.append(float(bis_from_ce(x[3], x[7], theta[0], theta[1], theta[2])))
    return np.asarray(out)


def numpy_cost(structure, plant, theta, x0, y_ref, u) -> float:
    bis = simulate_bis(plant, theta, x0, u)
    q = u**2 @ np.asarray(structure.r_weight)
    return float(np.sum((y_ref - bis) ** 2) + np.sum(q**2))


def numpy_gradient(structure, plant, theta, x0, y_ref, u) -> np.ndarray:
    """Chain rule: dJ/du_{j,d} = sum_{k>=j} -2 r_k BIS'(I_k) h_d[k-j] / C50_d + 4 q_j R_d u_jd."""
    n = u.shape[0]
    c50 = np.array(theta[:2])
    gamma = theta[2]
    # Effect-site impulse responses h_d[m] = (A_d^m B_d)[3] (x_{k+1} gets A^(k-j) B u_j).
    h = np.zeros((2, n))
    for d, (a, b) in enumerate(
        ((plant.ad_propofol, plant.bd_propofol), (plant.ad_remifentanil, plant.bd_remifentanil))
    ):
        v = b.copy()
        for m in range(n):
            h[d, m] = v[3]
            v = a @ v
    x = np.asarray(x0, dtype=float)
    interaction = np.zeros(n)
    for k in range(n):
        x = plant.step(x, u[k])
        interaction[k] = x[3] / c50[0] + x[7] / c50[1]
    ig = interaction**gamma
    bis = NOMINAL_PD.e0 - NOMINAL_PD.emax * ig / (1 + ig)
    dbis_di = -NOMINAL_PD.emax * gamma * interaction ** (gamma - 1) / (1 + ig) ** 2
    r = y_ref - bis
    r_weight = np.asarray(structure.r_weight)
    q = u**2 @ r_weight
    grad = 4.0 * q[:, None] * r_weight[None, :] * u
    for j in range(n):
        for d in range(2):
            grad[j, d] += np.sum(-2.0 * r[j:] * dbis_di[j:] * h[d, : n - j] / c50[d])
    return grad


def assert_kkt(structure: NmpcStructure, g: np.ndarray, u: np.ndarray, tol: float) -> None:
    """KKT of min J s.t. 0 <= u <= u_max: g = lam_upper - lam_lower, lam >= 0, complementary."""
    u_max = np.broadcast_to(np.asarray(structure.u_max), u.shape)
    assert np.all(u >= 0.0) and np.all(u <= u_max), "bounds violated"
    projected = u - np.clip(u - g, 0.0, u_max)
    assert np.max(np.abs(projected)) <= tol, f"projected gradient {np.max(np.abs(projected))}"
    at_lower = u == 0.0
    at_upper = u == u_max
    assert np.all(g[at_lower] >= -tol), "negative multiplier of a lower bound"
    assert np.all(g[at_upper] <= tol), "negative multiplier of an upper bound"
    free = ~at_lower & ~at_upper & (u > tol) & (u < u_max - tol)
    assert np.all(np.abs(g[free]) <= tol), "stationarity violated on free inputs"


# ---------------------------------------------------------------------------------------------
# Fixtures
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sqp() -> NmpcSolver:
    return NmpcSolver(STRUCTURE, method="sqp")


@pytest.fixture(scope="module")
def ipopt() -> NmpcSolver:
    return NmpcSolver(STRUCTURE, method="ipopt")


def solve(solver: NmpcSolver, plant: Plant, theta, x0, y_ref, u_warm) -> SolveResult:
    return solver.solve(
        theta=theta, x0=x0, y_ref=y_ref, u_warm=np.asarray(u_warm, dtype=float), **plant.matrices()
    )


# Representative situations: (name, plant, theta, x0, y_ref, u_warm)
ZERO_WARM = np.zeros((N, 2))
MID_INDUCTION = WOMAN.state_after((0.5, 1.4), 30)  # 60 s of 0.5 mg/s and 1.4 ug/s: BIS 77
OVERDOSED = WOMAN.state_after((4.0, 10.0), 90)  # BIS far below 50
SITUATIONS = (
    [
        ("induction start x0=0", WOMAN, NOMINAL_THETA, np.zeros(8), 50.0, ZERO_WARM),
        (
            "after the first 1e-3 input",
            WOMAN,
            NOMINAL_THETA,
            WOMAN.state_after((1e-3, 1e-3), 1),
            50.0,
            ZERO_WARM,
        ),
        ("mid induction", WOMAN, NOMINAL_THETA, MID_INDUCTION, 50.0, np.ones((N, 2))),
        ("overdosed (inputs at 0)", WOMAN, NOMINAL_THETA, OVERDOSED, 50.0, np.ones((N, 2))),
        ("low reference y_ref 30", WOMAN, NOMINAL_THETA, np.zeros(8), 30.0, ZERO_WARM),
        ("old man, mid induction", OLD_MAN, NOMINAL_THETA, MID_INDUCTION, 45.0, ZERO_WARM),
    ]
    + [
        (f"theta {c50p}/{c50r}/{gamma}", WOMAN, (c50p, c50r, gamma), MID_INDUCTION, 50.0, ZERO_WARM)
        for c50p in C50P_GRID
        for c50r in C50R_GRID
        for gamma in GAMMA_GRID
    ]
    + [
        ("theta low corner x0=0", WOMAN, (3.1154, 1.9594, 0.789), np.zeros(8), 50.0, ZERO_WARM),
        ("theta high corner x0=0", WOMAN, (5.3543, 41.3719, 1.9251), np.zeros(8), 50.0, ZERO_WARM),
    ]
)


# ---------------------------------------------------------------------------------------------
# The numpy truth itself
# ---------------------------------------------------------------------------------------------


def test_numpy_gradient_matches_central_differences() -> None:
    rng = np.random.default_rng(7)
    u = rng.uniform(0.1, 1.0, size=(N, 2)) * np.asarray(STRUCTURE.u_max) * 0.3
    args = (STRUCTURE, WOMAN, NOMINAL_THETA, MID_INDUCTION, 50.0)
    g = numpy_gradient(*args, u)
    fd = np.zeros_like(u)
    step = 1e-6
    for idx in np.ndindex(u.shape):
        up, down = u.copy(), u.copy()
        up[idx] += step
        down[idx] -= step
        fd[idx] = (numpy_cost(*args, up) - numpy_cost(*args, down)) / (2 * step)
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-4)


# ---------------------------------------------------------------------------------------------
# Solutions
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("plant", "theta", "x0", "y_ref", "u_warm"),
    [s[1:] for s in SITUATIONS],
    ids=[s[0] for s in SITUATIONS],
)
def test_sqp_is_a_kkt_point_and_matches_ipopt(
    sqp: NmpcSolver, ipopt: NmpcSolver, plant, theta, x0, y_ref, u_warm
) -> None:
    res = solve(sqp, plant, theta, x0, y_ref, u_warm)
    ref = solve(ipopt, plant, theta, x0, y_ref, u_warm)
    assert res.converged, (res.status, res.kkt_residual)
    assert ref.converged, (ref.status, ref.kkt_residual)
    assert res.u.shape == (N, 2) and res.predicted_bis.shape == (N,)

    g = numpy_gradient(STRUCTURE, plant, theta, x0, y_ref, res.u)
    assert_kkt(STRUCTURE, g, res.u, tol=10 * KKT_TOLERANCE)
    np.testing.assert_allclose(res.u, ref.u, rtol=0, atol=1e-6)

    expected_bis = simulate_bis(plant, theta, x0, res.u)
    np.testing.assert_allclose(res.predicted_bis, expected_bis, rtol=0, atol=1e-9)
    expected_cost = numpy_cost(STRUCTURE, plant, theta, x0, y_ref, res.u)
    assert res.cost == pytest.approx(expected_cost, rel=1e-10)
    assert res.cost <= ref.cost * (1 + 1e-9)
    assert res.iterations >= 0 and res.solve_time_s > 0.0


@settings(max_examples=12, deadline=None, derandomize=True)
@given(
    age=st.integers(18, 69),
    height=st.integers(150, 189),
    weight=st.integers(50, 80),
    male=st.booleans(),
    log_theta=st.tuples(
        st.floats(-2 * 0.1805, 0.1805), st.floats(-3 * 0.7625, 0.7625), st.floats(-2 * 0.3, 0.3)
    ),
    rates=st.tuples(st.floats(0.0, 1.5), st.floats(0.0, 4.0)),
    steps=st.integers(0, 120),
    y_ref=st.floats(40.0, 60.0),
    warm_scale=st.sampled_from([0.0, 0.3, 1.0]),
)
def test_random_situations_match_ipopt(
    sqp: NmpcSolver,
    ipopt: NmpcSolver,
    age: int,
    height: int,
    weight: int,
    male: bool,
    log_theta: tuple[float, float, float],
    rates: tuple[float, float],
    steps: int,
    y_ref: float,
    warm_scale: float,
) -> None:
    """Patients of the study's population, PD over the MMPC grid's range, any history."""
    sex = Sex.MALE if male else Sex.FEMALE
    plant = Plant.of(Covariates(age_yr=age, height_cm=height, weight_kg=weight, sex=sex))
    theta = tuple(float(v * np.exp(w)) for v, w in zip(NOMINAL_THETA, log_theta, strict=True))
    x0 = plant.state_after(rates, steps)
    u_warm = np.full((N, 2), warm_scale)
    res = solve(sqp, plant, theta, x0, y_ref, u_warm)
    ref = solve(ipopt, plant, theta, x0, y_ref, u_warm)
    assert res.converged and ref.converged
    np.testing.assert_allclose(res.u, ref.u, rtol=0, atol=1e-6)
    g = numpy_gradient(STRUCTURE, plant, theta, x0, y_ref, res.u)
    assert_kkt(STRUCTURE, g, res.u, tol=10 * KKT_TOLERANCE)


def test_overdosed_solution_sits_on_the_lower_bounds(sqp: NmpcSolver) -> None:
    overdosed = solve(sqp, WOMAN, NOMINAL_THETA, OVERDOSED, 50.0, np.ones((N, 2)))
    assert np.all(overdosed.u[:5] < 1e-9)
    # a zero warm start is then already the answer (the start-of-induction rule stays out)
    again = solve(sqp, WOMAN, NOMINAL_THETA, OVERDOSED, 50.0, ZERO_WARM)
    assert again.converged and again.iterations <= 1
    np.testing.assert_allclose(again.u, overdosed.u, rtol=0, atol=1e-9)


@pytest.mark.parametrize(
    ("theta", "x0", "u_warm"),
    [
        (NOMINAL_THETA, np.zeros(8), np.zeros((10, 2))),
        (NOMINAL_THETA, MID_INDUCTION, np.ones((10, 2))),
        ((5.3543, 41.3719, 1.9251), MID_INDUCTION, np.zeros((10, 2))),
    ],
    ids=["nominal x0=0", "nominal mid induction", "high corner mid induction"],
)
def test_near_saturation_matches_ipopt(theta, x0: np.ndarray, u_warm: np.ndarray) -> None:
    sqp = NmpcSolver(SATURATING, method="sqp")
    ipopt = NmpcSolver(SATURATING, method="ipopt")
    res = solve(sqp, WOMAN, theta, x0, 50.0, u_warm)
    ref = solve(ipopt, WOMAN, theta, x0, 50.0, u_warm)
    assert res.converged and ref.converged
    u_max = np.asarray(SATURATING.u_max)
    assert np.any(res.u == u_max), "no upper bound active"
    np.testing.assert_allclose(res.u, ref.u, rtol=0, atol=1e-6)
    g = numpy_gradient(SATURATING, WOMAN, theta, x0, 50.0, res.u)
    assert_kkt(SATURATING, g, res.u, tol=10 * KKT_TOLERANCE)


def test_induction_start_does_not_stay_at_zero(sqp: NmpcSolver) -> None:
    """x0 = 0 and a zero warm start: U = 0 is a stationary point (a maximum), not the answer."""
    res = solve(sqp, WOMAN, NOMINAL_THETA, np.zeros(8), 50.0, ZERO_WARM)
    assert res.u[0, 0] > 0.1 and res.u[0, 1] > 0.1
    assert res.cost < numpy_cost(STRUCTURE, WOMAN, NOMINAL_THETA, np.zeros(8), 50.0, ZERO_WARM)


@pytest.mark.parametrize(
    ("x0", "u_warm"),
    [(np.zeros(8), ZERO_WARM), (MID_INDUCTION, np.ones((N, 2)))],
    ids=["x0=0", "mid induction"],
)
def test_mmpc_structure_matches_ipopt(x0: np.ndarray, u_warm: np.ndarray) -> None:
    sqp = NmpcSolver(MMPC_STRUCTURE, method="sqp")
    ipopt = NmpcSolver(MMPC_STRUCTURE, method="ipopt")
    theta = (3.1154, 41.3719, 1.43)
    res = solve(sqp, WOMAN, theta, x0, 50.0, u_warm)
    ref = solve(ipopt, WOMAN, theta, x0, 50.0, u_warm)
    assert res.converged and ref.converged
    assert np.max(res.u[:, 1]) <= 13.67
    np.testing.assert_allclose(res.u, ref.u, rtol=0, atol=1e-6)
    g = numpy_gradient(MMPC_STRUCTURE, WOMAN, theta, x0, 50.0, res.u)
    assert_kkt(MMPC_STRUCTURE, g, res.u, tol=10 * KKT_TOLERANCE)


# ---------------------------------------------------------------------------------------------
# Convergence judgement
# ---------------------------------------------------------------------------------------------


def test_truncated_solve_is_judged_not_converged() -> None:
    truncated = NmpcSolver(STRUCTURE, solver_options={"max_iter": 1})
    bad_start = np.tile(np.asarray(STRUCTURE.u_max), (N, 1))
    res = solve(truncated, WOMAN, NOMINAL_THETA, MID_INDUCTION, 50.0, bad_start)
    assert res.iterations <= 1
    assert not res.converged
    assert res.kkt_residual > KKT_TOLERANCE
    # and the residual is the projected gradient of the independent cost
    g = numpy_gradient(STRUCTURE, WOMAN, NOMINAL_THETA, MID_INDUCTION, 50.0, res.u)
    projected = np.max(np.abs(res.u - np.clip(res.u - g, 0.0, np.asarray(STRUCTURE.u_max))))
    assert res.kkt_residual == pytest.approx(projected, rel=1e-6)


def test_accurate_solve_is_converged_although_the_solver_reports_failure(
    sqp: NmpcSolver, ipopt: NmpcSolver
) -> None:
    ref = solve(ipopt, WOMAN, NOMINAL_THETA, MID_INDUCTION, 50.0, np.ones((N, 2)))
    # A tolerance nobody can meet: the method must stop on its iteration or line-search limit.
    impossible = NmpcSolver(STRUCTURE, solver_options={"tol": 0.0, "max_iter": 3})
    res = solve(impossible, WOMAN, NOMINAL_THETA, MID_INDUCTION, 50.0, ref.u)
    assert res.status in ("iteration limit", "line search failed")
    assert res.converged, res.kkt_residual
    np.testing.assert_allclose(res.u, ref.u, rtol=0, atol=1e-6)


def test_non_finite_output_is_never_converged(sqp: NmpcSolver) -> None:
    """Finite but absurd matrices overflow the prediction: the result must not be trusted."""
    matrices = WOMAN.matrices() | {"ad_propofol": np.eye(4) * 1e200}
    res = sqp.solve(
        theta=NOMINAL_THETA, x0=np.ones(8), y_ref=50.0, u_warm=np.ones((N, 2)), **matrices
    )
    assert not res.converged
    assert not (np.all(np.isfinite(res.predicted_bis)) and math.isfinite(res.cost))


# ---------------------------------------------------------------------------------------------
# Inputs refused before solving
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("field", "change", "match"),
    [
        ("x0", {"x0": np.array([0, 0, 0, np.nan, 0, 0, 0, 0])}, "x0: must be finite"),
        ("theta", {"theta": (4.47, math.inf, 1.43)}, "theta: must be finite"),
        ("y_ref", {"y_ref": math.nan}, "y_ref: must be finite"),
        ("theta>0", {"theta": (4.47, 19.3, 0.0)}, r"theta.gamma: must be > 0, got 0\.0"),
        ("u_warm", {"u_warm": np.full((N, 2), np.nan)}, "u_warm: must be finite"),
        ("u_warm shape", {"u_warm": np.zeros((N - 1, 2))}, r"u_warm: expected shape \(30, 2\)"),
        ("x0 shape", {"x0": np.zeros(4)}, r"x0: expected shape \(8,\), got \(4,\)"),
        ("matrix", {"ad_propofol": np.full((4, 4), np.inf)}, "ad_propofol: must be finite"),
    ],
)
def test_bad_inputs_are_refused_with_the_field_named(
    sqp: NmpcSolver, field: str, change: dict, match: str
) -> None:
    kwargs = {
        "theta": NOMINAL_THETA,
        "x0": MID_INDUCTION,
        "y_ref": 50.0,
        "u_warm": ZERO_WARM,
        **WOMAN.matrices(),
    } | change
    with pytest.raises(NmpcInputError, match=match):
        sqp.solve(**kwargs)


def _frozen_matrices(plant: Plant) -> dict[str, np.ndarray]:
    """The plant's arrays as controllers.ekf.InternalModel holds them: read-only copies."""
    out = {}
    for name, value in plant.matrices().items():
        arr = np.array(value, dtype=float)
        arr.flags.writeable = False
        out[name] = arr
    return out


def test_the_kept_pk_part_follows_the_model(sqp: NmpcSolver) -> None:
    """The solver keeps the packed PK of frozen arrays between calls: another model, or a
    writeable array changed in place, is packed again (results as a fresh solve's)."""
    fresh = NmpcSolver(STRUCTURE, method="sqp")
    woman, man = _frozen_matrices(WOMAN), _frozen_matrices(OLD_MAN)
    args = {"theta": NOMINAL_THETA, "x0": MID_INDUCTION, "y_ref": 50.0, "u_warm": ZERO_WARM}
    sqp.solve(**args, **woman)  # packs and keeps the woman's PK
    after_woman = sqp.solve(**args, **man)
    fresh_man = fresh.solve(**args, **man)
    np.testing.assert_array_equal(after_woman.u, fresh_man.u)
    assert not np.array_equal(after_woman.u, fresh.solve(**args, **woman).u)
    # a writeable array is never trusted to stay the same
    ad = np.array(WOMAN.ad_propofol)
    mutable = {**woman, "ad_propofol": ad}
    sqp.solve(**args, **mutable)
    ad[:] = OLD_MAN.ad_propofol
    changed = sqp.solve(**args, **mutable)
    np.testing.assert_array_equal(
        changed.u, fresh.solve(**args, **{**woman, "ad_propofol": OLD_MAN.ad_propofol}).u
    )


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"x0": np.array([0, 0, 0, np.nan, 0, 0, 0, 0])}, "x0: must be finite"),
        ({"theta": (4.47, math.inf, 1.43)}, "theta: must be finite"),
        ({"theta": (4.47, 19.3, -1.0)}, r"theta.gamma: must be > 0, got -1\.0"),
        ({"theta": (4.47, 19.3)}, r"theta: expected shape \(3,\), got \(2,\)"),
        ({"y_ref": math.nan}, "y_ref: must be finite"),
        ({"x0": np.zeros(4)}, r"x0: expected shape \(8,\), got \(4,\)"),
    ],
)
def test_bad_inputs_are_refused_with_the_pk_part_kept(change: dict, match: str) -> None:
    """Refused as on the first call when the PK part is the kept one, and a refused call does
    not leave the next good one with a half-written parameter vector."""
    solver = NmpcSolver(STRUCTURE, method="sqp")
    woman = _frozen_matrices(WOMAN)
    args = {"theta": NOMINAL_THETA, "x0": MID_INDUCTION, "y_ref": 50.0, "u_warm": ZERO_WARM}
    first = solver.solve(**args, **woman)
    with pytest.raises(NmpcInputError, match=match):
        solver.solve(**(args | change), **woman)
    again = solver.solve(**args, **woman)
    np.testing.assert_array_equal(again.u, first.u)
    assert again.converged


def test_structure_is_validated() -> None:
    with pytest.raises(ValueError, match="horizon"):
        NmpcStructure(horizon=0)
    with pytest.raises(ValueError, match="r_weight"):
        NmpcStructure(r_weight=(1.0, -1.0))
    with pytest.raises(ValueError, match="u_max"):
        NmpcStructure(u_max=(6.67, math.nan))
    with pytest.raises(ValueError, match="method"):
        NmpcSolver(SMALL, method="bfgs")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"\['tol_du'\] are not options of the 'sqp' method"):
        NmpcSolver(SMALL, solver_options={"tol_du": 1e-8})


@pytest.mark.parametrize("structure", [STRUCTURE, MMPC_STRUCTURE, SATURATING], ids=str)
def test_the_compiled_hessian_is_the_symbolic_one(structure: NmpcStructure) -> None:
    """The method assembles the Hessian in C from the impulse responses and weights; it must
    be the symbolic Gauss-Newton + input-term Hessian that sqpmethod is given."""
    import ctypes

    solver = NmpcSolver(structure)
    assert solver._native is not None
    sym = nmpc_solver._symbolic(structure)
    symbolic = nmpc_solver.ca.Function("h", [sym.w, sym.p], [sym.hessian])
    rng = np.random.default_rng(7)
    n = structure.horizon
    for theta, x0 in ((NOMINAL_THETA, MID_INDUCTION), ((5.3, 41.0, 0.8), OVERDOSED)):
        solver._pack((*WOMAN.matrices().values(), theta, x0, 50.0))
        for _ in range(3):
            u = rng.uniform(0.0, 1.0, (n, 2)) * np.asarray(structure.u_max)
            u = u.reshape(-1).copy()
            h = np.zeros((2 * n, 2 * n))
            weights = np.asarray(structure.r_weight, dtype=float)
            work = solver._native.work
            solver._native.lib.tiva_nmpc_hessian(
                *(ctypes.c_void_p(a.ctypes.data) for a in (u, solver._p, weights)),
                nmpc_solver.HESSIAN_REGULARISATION,
                *(ctypes.c_void_p(a.ctypes.data) for a in (h, work)),
            )
            expected = np.asarray(symbolic(u, solver._p))
            np.testing.assert_allclose(h, expected, rtol=1e-12, atol=1e-12 * np.abs(expected).max())
            assert np.array_equal(h, h.T)


# ---------------------------------------------------------------------------------------------
# Compilation cache and fallback
# ---------------------------------------------------------------------------------------------


def test_second_solver_loads_the_cached_library(tmp_path) -> None:
    first = NmpcSolver(SMALL, cache_dir=tmp_path)
    assert first.compiled_here
    assert first.library_path is not None and first.library_path.parent == tmp_path
    mtime = first.library_path.stat().st_mtime_ns
    second = NmpcSolver(SMALL, cache_dir=tmp_path)
    assert not second.compiled_here
    assert second.library_path == first.library_path
    assert first.library_path.stat().st_mtime_ns == mtime
    assert list(tmp_path.glob("*.so")) == [first.library_path]
    # another structure is another library
    other = NmpcSolver(NmpcStructure(horizon=5, u_max=(6.67, 13.67)), cache_dir=tmp_path)
    assert other.compiled_here and other.library_path != first.library_path

    args = (WOMAN, NOMINAL_THETA, MID_INDUCTION, 50.0, np.zeros((5, 2)))
    a, b = solve(first, *args), solve(second, *args)
    assert a.converged
    np.testing.assert_array_equal(a.u, b.u)


def test_processes_starting_together_compile_once(tmp_path) -> None:
    script = (
        "import sys\n"
        "from pathlib import Path\n"
        "from controllers.nmpc_solver import NmpcSolver, NmpcStructure\n"
        "s = NmpcSolver(NmpcStructure(horizon=4), cache_dir=Path(sys.argv[1]))\n"
        "print(s.compiled_here)\n"
    )
    root = Path(nmpc_solver.__file__).resolve().parents[1]
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", script, str(tmp_path)],
            cwd=root,
            stdout=subprocess.PIPE,
            text=True,
        )
        for _ in range(2)
    ]
    outputs = sorted(p.communicate(timeout=300)[0].strip() for p in procs)
    assert [p.returncode for p in procs] == [0, 0]
    assert outputs == ["False", "True"]
    assert len(list(tmp_path.glob("*.so"))) == 1


def test_an_unloadable_cached_library_is_rebuilt(tmp_path) -> None:
    # (written before any solver maps the file: overwriting a mapped library in place is
    # what the atomic replace of the compiler step avoids)
    library = tmp_path / f"nmpc_{nmpc_solver._cache_key(SMALL)}.so"
    library.write_bytes(b"not a shared library")
    with pytest.warns(RuntimeWarning, match="cannot load"):
        rebuilt = NmpcSolver(SMALL, cache_dir=tmp_path)
    assert rebuilt.compiled_here and rebuilt.library_path == library
    res = solve(rebuilt, WOMAN, NOMINAL_THETA, MID_INDUCTION, 50.0, np.zeros((5, 2)))
    assert res.converged


def test_without_a_compiler_it_warns_and_still_solves(tmp_path, monkeypatch) -> None:
    compiled = NmpcSolver(SMALL, cache_dir=tmp_path / "compiled")
    monkeypatch.setattr(nmpc_solver.shutil, "which", lambda *_args, **_kw: None)
    with pytest.warns(RuntimeWarning, match="no C compiler"):
        fallback = NmpcSolver(SMALL, cache_dir=tmp_path / "fallback")
    assert fallback.library_path is None and not fallback.compiled_here
    assert not (tmp_path / "fallback").exists() or not any((tmp_path / "fallback").iterdir())
    args = (WOMAN, NOMINAL_THETA, MID_INDUCTION, 50.0, np.zeros((5, 2)))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        a, b = solve(compiled, *args), solve(fallback, *args)
    assert a.converged and b.converged
    # two methods (the compiled one, sqpmethod with DAQP), each stopped at a KKT residual of
    # 1e-7: the same minimiser to within that
    np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-7)
