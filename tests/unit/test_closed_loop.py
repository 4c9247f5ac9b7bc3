"""The in-process closed loop (tiva_hil.closed_loop): paper loop order, device quantisation,
monitor validity, noise and disturbance wiring, refusals."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controllers.base import Controller, Diagnostics, Fallback, Rates, StepOutput
from controllers.registry import make_controller
from patient_emulator.disturbances import compute_disturbance
from patient_emulator.models.population import (
    LEGACY_MPC_PRESET,
    LEGACY_PID_PRESET,
    draw_patient,
    sample_patient,
)
from patient_emulator.monitor import LeadOff
from patient_emulator.noise import NoiseConfig, noise_generator
from patient_emulator.patient import Patient
from protocols.frames import PumpState
from tiva_hil.closed_loop import ClosedLoop, LoopSettings, run_closed_loop
from tiva_hil.metrics import induction_metrics

#: uL/h per (mg/s) of 20 mg/mL propofol: 1000 ug/mg x 3600 s/h / 20000 ug/mL x 1000 uL/mL
UL_H_PER_MG_S_PROPOFOL = 180_000.0
#: uL/h per (ug/s) of 50 ug/mL remifentanil: 3600 s/h / 50 ug/mL x 1000 uL/mL
UL_H_PER_UG_S_REMIFENTANIL = 72_000.0


class ScriptedController(Controller):
    """Returns the rates of a script (the last one repeated); remembers what it was given."""

    first_rates = Rates(0.0, 0.0)

    def __init__(self, script: list[tuple[float, float]], ts_s: float = 1.0) -> None:
        self.ts_s = ts_s
        super().__init__()
        self.script = script
        self.seen: list[tuple[float, float | None]] = []

    def _step(self, bis: float | None, t_s: float, k: int) -> StepOutput:
        self.seen.append((t_s, bis))
        p, r = self.script[min(k, len(self.script) - 1)]
        return StepOutput(Rates(p, r), Diagnostics(t_s=t_s, step=k, bis_measured=bis))


def _paper_loop(spec, controller: Controller, n_steps: int) -> list[float]:
    """paper.md "Loop order", written out: the plant steps at the controller's Ts with the
    current rates and returns BIS; the controller then computes the next rates."""
    plant = Patient(spec, ts_s=controller.ts_s)
    rates = controller.first_rates
    bis = []
    for k in range(n_steps):
        y = plant.step(rates.propofol_mg_s, rates.remifentanil_ug_s)
        bis.append(y)
        rates = controller.step(y, t_s=k * controller.ts_s).rates
    return bis


@pytest.mark.parametrize("index", [0, 7, 42])
def test_ideal_link_pid_is_the_paper_loop(index: int) -> None:
    spec = sample_patient(0, index, LEGACY_PID_PRESET)
    expected = _paper_loop(spec, make_controller("pid", None, "legacy"), 600)
    record = run_closed_loop(spec, make_controller("pid", None, "legacy"), LoopSettings("ideal"))
    assert len(record.ticks) == 601 and len(record.controller_ticks) == 600
    # the k-th step saw the state at (k + 1) Ts
    assert [r.t_s for r in record.controller_ticks] == [float(k + 1) for k in range(600)]
    np.testing.assert_array_equal(record.controller_bis(), expected)
    assert record.metrics() == induction_metrics(expected, 1.0)
    # ideal: what the controller commanded is what the patient got, the BIS is the patient's
    commanded = record.column("commanded_propofol_mg_s")[:-1]
    np.testing.assert_array_equal(record.column("delivered_propofol_mg_s")[1:], commanded)
    np.testing.assert_array_equal(record.column("bis_measured"), record.column("bis_true"))


def test_ideal_link_mpc_steps_the_patient_at_ts_or_at_one_second() -> None:
    draw = draw_patient(0, 3, LEGACY_MPC_PRESET)

    def nmpc() -> Controller:
        return make_controller("nmpc", None, "legacy", nominal=draw.nominal)

    expected = _paper_loop(draw.spec, nmpc(), 60)
    at_ts = run_closed_loop(draw.spec, nmpc(), LoopSettings("ideal", duration_s=120, tick_s=2.0))
    np.testing.assert_array_equal(at_ts.controller_bis(), expected)
    assert [r.t_s for r in at_ts.controller_ticks] == [2.0 * (k + 1) for k in range(60)]
    at_1s = run_closed_loop(draw.spec, nmpc(), LoopSettings("ideal", duration_s=120))
    assert len(at_1s.ticks) == 121 and len(at_1s.controller_ticks) == 60
    # two 1 s zero-order-hold steps equal one 2 s step to rounding, not bit for bit
    np.testing.assert_allclose(at_1s.controller_bis(), expected, rtol=0, atol=1e-8)


def test_devices_link_quantises_rates_and_bis() -> None:
    spec = sample_patient(0, 5, LEGACY_PID_PRESET)
    record = run_closed_loop(spec, make_controller("pid", None, "legacy"), LoopSettings())
    ticks = record.ticks
    p_ul_h = record.column("commanded_propofol_ul_h")
    r_ul_h = record.column("commanded_remifentanil_ul_h")
    p_mg_s = record.column("commanded_propofol_mg_s")
    r_ug_s = record.column("commanded_remifentanil_ug_s")
    # 1 uL/h resolution, nearest
    np.testing.assert_array_equal(p_ul_h, np.round(p_ul_h))
    assert np.max(np.abs(p_ul_h - p_mg_s * UL_H_PER_MG_S_PROPOFOL)) <= 0.5
    assert np.max(np.abs(r_ul_h - r_ug_s * UL_H_PER_UG_S_REMIFENTANIL)) <= 0.5
    # the patient receives the pump's rate over the next tick, not the controller's
    delivered = record.column("delivered_propofol_mg_s")[1:]
    np.testing.assert_allclose(delivered, p_ul_h[:-1] / UL_H_PER_MG_S_PROPOFOL, rtol=1e-12)
    assert np.any(delivered != p_mg_s[:-1])
    # the monitor reports BIS in 0.1, nearest; the controller got exactly that
    measured = record.column("bis_measured")
    np.testing.assert_allclose(measured * 10, np.round(measured * 10), atol=1e-9)
    assert np.max(np.abs(measured - record.column("bis_true"))) <= 0.05 + 1e-9
    assert [d.bis_measured for r in ticks if (d := r.diagnostics)] == list(measured[1:])
    # nothing alarmed (the keep-alives and heartbeats hold the deadman off)
    assert not any(r.propofol_pump_alarms or r.remifentanil_pump_alarms for r in ticks)


def test_devices_link_clamps_to_the_pump_maximum() -> None:
    spec = sample_patient(0, 0)
    controller = ScriptedController([(6.67, 16.67), (1.0, 2.0)])
    loop = ClosedLoop(spec, controller, LoopSettings(duration_s=5))
    first, second = loop.tick(), loop.tick()
    # 6.67 mg/s is 1200600 uL/h and 16.67 ug/s is 1200240 uL/h: both above 1200000 uL/h
    assert (first.commanded_propofol_ul_h, first.commanded_remifentanil_ul_h) == (1.2e6, 1.2e6)
    assert first.clamped_propofol and first.clamped_remifentanil
    assert second.delivered_propofol_mg_s == pytest.approx(1.2e6 / UL_H_PER_MG_S_PROPOFOL, 1e-12)
    assert second.delivered_remifentanil_ug_s == pytest.approx(16.666666666666668, rel=1e-12)
    assert not second.clamped_propofol and second.commanded_propofol_ul_h == 180_000.0
    assert loop.emulator is not None
    pumps = loop.emulator.pumps.values()
    assert [p.state for p in pumps] == [PumpState.INFUSING, PumpState.INFUSING]
    assert [p.rate_ul_h for p in pumps] == [180_000, 144_000]


def test_devices_link_invalid_bis_reaches_the_controller_as_none() -> None:
    spec = sample_patient(0, 1)
    controller = make_controller("pid", None)
    loop = ClosedLoop(spec, controller, LoopSettings(duration_s=30))
    assert loop.emulator is not None
    loop.emulator.monitor.inject(LeadOff(10.0, 15.0))
    record = loop.run()
    off = [r for r in record.controller_ticks if 10.0 <= r.t_s < 15.0]
    assert [r.t_s for r in off] == [10.0, 11.0, 12.0, 13.0, 14.0]
    for r in off:
        assert r.bis_measured is None and r.diagnostics is not None
        assert r.diagnostics.fallback is Fallback.HOLD_INVALID_MEASUREMENT
        assert r.commanded_propofol_mg_s == record.ticks[9].commanded_propofol_mg_s
    assert record.ticks[15].bis_measured is not None
    assert math.isnan(record.column("bis_measured")[12])


def test_controller_sampling_instants_and_first_rates() -> None:
    spec = sample_patient(0, 2)
    controller = ScriptedController([(0.5, 1.0)], ts_s=2.0)
    record = run_closed_loop(spec, controller, LoopSettings(duration_s=10))
    assert [t for t, _ in controller.seen] == [2.0, 4.0, 6.0, 8.0, 10.0]
    assert [r.controller_acted for r in record.ticks] == [False] + [False, True] * 5
    # over [0, 2) the first rates (0) were delivered; the first command applies from t = 2
    delivered = record.column("delivered_propofol_mg_s")
    np.testing.assert_array_equal(delivered[:3], [0.0, 0.0, 0.0])
    assert delivered[3] == pytest.approx(0.5, rel=1e-12)
    assert record.ticks[0].bis_true == spec.pd.e0 and record.ticks[0].bis_measured == 97.4


def test_noise_and_disturbance_are_off_by_default_and_wired_when_on() -> None:
    spec = sample_patient(0, 4, LEGACY_PID_PRESET)
    plain = run_closed_loop(spec, make_controller("pid", None), LoopSettings("ideal"))
    assert not np.any(plain.column("noise_bis")) and not np.any(plain.column("disturbance_bis"))

    settings = LoopSettings(
        "ideal", duration_s=660.0, disturbance="realistic", noise=NoiseConfig(enabled=True)
    )
    runs = [
        run_closed_loop(spec, make_controller("pid", None), settings, noise_generator(3, 4))
        for _ in range(2)
    ]
    np.testing.assert_array_equal(runs[0].column("bis_true"), runs[1].column("bis_true"))
    record = runs[0]
    t = record.column("t_s")
    d = record.column("disturbance_bis")
    np.testing.assert_array_equal(d, compute_disturbance(t, "realistic").bis)
    assert d[-1] == 20.0
    noise = record.column("noise_bis")
    assert np.std(noise[1:]) > 0.5
    measured = np.clip(record.column("bis_true") + noise, 0.0, 100.0)
    np.testing.assert_array_equal(record.column("bis_measured")[1:], measured[1:])
    # the disturbance is added to the patient's BIS: replay the delivered rates without it
    replay = Patient(spec, 1.0)
    p, r = record.column("delivered_propofol_mg_s"), record.column("delivered_remifentanil_ug_s")
    undisturbed = np.array([replay.step(p[n], r[n]) for n in range(1, len(t))])
    np.testing.assert_allclose(record.column("bis_true")[1:] - undisturbed, d[1:], atol=1e-12)


def test_bad_settings_are_refused() -> None:
    spec = sample_patient(0, 0)
    with pytest.raises(ValueError, match="link: unknown 'wire'"):
        LoopSettings("wire")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="tick_s: the devices link ticks at the emulator's 1 s"):
        LoopSettings("devices", tick_s=2.0)
    with pytest.raises(ValueError, match="duration_s: must be finite and > 0 s"):
        LoopSettings(duration_s=-1.0)
    with pytest.raises(ValueError, match="disturbance: unknown profile 'loud'"):
        LoopSettings(disturbance="loud")
    mpc_like = ScriptedController([(0.0, 0.0)], ts_s=2.0)
    with pytest.raises(ValueError, match="duration_s: 601 s is not a whole number"):
        ClosedLoop(spec, mpc_like, LoopSettings(duration_s=601))
    with pytest.raises(ValueError, match="tick_s: must be 1 s or the controller's ts_s 2 s"):
        ClosedLoop(spec, mpc_like, LoopSettings("ideal", tick_s=0.5))
    used = make_controller("pid", None)
    used.step(97.4, 0.0)
    with pytest.raises(ValueError, match="controller: must be fresh, it has taken 1 steps"):
        ClosedLoop(spec, used)
    with pytest.raises(ValueError, match=r"noise_rng: settings\.noise is enabled"):
        ClosedLoop(spec, make_controller("pid", None), LoopSettings(noise=NoiseConfig(True)))
    loop = ClosedLoop(spec, make_controller("pid", None), LoopSettings(duration_s=1))
    loop.tick()
    with pytest.raises(RuntimeError, match="tick: the run is over"):
        loop.tick()
