"""The Merigo (2019) PID as paper.md specifies it, against hand-computed steps and closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controllers.base import Fallback, Rates
from controllers.pid import PidController, PidParameters

KP = 0.0319327693696424
TD = 14.687180451721504


def run(bis_values: list[float | None]) -> list[Rates]:
    pid = PidController()
    return [pid.step(y, t_s=float(k)).rates for k, y in enumerate(bis_values)]


def test_constants_and_first_rates() -> None:
    pid = PidController()
    assert pid.ts_s == 1.0
    assert pid.first_rates == Rates(0.0, 0.0)
    p = pid.parameters
    assert (p.kp, p.ti_s, p.td_s, p.n_filter) == (KP, 300.0, TD, 5.0)
    assert p.u_max_internal_mg_s == pytest.approx(8.335, abs=1e-12)


def test_first_three_steps_by_hand() -> None:
    # step 0, BIS 97.4: e = 47.4, I = 47.4/300 = 0.158,
    # D = Td (97.4 - 100) / (1 + Td/5) = -38.18667 / 3.93744 = -9.698359,
    # u = Kp (47.4 + 0.158 - 9.698359) = Kp 37.859641 = 1.208963 mg/s; remifentanil 2 u.
    # step 1, BIS 97.0: I = 0.314667, D = (-9.698359 x 2.937436 - 5.874872) / 3.937436 = -8.727299
    # step 2, BIS 95.0: I = 0.464667, D = (-8.727299 x 2.937436 - 29.374361) / 3.937436 = -13.971082
    expected_u = [1.2089631809769732, 1.2322015107246413, 1.0056773627065327]
    rates = run([97.4, 97.0, 95.0])
    for r, u in zip(rates, expected_u, strict=True):
        assert r.propofol_mg_s == pytest.approx(u, rel=1e-12)
        assert r.remifentanil_ug_s == pytest.approx(2.0 * u, rel=1e-12)


def test_constant_bis_100_closed_form_and_clamps() -> None:
    # BIS stays at 100 = the initial BIS_prev: D = 0 for ever, e = 50, no reset (u e > 0), so
    # u_n = Kp 50 (1 + (n + 1) / 300). Propofol clamps at 6.67 from u = 6.67 on, remifentanil
    # = min(2 u, 16.67) keeps rising until u = 8.335 (2 x the PID's u, not 2 x the clamp).
    rates = run([100.0] * 1500)
    saw_ratio_above_propofol_clamp = False
    for n, r in enumerate(rates):
        u = KP * 50.0 * (1.0 + (n + 1) / 300.0)
        assert r.propofol_mg_s == pytest.approx(min(6.67, u), rel=1e-12)
        assert r.remifentanil_ug_s == pytest.approx(min(16.67, 2.0 * u), rel=1e-12)
        if r.propofol_mg_s == 6.67 and r.remifentanil_ug_s < 16.67:
            saw_ratio_above_propofol_clamp = True
    assert saw_ratio_above_propofol_clamp
    assert rates[-1] == Rates(6.67, 16.67)


def test_lower_anti_windup_resets_only_when_u_e_le_0() -> None:
    # BIS 30, 30: u < 0 and e < 0, u e > 0: no reset, the integral winds down (rates 0).
    # BIS 60: e = 10, I = -0.1, D = -33.418326, u < 0 and u e < 0: reset I = 0/Kp - e - D
    # = 23.418326, u = 0. BIS 60: I = 23.451660, D = -24.930995,
    # u = Kp (10 + 23.451660 - 24.930995) = 0.272088 mg/s. Without the reset it would be 0.
    rates = run([30.0, 30.0, 60.0, 60.0])
    assert [r.propofol_mg_s for r in rates[:3]] == [0.0, 0.0, 0.0]
    assert rates[3].propofol_mg_s == pytest.approx(0.2720884331897074, rel=1e-12)
    assert rates[3].remifentanil_ug_s == pytest.approx(2 * 0.2720884331897074, rel=1e-12)


def test_upper_anti_windup_discharges_when_error_turns() -> None:
    # 3000 s at BIS 100 wind the integral to I = 500 (u about 16 mg/s); then BIS 49.9 (e < 0).
    # u stays above umax = 8.335 while the derivative kick decays, and each step resets I to
    # umax/Kp - e - D, so u leaves saturation about 40 steps later. Without the reset the
    # integral (500) would need (500 - 261) / (0.1 / 300), some 700 000 steps, to unwind.
    pid = PidController()
    for k in range(3000):
        pid.step(100.0, float(k))
    after = [pid.step(49.9, 3000.0 + k).rates for k in range(80)]
    assert after[0] == Rates(6.67, 16.67)
    left = next(i for i, r in enumerate(after) if r.remifentanil_ug_s < 16.67)
    assert 20 <= left <= 60
    # once out of saturation, u falls by Kp Ts/Ti 0.1 per step (the derivative has died out)
    step_down = after[-2].remifentanil_ug_s - after[-1].remifentanil_ug_s
    assert step_down == pytest.approx(2 * KP * 0.1 / 300.0, rel=1e-3)
    assert after[-1].propofol_mg_s == 6.67


def test_invalid_measurement_holds_and_leaves_state() -> None:
    pid = PidController()
    r0 = pid.step(97.4, 0.0).rates
    out = pid.step(None, 1.0)
    assert out.rates == r0
    assert out.diagnostics.fallback is Fallback.HOLD_INVALID_MEASUREMENT
    assert out.diagnostics.events
    # the next valid step is the hand-computed step 1 of the sequence (state untouched)
    r1 = pid.step(97.0, 2.0).rates
    assert r1.propofol_mg_s == pytest.approx(1.2322015107246413, rel=1e-12)


@pytest.mark.parametrize("bad", [math.nan, -1.0, 100.5, math.inf])
def test_bad_bis_refused(bad: float) -> None:
    with pytest.raises(ValueError, match="bis"):
        PidController().step(bad, 0.0)


def test_time_must_increase() -> None:
    pid = PidController()
    pid.step(97.4, 0.0)
    with pytest.raises(ValueError, match="t_s"):
        pid.step(97.0, 0.0)


def test_custom_parameters() -> None:
    pid = PidController(PidParameters(kp=0.01, ti_s=100.0, td_s=0.0))
    # D = 0 with Td = 0: u = 0.01 (47.4 + 47.4/100)
    assert pid.step(97.4, 0.0).rates.propofol_mg_s == pytest.approx(0.01 * 47.4 * 1.01)


def test_reproduces_the_published_pid_row_over_the_legacy_population() -> None:
    """paper.md, Table III, PID row: 500 legacy patients, 10 min, every printed digit."""
    from patient_emulator.models.population import LEGACY_PID_PRESET, sample_population
    from patient_emulator.patient import PatientBatch
    from tiva_hil.metrics import induction_metrics, markdown_table

    specs = sample_population(0, 500, LEGACY_PID_PRESET)
    batch = PatientBatch(specs, 1.0)
    pids = [PidController() for _ in specs]
    u_p, u_r = np.zeros(len(specs)), np.zeros(len(specs))
    bis = np.empty((len(specs), 600))
    for k in range(600):
        y = np.asarray(batch.step(u_p, u_r))
        bis[:, k] = y
        for i, pid in enumerate(pids):
            r = pid.step(float(y[i]), float(k)).rates
            u_p[i], u_r[i] = r.propofol_mg_s, r.remifentanil_ug_s
    table = markdown_table({"PID": [induction_metrics(row, 1.0) for row in bis]})
    assert table.splitlines()[2] == (
        "| PID | 1.21±0.25 (max 2.13) | 46.07±3.21 (min 24.2) | 1.66±0.97 (max 8.95) "
        "| 1.13±0.51 (max 5.43) | 0.76±2.25 (max 20.8) |"
    )
