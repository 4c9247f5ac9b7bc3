"""EKF + NMPC controller: the step sequence (warm starts, integrator, first rates) with a
recording fake solver, the fallback on an injected failing solver, invalid measurements, the
factory and presets, and a closed loop with the real solver on a nominal patient."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from controllers.base import EventKind, Fallback, Rates
from controllers.ekf import BatchedEkf, internal_model
from controllers.mmpc import MmpcController
from controllers.nmpc import NmpcController, ReferenceIntegrator
from controllers.nmpc_solver import NmpcStructure, SolveResult
from controllers.pid import PidController
from controllers.presets import CORRECTED_PRESET, LEGACY_PRESET, get_preset
from controllers.registry import make_controller
from patient_emulator.models.pk import Covariates, Sex
from patient_emulator.models.spec import nominal_spec
from patient_emulator.patient import Patient
from tiva_hil.metrics import induction_metrics

COV = Covariates(age_yr=52.0, height_cm=168.0, weight_kg=72.0, sex=Sex.FEMALE)
NOMINAL_THETA = (4.47, 19.3, 1.43)


@dataclass
class ScriptedSolver:
    """A fake solver: records every call; step i returns plans[i] with the scripted outcome
    ("ok", "unconverged", "nan" (in u), "nan-bis" (in the predicted BIS) or "raise")."""

    structure: NmpcStructure
    outcomes: list[str] = field(default_factory=list)
    calls: list[dict[str, Any]] = field(default_factory=list)

    def plan(self, i: int) -> np.ndarray:
        n = self.structure.horizon
        return 0.1 * (i + 1) + 0.01 * np.arange(2 * n, dtype=float).reshape(n, 2)

    def solve(self, **kwargs: Any) -> SolveResult:
        i = len(self.calls)
        self.calls.append({k: np.array(v, copy=True) for k, v in kwargs.items()})
        outcome = self.outcomes[i] if i < len(self.outcomes) else "ok"
        if outcome == "raise":
            raise RuntimeError("scripted solver failure")
        u = self.plan(i)
        if outcome == "nan":
            u[0, 0] = math.nan
        n = self.structure.horizon
        predicted = np.full(n, 50.0)
        if outcome == "nan-bis":
            predicted[-1] = math.nan
        return SolveResult(
            u=u,
            predicted_bis=predicted,
            status=outcome,
            # "nan", "nan-bis": claim convergence, are not finite
            converged=outcome in ("ok", "nan", "nan-bis"),
            kkt_residual=0.0,
            iterations=1,
            solve_time_s=1e-4,
            cost=0.0,
        )


def _bis_sequence(n: int) -> list[float]:
    return [97.4 - 40.0 * (1.0 - math.exp(-k / 20.0)) for k in range(n)]


def test_step_sequence_warm_starts_integrator_and_first_rates() -> None:
    model = internal_model(COV)
    solver = ScriptedSolver(NmpcStructure(horizon=5))
    kf = 3
    ctrl = NmpcController(model, solver, ReferenceIntegrator(first_update_step=kf))
    assert ctrl.ts_s == 2.0 and ctrl.first_rates == Rates(1e-3, 1e-3)
    peer = BatchedEkf(model, NOMINAL_THETA)
    rates = ctrl.first_rates
    y_ref = 50.0
    for k, y in enumerate(_bis_sequence(8)):
        out = ctrl.step(y, 2.0 * k)
        peer.step(rates.propofol_mg_s, rates.remifentanil_ug_s, y)
        call = solver.calls[k]
        np.testing.assert_array_equal(call["x0"], peer.x[0])
        assert call["theta"].tolist() == list(NOMINAL_THETA)
        warm = (
            np.zeros((5, 2))
            if k == 0
            else np.vstack([solver.plan(k - 1)[1:], solver.plan(k - 1)[-1:]])
        )
        np.testing.assert_array_equal(call["u_warm"], warm)
        # the solve of step k sees only the updates of steps < k
        assert float(call["y_ref"]) == pytest.approx(y_ref, abs=1e-12)
        assert out.diagnostics.y_ref == pytest.approx(y_ref, abs=1e-12)
        assert out.diagnostics.bis_filtered == pytest.approx(float(peer.bis_filtered[0]))
        if k >= kf:
            y_ref += 0.02 * (50.0 - out.diagnostics.bis_filtered)
        assert out.rates == Rates(*solver.plan(k)[0])
        assert out.diagnostics.fallback is Fallback.NONE
        assert out.diagnostics.predicted_bis == (50.0,) * 5
        rates = out.rates
    assert y_ref != 50.0


def test_fallback_shifts_the_last_solution_then_holds_and_never_passes_nan() -> None:
    n = 4
    outcomes = ["ok", "ok", "unconverged", "nan", "raise", "unconverged", "nan", "ok", "raise"]
    solver = ScriptedSolver(NmpcStructure(horizon=n), outcomes)
    ctrl = NmpcController(internal_model(COV), solver)
    outs = [ctrl.step(y, 2.0 * k) for k, y in enumerate(_bis_sequence(len(outcomes)))]
    plan1 = solver.plan(1)
    expected = [
        (solver.plan(0)[0], Fallback.NONE),
        (plan1[0], Fallback.NONE),
        (plan1[1], Fallback.SHIFTED_PLAN),
        (plan1[2], Fallback.SHIFTED_PLAN),
        (plan1[3], Fallback.SHIFTED_PLAN),
        (plan1[3], Fallback.HOLD_LAST_RATES),  # the plan is used up: hold
        (plan1[3], Fallback.HOLD_LAST_RATES),
        (solver.plan(7)[0], Fallback.NONE),
        (solver.plan(7)[1], Fallback.SHIFTED_PLAN),
    ]
    for k, (out, (u, fallback)) in enumerate(zip(outs, expected, strict=True)):
        assert out.rates == Rates(*u), k
        assert out.diagnostics.fallback is fallback, k
        assert math.isfinite(out.rates.propofol_mg_s) and math.isfinite(out.rates.remifentanil_ug_s)
        kinds = [e.kind for e in out.diagnostics.events]
        assert (EventKind.FALLBACK in kinds) == (fallback is not Fallback.NONE), k
        if fallback is not Fallback.NONE:
            assert out.diagnostics.predicted_bis is None
    assert "exception: RuntimeError" in outs[4].diagnostics.solver_status
    # the warm start after failures is the failed model's previous warm start shifted again
    np.testing.assert_array_equal(
        solver.calls[3]["u_warm"], np.vstack([plan1[2:], plan1[-1:], plan1[-1:]])
    )


def test_failure_at_the_first_step_holds_the_first_rates() -> None:
    solver = ScriptedSolver(NmpcStructure(horizon=3), ["nan", "unconverged", "nan-bis"])
    ctrl = NmpcController(internal_model(COV), solver)
    for k in range(3):
        out = ctrl.step(97.4, 2.0 * k)
        assert out.rates == Rates(1e-3, 1e-3)
        assert out.diagnostics.fallback is Fallback.HOLD_LAST_RATES


def test_invalid_measurement_predicts_only_holds_and_does_not_solve() -> None:
    model = internal_model(COV)
    solver = ScriptedSolver(NmpcStructure(horizon=3))
    ctrl = NmpcController(model, solver, ReferenceIntegrator(first_update_step=0))
    peer = BatchedEkf(model, NOMINAL_THETA)
    first = ctrl.step(97.0, 0.0)
    peer.step(1e-3, 1e-3, 97.0)
    y_ref_after_first = 50.0 + 0.02 * (50.0 - first.diagnostics.bis_filtered)
    held = ctrl.step(None, 2.0)
    peer.step(first.rates.propofol_mg_s, first.rates.remifentanil_ug_s, None)
    assert len(solver.calls) == 1
    assert held.rates == first.rates
    assert held.diagnostics.fallback is Fallback.HOLD_INVALID_MEASUREMENT
    assert held.diagnostics.events[0].kind is EventKind.INVALID_MEASUREMENT
    np.testing.assert_array_equal(np.array(held.diagnostics.x_estimate), peer.x[0])
    nxt = ctrl.step(90.0, 4.0)
    assert float(solver.calls[1]["y_ref"]) == pytest.approx(y_ref_after_first)
    assert nxt.diagnostics.fallback is Fallback.NONE


def test_presets_and_factory() -> None:
    assert get_preset("legacy") is LEGACY_PRESET and get_preset("corrected") is CORRECTED_PRESET
    assert LEGACY_PRESET.internal_coupling == "legacy-transposed"
    assert (LEGACY_PRESET.nmpc_first_update_step, LEGACY_PRESET.mmpc_first_update_step) == (90, 46)
    assert LEGACY_PRESET.mmpc_u_max == (6.67, 13.67) and LEGACY_PRESET.mmpc_initial_index == 13
    assert CORRECTED_PRESET.mmpc_u_max == (6.67, 16.67)
    assert CORRECTED_PRESET.mmpc_initial_index == 25
    with pytest.raises(ValueError, match="preset"):
        get_preset("paper")
    with pytest.raises(ValueError, match="name"):
        make_controller("lqr", COV)  # type: ignore[arg-type]
    assert isinstance(make_controller("pid", None), PidController)
    fake = ScriptedSolver(NmpcStructure())
    spec = nominal_spec(COV)
    legacy = make_controller("nmpc", spec, "legacy", solver=fake)
    assert isinstance(legacy, NmpcController)
    assert legacy.core.integrator.first_update_step == 90
    assert legacy.core.model.coupling == "legacy-transposed"
    mmpc = make_controller("mmpc", COV, "legacy", solver=fake)
    assert isinstance(mmpc, MmpcController) and mmpc.model_index == 13
    assert mmpc.core.integrator.first_update_step == 46
    mmpc = make_controller("mmpc", COV, solver=fake, initial_index=7, first_update_step=5)
    assert mmpc.model_index == 7 and mmpc.core.integrator.first_update_step == 5
    with pytest.raises(ValueError, match=r"nominal\.coupling"):
        make_controller("nmpc", None, "legacy", nominal=spec, solver=fake)
    with pytest.raises(ValueError, match="spec_or_covariates"):
        make_controller("nmpc", None, solver=fake)


def test_factory_builds_the_structures_of_the_paper(monkeypatch: pytest.MonkeyPatch) -> None:
    import controllers.registry as base

    seen: list[NmpcStructure] = []

    def capture(structure: NmpcStructure, method: str = "sqp", cache_dir: Any = None) -> Any:
        seen.append(structure)
        return ScriptedSolver(structure)

    monkeypatch.setattr(base, "shared_solver", capture)
    make_controller("nmpc", COV)
    make_controller("mmpc", COV, "legacy")
    make_controller("mmpc", COV, "corrected")
    nmpc, mmpc_legacy, mmpc = seen
    assert nmpc.r_weight == pytest.approx((10**0.6 * 10, 10**0.6))
    assert nmpc.u_max == (6.67, 16.67) and (nmpc.ts_s, nmpc.horizon) == (2.0, 30)
    assert mmpc_legacy.r_weight == pytest.approx((10**0.55 * 10, 10**0.55))
    assert mmpc_legacy.u_max == (6.67, 13.67) and mmpc.u_max == (6.67, 16.67)


def test_closed_loop_with_the_real_solver_on_a_nominal_patient() -> None:
    """Corrected preset, internal model = plant: an induction like the paper's NMPC row
    (TT under 4 min, no undershoot below 45, settled in 45..55 at 10 min), no fallback."""
    spec = nominal_spec(COV)
    ctrl = make_controller("nmpc", spec)
    patient = Patient(spec, ts_s=ctrl.ts_s)
    rates = ctrl.first_rates
    bis = []
    for k in range(300):
        y = patient.step(rates.propofol_mg_s, rates.remifentanil_ug_s)
        out = ctrl.step(y, k * ctrl.ts_s)
        assert out.diagnostics.fallback is Fallback.NONE, (k, out.diagnostics.solver_status)
        assert (
            0.0 <= out.rates.propofol_mg_s <= 6.67 and 0.0 <= out.rates.remifentanil_ug_s <= 16.67
        )
        rates = out.rates
        bis.append(y)
    m = induction_metrics(np.array(bis), ctrl.ts_s)
    assert m.tt_min < 4.0
    assert min(bis) > 45.0
    assert 45.0 < bis[-1] < 55.0


def test_plan_and_warm_start_move_on_through_an_invalid_measurement() -> None:
    solver = ScriptedSolver(NmpcStructure(horizon=4), ["ok", "unconverged"])
    ctrl = NmpcController(internal_model(COV), solver)
    ctrl.step(97.0, 0.0)
    ctrl.step(None, 2.0)  # no solve; the plan of step 0 is now one step older
    out = ctrl.step(95.0, 4.0)  # fails: the plan's input for this time is its index 2
    plan0 = solver.plan(0)
    assert out.rates == Rates(*plan0[2])
    assert out.diagnostics.fallback is Fallback.SHIFTED_PLAN
    np.testing.assert_array_equal(
        solver.calls[1]["u_warm"], np.vstack([plan0[2:], plan0[-1:], plan0[-1:]])
    )
