"""EmulatorCore: the tick sequence, wire-value readings, command effects and the record.

Independent truths: the patient model stepped directly with hand-computed rates
(rate x concentration), PROTOCOL.md's EMCY codes and alarm bits, the E0 of the patient's PD.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from patient_emulator.emulator_core import (
    RECORD_FIELDS,
    EmulatorCore,
    EmulatorError,
    EmulatorRecord,
    EmulatorSettings,
)
from patient_emulator.models.pk import Covariates, Sex
from patient_emulator.models.spec import nominal_spec
from patient_emulator.monitor import MonitorConfig
from patient_emulator.noise import BisNoise, NoiseConfig, noise_generator
from patient_emulator.patient import Patient
from patient_emulator.pump import PROPOFOL_PUMP, CommandResult
from protocols.frames import (
    NO_VALUE,
    BisFlags,
    NmtCommand,
    NmtState,
    PumpAlarm,
    PumpCmd,
    PumpCommand,
    PumpState,
)

P, R, M = 0x21, 0x22, 0x30
SPEC = nominal_spec(Covariates(35.0, 170.0, 70.0, Sex.parse("M")))


def started(settings: EmulatorSettings | None = None, **kw) -> EmulatorCore:
    """A core at t = 0 with both pumps Operational, controller heartbeat seen."""
    core = EmulatorCore(SPEC, settings, **kw)
    core.boot()
    core.advance(0.0)
    for node in (P, R):
        core.nmt_command(node, NmtCommand.START)
    core.heartbeat_received(0x01)
    return core


def keepalive_and_heartbeat(core: EmulatorCore) -> None:
    for node in (P, R):
        core.apply_command(node, PumpCmd(node, PumpCommand.KEEPALIVE, 0))
    core.heartbeat_received(0x01)


def test_tick_zero_is_the_awake_patient_in_wire_values() -> None:
    core = EmulatorCore(SPEC)
    core.boot()
    r = core.advance(0.0)
    e0 = SPEC.pd.e0
    assert r.t_s == 0.0
    assert r.bis_proc1.bis_x10 == int(np.floor(e0 * 10 + 0.5))
    assert r.bis_proc1.sqi_x10_pct == 950  # MonitorConfig's nominal 95 %
    assert r.bis_proc3.flags == BisFlags.BIS_VALID
    for node in (P, R):
        pump = r.pump(node)
        assert pump.emcy == ()
        assert pump.status.node_id == node and pump.status.counter == 0
        assert pump.status.state is PumpState.STOPPED
        assert pump.status.alarms == PumpAlarm.NOT_OPERATIONAL
        assert (pump.volume.volume_infused_ul, pump.volume.syringe_remaining_x10_ml) == (0, 500)
    rec = core.record()
    assert rec.bis_true == e0 and rec.ce_propofol_ug_ml == 0.0
    assert (rec.propofol_nmt, rec.monitor_nmt) == ("PRE_OPERATIONAL", "PRE_OPERATIONAL")


def test_ticks_must_follow_one_another() -> None:
    core = EmulatorCore(SPEC)
    with pytest.raises(EmulatorError, match=r"t_s: 1.0 is not the next tick, expected 0.0 s"):
        core.advance(1.0)
    core.advance(0.0)
    with pytest.raises(EmulatorError, match=r"expected 1\.0 s"):
        core.advance(0.0)
    core.advance(1.0)
    with pytest.raises(EmulatorError, match="before the latest tick"):
        core.apply_command(P, PumpCmd(P, PumpCommand.KEEPALIVE, 0), t_s=0.5)


def test_patient_receives_rate_times_concentration() -> None:
    core = started()
    # 100 mL/h of 20 mg/mL = 2000 mg/h = 0.5556 mg/s; 6 mL/h of 50 ug/mL = 300 ug/h = 0.0833 ug/s
    assert core.apply_command(P, PumpCmd.set_rate(P, 1, 100_000)) is CommandResult.ACCEPTED
    assert core.apply_command(P, PumpCmd(P, PumpCommand.RUN, 2)) is CommandResult.ACCEPTED
    core.apply_command(R, PumpCmd.set_rate(R, 1, 6_000))
    core.apply_command(R, PumpCmd(R, PumpCommand.RUN, 2))
    reference = Patient(SPEC)
    for t in range(1, 11):
        r = core.advance(float(t))
        keepalive_and_heartbeat(core)
        if t == 5:  # acts at t = 5: [5, 6) at the new rate
            core.apply_command(P, PumpCmd.set_rate(P, 3, 50_000))
        u_p = (100.0 if t <= 5 else 50.0) * 20.0 / 3600.0
        bis = reference.step(u_p, 6.0 * 50.0 / 3600.0)
        rec = core.record()
        assert rec.bis_true == pytest.approx(bis, rel=1e-12)
        assert rec.ce_propofol_ug_ml == pytest.approx(reference.ce_propofol_ug_ml, rel=1e-12)
        assert rec.delivered_propofol_mg_s == pytest.approx(u_p, rel=1e-12)
        assert rec.delivered_remifentanil_ml_h == pytest.approx(6.0, rel=1e-12)
        assert r.bis_proc1.bis_x10 == int(np.floor(round(bis * 10, 9) + 0.5))
    assert rec.propofol_rate_ul_h == 50_000 and rec.propofol_state == "INFUSING"
    # 5 s at 100 mL/h + 5 s at 50 mL/h = (500 + 250) / 3.6 uL
    assert r.propofol.volume.volume_infused_ul == round(750 / 3.6)


def test_rejected_rate_is_reported_in_the_next_tick_then_cleared() -> None:
    core = started()
    over = PROPOFOL_PUMP.max_rate_ul_h + 1
    assert core.apply_command(P, PumpCmd.set_rate(P, 1, over)) is CommandResult.REJECTED
    core.heartbeat_received(0x01)
    r1 = core.advance(1.0)
    assert [e.error_code for e in r1.propofol.emcy] == [0xFF01]
    assert r1.propofol.status.alarms & PumpAlarm.COMMAND_REJECTED
    assert r1.propofol.status.rate_ul_h == 0
    assert r1.remifentanil.emcy == ()
    keepalive_and_heartbeat(core)
    r2 = core.advance(2.0)
    assert not r2.propofol.status.alarms & PumpAlarm.COMMAND_REJECTED
    assert r2.propofol.emcy == ()


def test_deadman_after_cmd_timeout_stops_the_pump() -> None:
    core = started()
    core.apply_command(P, PumpCmd.set_rate(P, 1, 100_000))
    core.apply_command(P, PumpCmd(P, PumpCommand.RUN, 2))
    for t in (1.0, 2.0):
        r = core.advance(t)
        core.heartbeat_received(0x01)  # the controller lives, but sends no PUMP_CMD
        assert r.propofol.status.state is PumpState.INFUSING
    r = core.advance(3.0)  # cmd_timeout 3000 ms after the last command at t = 0
    assert r.propofol.status.state is PumpState.ALARM
    assert r.propofol.status.alarms & PumpAlarm.COMMAND_TIMEOUT
    assert r.propofol.status.rate_ul_h == 0
    assert [e.error_code for e in r.propofol.emcy] == [0x8130]
    assert core.record().propofol_rate_ul_h == 0


def test_nmt_of_the_monitor_node() -> None:
    core = EmulatorCore(SPEC)
    assert core.nmt_command(M, NmtCommand.START) is NmtState.BOOTUP  # ignored while booting
    core.boot()
    assert core.nmt_command(M, NmtCommand.START) is NmtState.OPERATIONAL
    assert core.nmt_command(M, NmtCommand.STOP) is NmtState.STOPPED
    assert core.nmt_command(M, NmtCommand.RESET_NODE) is NmtState.PRE_OPERATIONAL
    with pytest.raises(EmulatorError, match="0x23 is not a pump"):
        core.nmt_command(0x23, NmtCommand.START)


def test_heartbeat_feeds_only_the_pumps_that_consume_that_producer() -> None:
    other = dataclasses.replace(PROPOFOL_PUMP, heartbeat_producer_id=0x05)
    core = started(EmulatorSettings(propofol_pump=other))
    for node in (P, R):
        core.apply_command(node, PumpCmd(node, PumpCommand.RUN, 1))
    core.heartbeat_received(0x05)
    for t in (1.0, 2.0, 3.0):
        core.advance(t)
        for node in (P, R):
            core.apply_command(node, PumpCmd(node, PumpCommand.KEEPALIVE, 0))
        core.heartbeat_received(0x05)  # node 1 is silent from t = 0 on
    r = core.advance(4.0)
    assert not r.propofol.status.alarms & PumpAlarm.COMMAND_TIMEOUT
    assert r.remifentanil.status.alarms & PumpAlarm.COMMAND_TIMEOUT  # lost 0x01 at t = 3


def test_invalid_bis_is_no_value_on_the_wire() -> None:
    core = EmulatorCore(SPEC, EmulatorSettings(monitor=MonitorConfig(sqi_nominal_pct=10.0)))
    core.boot()
    r = core.advance(0.0)
    assert r.bis_proc1.bis_x10 == NO_VALUE
    assert not r.bis_proc3.flags & BisFlags.BIS_VALID
    rec = core.record()
    assert rec.bis_measured is None and rec.bis_valid is False and rec.sqi_pct == 10.0


def test_noise_is_the_patients_stream_from_tick_one() -> None:
    settings = EmulatorSettings(noise=NoiseConfig(enabled=True))
    with pytest.raises(EmulatorError, match="noise_rng"):
        EmulatorCore(SPEC, settings)
    core = EmulatorCore(SPEC, settings, noise_generator(7, 3))
    core.boot()
    core.advance(0.0)
    assert core.record().noise_bis == 0.0
    expected = BisNoise(settings.noise, noise_generator(7, 3), 1.0).sample(5)
    got = []
    for t in range(1, 6):
        core.advance(float(t))
        got.append(core.record().noise_bis)
    assert got == list(expected)


def test_settings_are_checked() -> None:
    with pytest.raises(EmulatorError, match="disturbance: unknown profile 'loud'"):
        EmulatorSettings(disturbance="loud")
    with pytest.raises(EmulatorError, match=r"remifentanil_pump.drug_code: 1 \(PROPOFOL\)"):
        EmulatorSettings(remifentanil_pump=PROPOFOL_PUMP)


def test_record_columns() -> None:
    assert RECORD_FIELDS[0] == "t_s"
    assert set(RECORD_FIELDS) == {f.name for f in dataclasses.fields(EmulatorRecord)}


def test_same_commands_give_the_in_process_loops_states_bit_for_bit() -> None:
    """The reference in-process loop (tiva_hil.closed_loop, devices link, PID) and the core fed
    with that loop's pump commands give identical states, measurements and deliveries."""
    from controllers.registry import make_controller
    from tiva_hil.closed_loop import LoopSettings, run_closed_loop

    loop = run_closed_loop(SPEC, make_controller("pid", SPEC), LoopSettings(duration_s=120.0))
    core = EmulatorCore(SPEC)
    core.boot()
    seq = 0
    for row in loop.ticks:
        t = row.t_s
        core.advance(t)
        if t == 0.0:
            for node in (P, R):
                core.nmt_command(node, NmtCommand.START)
        core.heartbeat_received(0x01)
        for node, rate in ((P, row.commanded_propofol_ul_h), (R, row.commanded_remifentanil_ul_h)):
            pump = core.pumps[node]
            if t == 0.0 or int(rate) != pump.set_rate_ul_h:
                seq = seq % 255 + 1
                assert core.apply_command(node, PumpCmd.set_rate(node, seq, int(rate))) is (
                    CommandResult.ACCEPTED
                )
            else:
                core.apply_command(node, PumpCmd(node, PumpCommand.KEEPALIVE, seq))
            if t == 0.0:
                seq = seq % 255 + 1
                core.apply_command(node, PumpCmd(node, PumpCommand.RUN, seq))
        rec = core.record()
        assert (rec.t_s, rec.bis_true, rec.bis_measured) == (t, row.bis_true, row.bis_measured)
        assert (rec.ce_propofol_ug_ml, rec.cp_remifentanil_ng_ml) == (
            row.ce_propofol_ug_ml,
            row.cp_remifentanil_ng_ml,
        )
        assert (rec.delivered_propofol_mg_s, rec.delivered_remifentanil_ug_s) == (
            row.delivered_propofol_mg_s,
            row.delivered_remifentanil_ug_s,
        )
        assert (rec.propofol_rate_ul_h, rec.remifentanil_rate_ul_h) == (
            row.commanded_propofol_ul_h,
            row.commanded_remifentanil_ul_h,
        )
    assert loop.ticks[-1].bis_true < 60.0  # the loop did induce: the comparison is not trivial
