"""Syringe pump model: PROTOCOL.md 4.3 rules, the state rules of patient_emulator.pump, exact
volume accounting against hand-computed values."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import pytest
from canopen.objectdictionary import ODVariable
from hypothesis import given, settings
from hypothesis import strategies as st

from patient_emulator.models.pk import Drug
from patient_emulator.pump import (
    COMM_FAULT,
    DRUG_OF_CODE,
    EMCY_CODES,
    NO_ALARM,
    PROPOFOL_PUMP,
    REMIFENTANIL_PUMP,
    CommandResult,
    FallbackPolicy,
    PumpConfig,
    PumpError,
    PumpStateError,
    SyringePump,
)
from protocols.descriptions import DrugCode, pump_object_dictionary
from protocols.frames import (
    EmcyCode,
    ErrorRegister,
    NmtCommand,
    NmtState,
    PumpAlarm,
    PumpCommand,
    PumpState,
)
from protocols.frames import PumpStatus as PumpStatusFrame
from protocols.frames import PumpVolume as PumpVolumeFrame
from protocols.ids import NODE_PROPOFOL_PUMP, NODE_REMIFENTANIL_PUMP
from protocols.units import (
    UnitError,
    mg_s_from_ul_h,
    round_half_up,
    ug_s_from_ul_h,
    ul_h_from_mg_s,
    ul_h_from_ug_s,
)

C = PumpCommand
MAX = 1_200_000  # uL/h, the default maximum
#: 10 mL syringe at 360 mL/h = 100 uL/s: near empty (1000 uL left) at 90 s, empty at 100 s
SMALL = dataclasses.replace(PROPOFOL_PUMP, syringe_volume_x10_ml=100)
#: a 65.5 s command timeout, for volume tests that advance without KEEPALIVEs
LONG = dataclasses.replace(PROPOFOL_PUMP, cmd_timeout_ms=65_535)


class Driver:
    """A controller stand-in: numbers CmdSeq like the real one."""

    def __init__(self, pump: SyringePump) -> None:
        self.pump = pump
        self.seq = 0

    def send(self, t_s: float, command: PumpCommand, argument: int = 0) -> CommandResult:
        if command is not C.KEEPALIVE:
            self.seq = (self.seq + 1) % 256
        return self.pump.handle_command(t_s, command, self.seq, argument)

    def run_at(self, t_s: float, rate_ul_h: int) -> None:
        assert self.send(t_s, C.SET_RATE, rate_ul_h) is CommandResult.ACCEPTED
        assert self.send(t_s, C.RUN) is CommandResult.ACCEPTED

    def keepalive_until(self, t_from_s: int, t_to_s: int, heartbeat: bool = False) -> None:
        """A KEEPALIVE (and a heartbeat if asked) at every whole second of the range."""
        for t in range(t_from_s, t_to_s + 1):
            if heartbeat:
                self.pump.heartbeat_received(t)
            self.send(t, C.KEEPALIVE)


def operational(config: PumpConfig = PROPOFOL_PUMP, t_s: float = 0.0) -> SyringePump:
    pump = SyringePump(config, t0_s=t_s)
    pump.boot(t_s)
    assert pump.nmt_command(t_s, NmtCommand.START) is NmtState.OPERATIONAL
    return pump


def codes(pump: SyringePump) -> list[EmcyCode]:
    return [e.code for e in pump.take_emcy()]


# ------------------------------------------------------------------------------ configuration


def test_defaults_are_those_of_the_object_dictionary() -> None:
    for cfg, drug, conc in ((PROPOFOL_PUMP, 1, 20000), (REMIFENTANIL_PUMP, 2, 50)):
        assert cfg.drug_code == drug
        assert cfg.concentration_ug_ml == conc
        assert cfg.syringe_volume_x10_ml == 500
        assert cfg.syringe_volume_ul == 50_000
        assert cfg.max_rate_ul_h == 1_200_000
        assert cfg.cmd_timeout_ms == 3000
        assert cfg.fallback is FallbackPolicy.STOP
        assert cfg.hold_max_s == 60
        assert cfg.consumer_heartbeat_entry == 0x00010BB8
    assert DRUG_OF_CODE[PROPOFOL_PUMP.drug_code] is Drug.PROPOFOL
    assert DRUG_OF_CODE[REMIFENTANIL_PUMP.drug_code] is Drug.REMIFENTANIL


def test_defaults_and_limits_agree_with_the_eds() -> None:
    # the EDS of protocols/ (loaded by the canopen package) is the independent peer
    for node, cfg in (
        (NODE_PROPOFOL_PUMP, PROPOFOL_PUMP),
        (NODE_REMIFENTANIL_PUMP, REMIFENTANIL_PUMP),
    ):
        od = pump_object_dictionary(node)
        for f in dataclasses.fields(PumpConfig):
            index, subindex = f.metadata["od"]
            entry: Any = od[index]
            if subindex:
                entry = entry[subindex]
            assert isinstance(entry, ODVariable)
            if index == 0x1016:
                assert entry.default == cfg.consumer_heartbeat_entry
                continue
            assert entry.default == getattr(cfg, f.name), f.name
            lo, hi = f.metadata["range"]
            assert entry.min is None or entry.min == lo, f.name
            assert entry.max is None or entry.max == hi, f.name


def test_od_indices_in_the_field_metadata() -> None:
    od = {f.name: f.metadata["od"] for f in dataclasses.fields(PumpConfig)}
    assert od["drug_code"] == (0x2000, 0)
    assert od["concentration_ug_ml"] == (0x2001, 0)
    assert od["syringe_volume_x10_ml"] == (0x2002, 0)
    assert od["max_rate_ul_h"] == (0x2003, 0)
    assert od["cmd_timeout_ms"] == (0x2004, 0)
    assert od["fallback"] == (0x2005, 0)
    assert od["hold_max_s"] == (0x2006, 0)
    assert od["consumer_heartbeat_ms"] == (0x1016, 1)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"concentration_ug_ml": 0}, "concentration_ug_ml: 0 is below the minimum 1 ug/mL"),
        (
            {"max_rate_ul_h": 16_777_216},
            "max_rate_ul_h: 16777216 exceeds the maximum 16777215 uL/h",
        ),
        ({"drug_code": 3}, "drug_code: 3 exceeds the maximum 2"),
        ({"syringe_volume_x10_ml": 0}, "syringe_volume_x10_ml: 0 is below the minimum 1 0.1 mL"),
        ({"cmd_timeout_ms": 70_000}, "cmd_timeout_ms: 70000 exceeds the maximum 65535 ms"),
        ({"fallback": 2}, "fallback: 2 exceeds the maximum 1"),
        ({"hold_max_s": -1}, "hold_max_s: -1 is below the minimum 0 s"),
        ({"consumer_heartbeat_ms": 65_536}, "consumer_heartbeat_ms: 65536 exceeds the maximum"),
        ({"heartbeat_producer_id": 0}, "heartbeat_producer_id: 0 is below the minimum 1"),
        ({"concentration_ug_ml": 20.5}, "concentration_ug_ml: must be an integer, got 20.5"),
        ({"hold_max_s": True}, "hold_max_s: must be an integer, got True"),
    ],
)
def test_config_validation_names_field_limit_value(change: dict[str, Any], message: str) -> None:
    with pytest.raises(PumpError, match=message.replace("(", r"\(").replace(".", r"\.")):
        dataclasses.replace(PROPOFOL_PUMP, **change)


def test_config_enums_are_coerced() -> None:
    cfg = PumpConfig(drug_code=2, concentration_ug_ml=50, fallback=1)  # type: ignore[arg-type]
    assert cfg.drug_code is DrugCode.REMIFENTANIL
    assert cfg.fallback is FallbackPolicy.HOLD


# ------------------------------------------------------------------------------ conversions


def test_conversions_at_the_paper_bounds() -> None:
    # 1200 mL/h of 20 mg/mL = 24 g/h = 6.667 mg/s; of 50 ug/mL = 60 mg/h = 16.67 ug/s
    assert mg_s_from_ul_h(1_200_000, 20_000) == pytest.approx(20.0 / 3.0, rel=1e-15)
    assert ug_s_from_ul_h(1_200_000, 50) == pytest.approx(50.0 / 3.0, rel=1e-15)
    assert round(mg_s_from_ul_h(1_200_000, 20_000), 3) == 6.667
    assert round(ug_s_from_ul_h(1_200_000, 50), 2) == 16.67
    assert PROPOFOL_PUMP.max_drug_rate_ug_s == pytest.approx(20_000.0 / 3.0, rel=1e-15)
    assert REMIFENTANIL_PUMP.max_drug_rate_ug_s == pytest.approx(50.0 / 3.0, rel=1e-15)
    assert ul_h_from_mg_s(20.0 / 3.0, 20_000) == 1_200_000
    assert ul_h_from_ug_s(50.0 / 3.0, 50) == 1_200_000
    # the paper's rounded bounds lie slightly above the pump's maximum: clip before commanding
    assert ul_h_from_mg_s(6.67, 20_000) == 1_200_600  # 6.67 / 20 mL/s * 3.6e6
    assert ul_h_from_ug_s(16.67, 50) == 1_200_240  # 16.67 / 50 mL/s * 3.6e6


def test_conversion_rounds_to_nearest_ul_h_halves_up() -> None:
    # at 3 600 000 ug/mL one ug/s is exactly one uL/h
    conc = 3_600_000
    assert ul_h_from_ug_s(2.5, conc) == 3
    assert ul_h_from_ug_s(1.5, conc) == 2
    assert ul_h_from_ug_s(2.49, conc) == 2
    assert ul_h_from_ug_s(0.0, conc) == 0
    # 12.5 mL/h of propofol (the PROTOCOL.md reference frame)
    assert ul_h_from_mg_s(12_500 * 20_000 / 3.6e9, 20_000) == 12_500
    # 0.0001 mg/s of 20 mg/mL = 18 uL/h exactly
    assert ul_h_from_mg_s(0.0001, 20_000) == 18


@settings(max_examples=400, deadline=None)
@given(
    st.integers(-(10**9), 10**9),
    st.one_of(
        st.floats(0.0, 1.0, exclude_max=True),  # anywhere between two integers
        st.floats(-1e-6, 1e-6).map(lambda d: 0.5 + d),  # within a hair of a half
    ),
)
def test_round_half_up_is_the_nine_decimal_rule(n: int, fraction: float) -> None:
    # the shortcut away from halves gives what rounding to 9 decimals first gives
    x = n + fraction
    assert round_half_up(x) == math.floor(round(x, 9) + 0.5)
    assert round_half_up(-x) == math.floor(round(-x, 9) + 0.5)


def test_round_half_up_rounds_a_decimal_half_up() -> None:
    assert round_half_up(2.675 * 100) == 268  # 267.49999999999997
    assert (round_half_up(0.5), round_half_up(-0.5), round_half_up(1.4999999)) == (1, 0, 1)


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: ul_h_from_mg_s(-1.0, 20_000), "drug_rate_mg_s: must be finite and >= 0"),
        (lambda: ul_h_from_ug_s(float("nan"), 50), "drug_rate_ug_s: must be finite and >= 0"),
        (lambda: ul_h_from_ug_s(1.0, 0), "concentration_ug_ml: must be finite and > 0"),
    ],
)
def test_conversion_refuses_bad_input(call: object, message: str) -> None:
    with pytest.raises(UnitError, match=message):
        call()  # type: ignore[operator]


@given(
    st.floats(min_value=0.0, max_value=10.0, allow_nan=False),
    st.sampled_from([20_000, 10_000, 50, 20]),
)
def test_conversion_error_is_at_most_half_a_ul_h(rate_mg_s: float, conc: int) -> None:
    back = mg_s_from_ul_h(ul_h_from_mg_s(rate_mg_s, conc), conc)
    assert abs(back - rate_mg_s) <= mg_s_from_ul_h(0.5, conc) * (1 + 1e-9) + 1e-15


# ------------------------------------------------------------------------------ NMT


def test_new_pump_boots_then_is_pre_operational() -> None:
    pump = SyringePump(PROPOFOL_PUMP)
    assert pump.nmt_state is NmtState.BOOTUP
    assert pump.nmt_command(0.0, NmtCommand.START) is NmtState.BOOTUP  # not listening yet
    pump.boot(0.0)
    assert pump.nmt_state is NmtState.PRE_OPERATIONAL
    with pytest.raises(PumpStateError, match="boot needs BOOTUP"):
        pump.boot(0.0)


def test_commands_are_not_processed_outside_operational() -> None:
    pump = SyringePump(PROPOFOL_PUMP)
    pump.boot(0.0)
    assert pump.handle_command(0.0, C.SET_RATE, 1, 1000) is CommandResult.IGNORED
    assert pump.handle_command(0.0, C.RUN, 2) is CommandResult.IGNORED
    status = pump.publish_status(1.0)
    assert status.state is PumpState.STOPPED
    assert status.alarms == PumpAlarm.NOT_OPERATIONAL
    assert status.cmd_seq_ack == 0
    assert pump.set_rate_ul_h == 0
    assert pump.take_emcy() == []


@pytest.mark.parametrize("command", [NmtCommand.STOP, NmtCommand.ENTER_PRE_OPERATIONAL])
def test_nmt_stop_or_pre_operational_stops_the_infusion_at_once(command: NmtCommand) -> None:
    pump = operational(LONG)
    Driver(pump).run_at(0.0, 36_000)  # 10 uL/s
    pump.advance(10.0)
    assert pump.nmt_command(10.0, command) is not NmtState.OPERATIONAL
    assert pump.state is PumpState.STOPPED
    assert pump.rate_ul_h == 0
    assert pump.advance(20.0).volume_ul == 0.0
    assert pump.infused_ul == pytest.approx(100.0, abs=1e-9)
    assert pump.status.alarms & PumpAlarm.NOT_OPERATIONAL
    # back to operational: no automatic resumption, and the deadman is not armed by itself
    pump.nmt_command(20.0, NmtCommand.START)
    assert pump.state is PumpState.STOPPED
    assert pump.advance(100.0).volume_ul == 0.0
    assert pump.status.alarms == NO_ALARM


def test_nmt_stop_in_the_middle_of_an_advance_interval() -> None:
    pump = operational()
    Driver(pump).run_at(0.0, 36_000)
    pump.nmt_command(2.5, NmtCommand.STOP)  # integrates [0, 2.5] first
    delivery = pump.advance(3.0)
    assert delivery.volume_ul == pytest.approx(25.0, abs=1e-9)
    assert delivery.mean_rate_ul_h == pytest.approx(25.0 * 3600 / 3.0)


def test_reset_node_clears_the_application_state() -> None:
    pump = operational(LONG)
    driver = Driver(pump)
    driver.run_at(0.0, 36_000)
    pump.advance(10.0)
    assert pump.nmt_command(10.0, NmtCommand.RESET_NODE) is NmtState.PRE_OPERATIONAL
    assert pump.status.cmd_seq_ack == 0
    assert pump.set_rate_ul_h == 0
    assert pump.state is PumpState.STOPPED
    assert pump.infused_ul == pytest.approx(100.0)  # the volume counter survives
    pump.nmt_command(10.0, NmtCommand.START)
    # the CmdSeq history is gone: seq 1 again is a new command
    assert pump.handle_command(10.0, C.SET_RATE, 1, 500) is CommandResult.ACCEPTED


def test_reset_communication_keeps_the_application_state() -> None:
    pump = operational()
    Driver(pump).run_at(0.0, 36_000)
    pump.nmt_command(1.0, NmtCommand.RESET_COMMUNICATION)
    assert pump.nmt_state is NmtState.PRE_OPERATIONAL
    assert pump.set_rate_ul_h == 36_000
    assert pump.status.cmd_seq_ack == 2
    assert pump.state is PumpState.STOPPED


# ------------------------------------------------------------------------------ commands


def test_set_rate_and_run() -> None:
    pump = operational()
    assert pump.handle_command(0.0, C.SET_RATE, 7, 12_500) is CommandResult.ACCEPTED
    status = pump.publish_status(0.0)
    assert (status.state, status.rate_ul_h, status.cmd_seq_ack) == (PumpState.STOPPED, 0, 7)
    assert pump.handle_command(0.0, C.RUN, 8) is CommandResult.ACCEPTED
    status = pump.publish_status(0.0)
    # PROTOCOL.md reference frame: INFUSING at 12.5 mL/h (and CmdSeqAck 8 after the RUN)
    assert (status.state, status.rate_ul_h, status.cmd_seq_ack) == (PumpState.INFUSING, 12_500, 8)
    assert status.alarms == NO_ALARM
    assert pump.drug_rate_ug_s == pytest.approx(12_500 * 20_000 / 3.6e6)


def test_set_rate_above_the_maximum_is_rejected() -> None:
    pump = operational()
    driver = Driver(pump)
    driver.run_at(0.0, 100_000)
    pump.publish_status(0.0)
    pump.take_emcy()
    assert driver.send(1.0, C.SET_RATE, MAX + 1) is CommandResult.REJECTED
    assert pump.rate_ul_h == 100_000
    assert pump.status_changed
    status = pump.publish_status(1.0)
    assert status.alarms == PumpAlarm.COMMAND_REJECTED
    assert status.cmd_seq_ack == 2
    assert status.rate_ul_h == 100_000
    (event,) = pump.take_emcy()
    assert event.code == EmcyCode.COMMAND_REJECTED == 0xFF01
    assert event.t_s == 1.0
    assert "rate_ul_h: 1200001 exceeds the maximum 1200000 uL/h" in event.text
    assert event.error_register == ErrorRegister.GENERIC | ErrorRegister.MANUFACTURER
    # bit4 is in the next status only
    assert pump.publish_status(2.0).alarms == NO_ALARM
    # the maximum itself is fine
    assert driver.send(2.0, C.SET_RATE, MAX) is CommandResult.ACCEPTED
    assert pump.rate_ul_h == MAX


def test_repeats_of_a_command_are_ignored() -> None:
    pump = operational()
    assert pump.handle_command(0.0, C.SET_RATE, 5, 1000) is CommandResult.ACCEPTED
    assert pump.handle_command(1.0, C.SET_RATE, 5, 1000) is CommandResult.REPEAT
    assert pump.handle_command(1.0, C.KEEPALIVE, 5) is CommandResult.ACCEPTED
    assert pump.handle_command(1.0, C.KEEPALIVE, 99) is CommandResult.ACCEPTED  # seq ignored
    assert pump.take_emcy() == []
    # the same CmdSeq for another command is a sender error
    assert pump.handle_command(2.0, C.SET_RATE, 5, 2000) is CommandResult.REJECTED
    assert pump.set_rate_ul_h == 1000
    assert codes(pump) == [EmcyCode.COMMAND_REJECTED]
    assert pump.status.cmd_seq_ack == 5
    # a repeat of a rejected command is not re-evaluated (no second EMCY)
    assert pump.handle_command(3.0, C.RUN, 6, 1) is CommandResult.REJECTED  # argument must be 0
    assert pump.handle_command(4.0, C.RUN, 6, 1) is CommandResult.REPEAT
    assert codes(pump) == [EmcyCode.COMMAND_REJECTED]
    assert pump.state is PumpState.STOPPED
    # CmdSeq wraps: 255 then 0 are new commands
    assert pump.handle_command(5.0, C.SET_RATE, 255, 10) is CommandResult.ACCEPTED
    assert pump.handle_command(5.0, C.SET_RATE, 0, 20) is CommandResult.ACCEPTED
    assert pump.status.cmd_seq_ack == 0
    assert pump.set_rate_ul_h == 20


def test_keepalive_does_not_change_the_ack() -> None:
    pump = operational()
    pump.handle_command(0.0, C.SET_RATE, 9, 1000)
    pump.handle_command(1.0, C.KEEPALIVE, 0)
    assert pump.status.cmd_seq_ack == 9


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("cmd_seq", 256, "cmd_seq: 256 is outside 0..255"),
        ("argument", -1, "argument: -1 is outside 0..4294967295"),
        ("argument", 1.5, "argument: must be an integer"),
        ("command", 8, "command: 8 is not a PUMP_CMD code"),
    ],
)
def test_malformed_command_values_are_refused(field: str, value: object, message: str) -> None:
    pump = operational()
    kwargs: dict[str, Any] = {"command": C.SET_RATE, "cmd_seq": 1, "argument": 0}
    kwargs[field] = value
    with pytest.raises(PumpError, match=message):
        pump.handle_command(0.0, **kwargs)


def test_set_rate_while_infusing_takes_effect_at_once() -> None:
    pump = operational(LONG)
    driver = Driver(pump)
    driver.run_at(0.0, 3600)  # 1 uL/s
    pump.advance(10.0)
    driver.send(10.0, C.SET_RATE, 7200)  # 2 uL/s
    delivery = pump.advance(20.0)
    assert pump.infused_ul == pytest.approx(30.0, abs=1e-9)
    assert delivery.volume_ul == pytest.approx(20.0, abs=1e-9)
    assert delivery.mean_rate_ul_h == pytest.approx(7200.0)
    assert delivery.drug_ug == pytest.approx(20.0 * 20.0)  # 20 uL of 20 ug/uL
    assert delivery.mean_drug_rate_mg_s == pytest.approx(0.04)


def test_stop_keeps_the_set_rate_for_the_next_run() -> None:
    pump = operational(LONG)
    driver = Driver(pump)
    driver.run_at(0.0, 3600)
    assert driver.send(5.0, C.STOP) is CommandResult.ACCEPTED
    assert pump.state is PumpState.STOPPED
    assert driver.send(6.0, C.STOP) is CommandResult.ACCEPTED  # no-op
    assert driver.send(10.0, C.RUN) is CommandResult.ACCEPTED
    assert driver.send(10.0, C.RUN) is CommandResult.ACCEPTED  # no-op
    pump.advance(20.0)
    assert pump.infused_ul == pytest.approx(15.0, abs=1e-9)


def test_run_at_rate_zero_is_infusing_nothing() -> None:
    pump = operational(LONG)
    driver = Driver(pump)
    assert driver.send(0.0, C.RUN) is CommandResult.ACCEPTED
    assert pump.status.state is PumpState.INFUSING
    assert pump.advance(10.0).volume_ul == 0.0


def test_bolus_from_infusing_returns_to_infusing() -> None:
    pump = operational(LONG)
    driver = Driver(pump)
    driver.run_at(0.0, 3600)  # 1 uL/s
    pump.advance(10.0)
    # 1000 uL at 1 200 000 uL/h (1000/3 uL/s) takes exactly 3 s
    assert driver.send(10.0, C.BOLUS, 1000) is CommandResult.ACCEPTED
    assert pump.status.state is PumpState.BOLUS
    assert pump.status.rate_ul_h == MAX
    pump.advance(12.9)
    assert pump.state is PumpState.BOLUS
    delivery = pump.advance(20.0)
    assert pump.state is PumpState.INFUSING
    assert pump.rate_ul_h == 3600
    # [10, 12.9]: 2.9 s of bolus; [12.9, 13]: the rest; [13, 20]: 7 s at 1 uL/s
    assert pump.infused_ul == pytest.approx(10.0 + 1000.0 + 7.0, abs=1e-9)
    assert delivery.volume_ul == pytest.approx(1000.0 - 2.9 * 1000.0 / 3.0 + 7.0, abs=1e-9)


def test_bolus_from_stopped_returns_to_stopped_and_run_during_bolus() -> None:
    pump = operational(LONG)
    driver = Driver(pump)
    driver.send(0.0, C.SET_RATE, 3600)
    driver.send(0.0, C.BOLUS, 1000)
    pump.advance(10.0)
    assert pump.state is PumpState.STOPPED
    assert pump.infused_ul == pytest.approx(1000.0, abs=1e-9)
    # RUN during a bolus: it returns to INFUSING; SET_RATE during it is the rate to return to
    driver.send(10.0, C.BOLUS, 1000)
    assert driver.send(11.0, C.RUN) is CommandResult.ACCEPTED
    assert driver.send(11.0, C.SET_RATE, 7200) is CommandResult.ACCEPTED
    assert pump.rate_ul_h == MAX
    pump.advance(23.0)  # bolus ends at 13, then 10 s at 2 uL/s
    assert pump.state is PumpState.INFUSING
    assert pump.infused_ul == pytest.approx(2000.0 + 20.0, abs=1e-9)


def test_bolus_rejections_and_stop_during_bolus() -> None:
    pump = operational(LONG)
    driver = Driver(pump)
    assert driver.send(0.0, C.BOLUS, 0) is CommandResult.REJECTED
    assert driver.send(0.0, C.BOLUS, 50_001) is CommandResult.REJECTED  # above the syringe
    assert driver.send(0.0, C.BOLUS, 3000) is CommandResult.ACCEPTED
    assert driver.send(1.0, C.BOLUS, 3000) is CommandResult.REJECTED  # already in a bolus
    texts = [e.text for e in pump.take_emcy()]
    assert "volume_ul: 0 is below the minimum 1 uL" in texts[0]
    assert "volume_ul: 50001 exceeds the syringe volume 50000 uL" in texts[1]
    assert "not allowed in state BOLUS" in texts[2]
    assert driver.send(2.0, C.STOP) is CommandResult.ACCEPTED
    pump.advance(30.0)
    assert pump.state is PumpState.STOPPED
    assert pump.infused_ul == pytest.approx(2000.0 / 3.0, abs=1e-9)  # 2 s at 1000/3 uL/s


def test_reset_volume_restarts_the_infused_counter_only() -> None:
    pump = operational()
    driver = Driver(pump)
    driver.run_at(0.0, 36_000)  # 10 uL/s
    driver.keepalive_until(1, 100)
    assert pump.volume.volume_infused_ul == 1000
    assert pump.volume.syringe_remaining_x10_ml == 490  # 49 000 uL
    assert driver.send(100.0, C.RESET_VOLUME) is CommandResult.ACCEPTED
    assert pump.volume.volume_infused_ul == 0
    assert pump.state is PumpState.INFUSING
    driver.keepalive_until(101, 150)
    assert pump.volume.volume_infused_ul == 500
    assert pump.volume.syringe_remaining_x10_ml == 485
    assert pump.remaining_ul == pytest.approx(48_500.0, abs=1e-9)


def test_volume_output_rounds_to_nearest() -> None:
    pump = operational(LONG)
    driver = Driver(pump)
    driver.run_at(0.0, 3600)  # 1 uL/s
    pump.advance(2.5)
    assert pump.volume.volume_infused_ul == 3  # 2.5 -> 3, halves up
    pump.advance(2.6)
    assert pump.volume.volume_infused_ul == 3
    assert pump.volume.syringe_remaining_x10_ml == 500  # 49 997.4 uL -> 499.974 -> 500
    pump.advance(50.0)  # 49 950 uL -> 499.5 -> 500
    assert pump.volume.syringe_remaining_x10_ml == 500
    pump.advance(50.1)
    assert pump.volume.syringe_remaining_x10_ml == 499


@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.floats(min_value=0.001, max_value=30.0, allow_nan=False),
            st.integers(min_value=0, max_value=MAX),
        ),
        min_size=1,
        max_size=20,
    )
)
def test_volume_is_exact_for_piecewise_constant_rates(steps: list[tuple[float, int]]) -> None:
    cfg = dataclasses.replace(LONG, syringe_volume_x10_ml=65_535, consumer_heartbeat_ms=0)
    pump = operational(cfg)
    driver = Driver(pump)
    driver.send(0.0, C.RUN)
    t = 0.0
    expected_ul = 0.0
    for dt, rate in steps:
        driver.send(t, C.SET_RATE, rate)
        delivery = pump.advance(t + dt)
        assert delivery.volume_ul == pytest.approx(rate * dt / 3600.0, rel=1e-9, abs=1e-9)
        assert delivery.mean_drug_rate_ug_s == pytest.approx(
            ug_s_from_ul_h(rate, 20_000), rel=1e-9, abs=1e-9
        )
        expected_ul += rate * dt / 3600.0
        t += dt
    assert pump.state is PumpState.INFUSING
    assert pump.infused_ul == pytest.approx(expected_ul, rel=1e-9, abs=1e-9)
    assert pump.remaining_ul == pytest.approx(6_553_500.0 - expected_ul, rel=1e-12)


# ------------------------------------------------------------------------------ syringe level


def test_near_empty_at_ten_percent_and_empty_stops_at_exact_volume() -> None:
    pump = operational(SMALL)
    driver = Driver(pump)
    driver.run_at(0.0, 360_000)  # 100 uL/s out of 10 000 uL
    for t in range(1, 90):
        driver.send(float(t), C.KEEPALIVE)
        pump.advance(float(t))
        assert not pump.status.alarms & PumpAlarm.SYRINGE_NEAR_EMPTY, t
    pump.advance(90.0)  # 1000 uL = 10 % left
    assert pump.status.alarms & PumpAlarm.SYRINGE_NEAR_EMPTY
    assert pump.state is PumpState.INFUSING
    (event,) = pump.take_emcy()
    assert (event.code, event.t_s) == (EmcyCode.NEAR_EMPTY, 90.0)
    assert event.error_register == ErrorRegister.GENERIC | ErrorRegister.MANUFACTURER
    for t in range(90, 100):
        driver.send(float(t), C.KEEPALIVE)
    pump.advance(99.5)
    delivery = pump.advance(100.5)  # empties at 100.0, inside the interval
    assert delivery.volume_ul == pytest.approx(50.0, abs=1e-9)
    assert delivery.mean_rate_ul_h == pytest.approx(180_000.0)
    assert delivery.mean_drug_rate_ug_s == pytest.approx(50.0 * 20.0)
    assert pump.remaining_ul == 0.0
    assert pump.infused_ul == pytest.approx(10_000.0, abs=1e-9)
    status = pump.status
    assert status.state is PumpState.ALARM
    assert status.rate_ul_h == 0
    assert status.alarms == PumpAlarm.SYRINGE_NEAR_EMPTY | PumpAlarm.SYRINGE_EMPTY
    (event,) = pump.take_emcy()
    assert (event.code, event.t_s) == (EmcyCode.EMPTY, 100.0)
    assert pump.volume.syringe_remaining_x10_ml == 0
    assert pump.volume.volume_infused_ul == 10_000


def test_default_syringe_at_maximum_rate_hand_computed() -> None:
    # 50 000 uL at 1000/3 uL/s: near empty (5000 uL left) at 135 s, empty at 150 s
    pump = operational()
    driver = Driver(pump)
    driver.run_at(0.0, MAX)
    for t in range(1, 150):
        driver.send(float(t), C.KEEPALIVE)
        pump.heartbeat_received(float(t))
        pump.advance(float(t))
        assert bool(pump.status.alarms & PumpAlarm.SYRINGE_NEAR_EMPTY) is (t >= 135), t
    delivery = pump.advance(150.5)  # 333.33 uL left at 149 s, empty at 150 s
    assert delivery.volume_ul == pytest.approx(1000.0 / 3.0, rel=1e-9)
    assert delivery.mean_drug_rate_ug_s == pytest.approx(1000.0 / 3.0 * 20.0 / 1.5, rel=1e-9)
    assert [(e.code, e.t_s) for e in pump.take_emcy()] == [
        (EmcyCode.NEAR_EMPTY, pytest.approx(135.0)),
        (EmcyCode.EMPTY, pytest.approx(150.0)),
    ]
    assert pump.infused_ul == pytest.approx(50_000.0, rel=1e-12)


def test_empty_syringe_needs_a_new_syringe_then_clear_alarm() -> None:
    pump = operational(SMALL)
    driver = Driver(pump)
    driver.run_at(0.0, 360_000)
    for t in range(1, 101):
        driver.send(float(t), C.KEEPALIVE)
    assert pump.state is PumpState.ALARM
    pump.take_emcy()
    assert driver.send(100.0, C.RUN) is CommandResult.REJECTED
    assert driver.send(100.0, C.CLEAR_ALARM) is CommandResult.REJECTED
    assert "cause persists: syringe empty" in pump.take_emcy()[1].text
    pump.publish_status(100.0)  # carries bit4 of the rejections
    pump.load_syringe(101.0)
    assert pump.status.alarms == NO_ALARM
    assert pump.state is PumpState.ALARM  # until CLEAR_ALARM
    assert driver.send(101.0, C.CLEAR_ALARM) is CommandResult.ACCEPTED
    assert pump.state is PumpState.STOPPED
    assert driver.send(101.0, C.RUN) is CommandResult.ACCEPTED
    assert pump.rate_ul_h == 360_000
    with pytest.raises(PumpStateError, match="load_syringe needs STOPPED or ALARM, not INFUSING"):
        pump.load_syringe(102.0)
    with pytest.raises(PumpError, match=r"volume_ul: 20000 is outside 0\.\.10000 uL"):
        SyringePump(SMALL).load_syringe(0.0, 20_000)


def test_loading_a_partly_filled_syringe_raises_near_empty() -> None:
    pump = operational(SMALL)
    pump.load_syringe(0.0, 500.0)
    assert pump.status.alarms == PumpAlarm.SYRINGE_NEAR_EMPTY
    assert codes(pump) == [EmcyCode.NEAR_EMPTY]
    pump.load_syringe(1.0)
    assert pump.status.alarms == NO_ALARM
    assert codes(pump) == [EmcyCode.NO_ERROR]


# ------------------------------------------------------------------------------ deadman


def test_deadman_stop_policy() -> None:
    pump = operational()
    driver = Driver(pump)
    driver.run_at(0.0, 36_000)  # 10 uL/s
    driver.send(1.0, C.KEEPALIVE)
    driver.send(2.0, C.KEEPALIVE)  # deadline 5.0
    pump.advance(4.999)
    assert pump.state is PumpState.INFUSING
    assert pump.take_emcy() == []
    delivery = pump.advance(10.0)  # the timeout happens inside the interval
    assert delivery.volume_ul == pytest.approx(10.0 * 0.001, abs=1e-9)
    assert pump.infused_ul == pytest.approx(50.0, abs=1e-9)
    status = pump.status
    assert status.state is PumpState.ALARM
    assert status.alarms == PumpAlarm.COMMAND_TIMEOUT
    assert status.rate_ul_h == 0
    assert pump.set_rate_ul_h == 0
    (event,) = pump.take_emcy()
    assert (event.code, event.t_s) == (EmcyCode.HEARTBEAT, 5.0)
    assert event.code == 0x8130
    assert event.error_register == ErrorRegister.GENERIC | ErrorRegister.COMMUNICATION


def test_deadman_fires_at_exactly_the_timeout() -> None:
    pump = operational()
    driver = Driver(pump)
    driver.run_at(0.0, 36_000)
    # a command at t = 3.0 comes after the pump has reached 3.0: too late
    assert driver.send(3.0, C.KEEPALIVE) is CommandResult.ACCEPTED
    assert pump.status.alarms & PumpAlarm.COMMAND_TIMEOUT
    assert pump.state is PumpState.ALARM


def test_deadman_hold_policy_respects_hold_max() -> None:
    pump = operational(dataclasses.replace(PROPOFOL_PUMP, fallback=FallbackPolicy.HOLD))
    driver = Driver(pump)
    driver.run_at(0.0, 36_000)
    driver.send(2.0, C.KEEPALIVE)  # deadline 5.0, hold until 65.0
    pump.advance(64.0)
    status = pump.status
    assert status.state is PumpState.INFUSING
    assert status.rate_ul_h == 36_000
    assert status.alarms == PumpAlarm.COMMAND_TIMEOUT
    assert codes(pump) == [EmcyCode.HEARTBEAT]
    pump.advance(200.0)
    assert pump.state is PumpState.ALARM
    assert pump.rate_ul_h == 0
    assert pump.infused_ul == pytest.approx(650.0, abs=1e-9)  # 65 s at 10 uL/s
    (event,) = pump.take_emcy()
    assert (event.code, event.t_s) == (EmcyCode.HOLD_EXPIRED, 65.0)


def test_hold_with_zero_hold_max_or_nothing_running_stops_at_once() -> None:
    cfg = dataclasses.replace(PROPOFOL_PUMP, fallback=FallbackPolicy.HOLD, hold_max_s=0)
    pump = operational(cfg)
    Driver(pump).run_at(0.0, 36_000)
    pump.advance(10.0)
    assert pump.state is PumpState.ALARM
    assert pump.infused_ul == pytest.approx(30.0, abs=1e-9)
    pump = operational(dataclasses.replace(PROPOFOL_PUMP, fallback=FallbackPolicy.HOLD))
    Driver(pump).send(0.0, C.SET_RATE, 36_000)
    pump.advance(10.0)
    assert pump.state is PumpState.ALARM
    assert pump.infused_ul == 0.0


def test_hold_abandons_a_bolus_and_holds_the_basal_rate() -> None:
    pump = operational(dataclasses.replace(PROPOFOL_PUMP, fallback=FallbackPolicy.HOLD))
    driver = Driver(pump)
    driver.run_at(0.0, 36_000)
    driver.send(0.0, C.BOLUS, 40_000)  # 120 s at the maximum rate
    pump.advance(2.0)
    assert pump.state is PumpState.BOLUS
    pump.advance(6.0)  # the timeout at 3.0 abandons the bolus
    assert pump.state is PumpState.INFUSING
    assert pump.rate_ul_h == 36_000
    # 3 s of bolus, then 3 s at 10 uL/s
    assert pump.infused_ul == pytest.approx(1000.0 + 30.0, abs=1e-9)


def test_leaving_comm_fault_during_hold() -> None:
    pump = operational(dataclasses.replace(PROPOFOL_PUMP, fallback=FallbackPolicy.HOLD))
    driver = Driver(pump)
    driver.run_at(0.0, 36_000)
    pump.advance(10.0)  # fault at 3.0, holding
    pump.take_emcy()
    # the controller is back: liveness restored, but the fault stays until CLEAR_ALARM
    assert driver.send(10.0, C.KEEPALIVE) is CommandResult.ACCEPTED
    assert driver.send(10.0, C.SET_RATE, 1000) is CommandResult.REJECTED
    assert pump.rate_ul_h == 36_000
    assert driver.send(10.0, C.CLEAR_ALARM) is CommandResult.ACCEPTED
    status = pump.status
    assert status.state is PumpState.INFUSING
    assert status.alarms == PumpAlarm.COMMAND_REJECTED  # the SET_RATE rejection, until published
    assert codes(pump) == [EmcyCode.COMMAND_REJECTED, EmcyCode.NO_ERROR]
    driver.keepalive_until(11, 100, heartbeat=True)
    assert pump.state is PumpState.INFUSING  # the hold deadline (63 s) is gone
    assert pump.infused_ul == pytest.approx(1000.0, abs=1e-9)


def test_stop_during_hold_ends_the_hold() -> None:
    pump = operational(dataclasses.replace(PROPOFOL_PUMP, fallback=FallbackPolicy.HOLD))
    driver = Driver(pump)
    driver.run_at(0.0, 36_000)
    pump.advance(10.0)
    assert driver.send(10.0, C.STOP) is CommandResult.ACCEPTED
    assert pump.state is PumpState.ALARM
    assert pump.rate_ul_h == 0


def test_leaving_comm_fault_after_stop_fallback() -> None:
    pump = operational()
    driver = Driver(pump)
    driver.run_at(0.0, 36_000)
    pump.advance(10.0)
    assert driver.send(10.0, C.RUN) is CommandResult.REJECTED
    assert driver.send(10.0, C.CLEAR_ALARM) is CommandResult.ACCEPTED
    assert pump.status.state is PumpState.STOPPED
    assert pump.status.alarms == PumpAlarm.COMMAND_REJECTED
    assert pump.publish_status(10.0).alarms == PumpAlarm.COMMAND_REJECTED
    assert pump.publish_status(10.0).alarms == NO_ALARM
    assert driver.send(10.0, C.RUN) is CommandResult.ACCEPTED
    assert pump.rate_ul_h == 0  # the stop fallback zeroed the rate


def test_deadman_is_armed_by_the_first_command() -> None:
    pump = operational()
    pump.advance(100.0)
    assert pump.status.alarms == NO_ALARM
    pump.handle_command(100.0, C.KEEPALIVE, 0)
    pump.advance(103.0)
    assert pump.status.alarms == PumpAlarm.COMMAND_TIMEOUT
    assert pump.state is PumpState.ALARM


def test_heartbeat_loss_enters_comm_fault() -> None:
    pump = operational()
    driver = Driver(pump)
    driver.run_at(0.0, 36_000)
    pump.heartbeat_received(0.0)
    for t in range(1, 10):
        if t <= 2:
            pump.heartbeat_received(float(t))  # the last at 2.0: deadline 5.0
        driver.send(float(t), C.KEEPALIVE)
        if t == 4:
            assert pump.state is PumpState.INFUSING
    assert pump.state is PumpState.ALARM
    assert pump.status.alarms == PumpAlarm.COMMAND_TIMEOUT
    assert pump.infused_ul == pytest.approx(50.0, abs=1e-9)
    (event,) = pump.take_emcy()
    assert (event.code, event.t_s) == (EmcyCode.HEARTBEAT, 5.0)
    assert "heartbeat" in event.text
    # cannot clear while the heartbeat is still missing
    assert driver.send(9.0, C.CLEAR_ALARM) is CommandResult.REJECTED
    assert "controller heartbeat missing" in pump.take_emcy()[0].text
    pump.heartbeat_received(10.0)
    assert driver.send(10.0, C.CLEAR_ALARM) is CommandResult.ACCEPTED
    assert pump.state is PumpState.STOPPED


def test_heartbeat_monitoring_disabled_with_zero() -> None:
    pump = operational(dataclasses.replace(PROPOFOL_PUMP, consumer_heartbeat_ms=0))
    driver = Driver(pump)
    driver.run_at(0.0, 36_000)
    pump.heartbeat_received(0.0)
    for t in range(1, 20):
        driver.send(float(t), C.KEEPALIVE)
    assert pump.state is PumpState.INFUSING
    assert pump.status.alarms == NO_ALARM


def test_three_consecutive_dropped_frames_are_an_e2e_fault() -> None:
    pump = operational()
    driver = Driver(pump)
    driver.run_at(0.0, 36_000)
    pump.report_dropped_frame(0.5)
    pump.report_dropped_frame(0.6)
    assert pump.state is PumpState.INFUSING
    pump.report_dropped_frame(0.7)
    status = pump.status
    assert status.state is PumpState.ALARM
    assert status.alarms == PumpAlarm.E2E_FAULT
    assert status.alarms & COMM_FAULT
    (event,) = pump.take_emcy()
    assert (event.code, event.t_s) == (EmcyCode.HEARTBEAT, 0.7)
    assert event.error_register == ErrorRegister.GENERIC | ErrorRegister.COMMUNICATION
    assert pump.infused_ul == pytest.approx(7.0, abs=1e-9)
    # a valid frame ends the loss; CLEAR_ALARM then leaves the fault
    assert driver.send(1.0, C.CLEAR_ALARM) is CommandResult.ACCEPTED
    assert pump.status.alarms == NO_ALARM
    assert pump.dropped_frames_in_a_row == 0


def test_two_dropped_frames_then_a_valid_one_reset_the_count() -> None:
    pump = operational()
    driver = Driver(pump)
    driver.run_at(0.0, 36_000)
    for t in (0.2, 0.4):
        pump.report_dropped_frame(t)
    driver.send(0.5, C.KEEPALIVE)
    assert pump.dropped_frames_in_a_row == 0
    for t in (0.6, 0.8):
        pump.report_dropped_frame(t)
    assert pump.dropped_frames_in_a_row == 2
    assert pump.state is PumpState.INFUSING
    assert pump.status.alarms == NO_ALARM
    assert pump.take_emcy() == []


def test_dropped_frames_outside_operational_do_not_count() -> None:
    pump = SyringePump(PROPOFOL_PUMP)
    pump.boot(0.0)
    for t in (0.1, 0.2, 0.3):
        pump.report_dropped_frame(t)
    assert pump.dropped_frames_in_a_row == 0
    assert pump.status.alarms == PumpAlarm.NOT_OPERATIONAL


def test_several_fault_causes_each_send_an_emcy_once() -> None:
    pump = operational(dataclasses.replace(PROPOFOL_PUMP, fallback=FallbackPolicy.HOLD))
    driver = Driver(pump)
    driver.run_at(0.0, 36_000)
    for t in (0.1, 0.2, 0.3, 0.4, 0.5):
        pump.report_dropped_frame(t)
    pump.advance(10.0)  # the command timeout at 3.0 adds bit3, the hold continues
    assert pump.status.alarms == PumpAlarm.E2E_FAULT | PumpAlarm.COMMAND_TIMEOUT
    assert pump.state is PumpState.INFUSING
    assert [(e.code, e.t_s) for e in pump.take_emcy()] == [
        (EmcyCode.HEARTBEAT, 0.3),
        (EmcyCode.HEARTBEAT, 3.0),
    ]
    pump.advance(100.0)
    assert pump.state is PumpState.ALARM
    assert pump.infused_ul == pytest.approx(603.0, abs=1e-9)  # hold from 0.3 to 60.3


def test_leaving_operational_during_hold_stops_in_alarm() -> None:
    pump = operational(dataclasses.replace(PROPOFOL_PUMP, fallback=FallbackPolicy.HOLD))
    Driver(pump).run_at(0.0, 36_000)
    pump.advance(10.0)
    pump.nmt_command(10.0, NmtCommand.ENTER_PRE_OPERATIONAL)
    assert pump.state is PumpState.ALARM
    assert pump.advance(200.0).volume_ul == 0.0


# ------------------------------------------------------------------------------ alarms, EMCY


def test_occlusion_stops_and_clear_needs_the_cause_gone() -> None:
    pump = operational()
    driver = Driver(pump)
    driver.run_at(0.0, 36_000)
    pump.set_occlusion(1.0, True)
    assert pump.state is PumpState.ALARM
    assert pump.status.alarms == PumpAlarm.OCCLUSION
    pump.advance(1.5)
    assert pump.infused_ul == pytest.approx(10.0, abs=1e-9)
    assert driver.send(1.5, C.RUN) is CommandResult.REJECTED
    assert driver.send(1.5, C.CLEAR_ALARM) is CommandResult.REJECTED
    events = pump.take_emcy()
    assert [e.code for e in events] == [EmcyCode.OCCLUSION] + [EmcyCode.COMMAND_REJECTED] * 2
    assert "cause persists: occlusion present" in events[2].text
    assert events[0].error_register == ErrorRegister.GENERIC | ErrorRegister.MANUFACTURER
    pump.set_occlusion(1.8, False)
    assert pump.status.alarms == PumpAlarm.OCCLUSION | PumpAlarm.COMMAND_REJECTED  # latched
    assert driver.send(1.9, C.CLEAR_ALARM) is CommandResult.ACCEPTED
    assert pump.state is PumpState.STOPPED
    assert codes(pump) == [EmcyCode.NO_ERROR]
    assert pump.publish_status(2.0).alarms == PumpAlarm.COMMAND_REJECTED
    assert pump.status.alarms == NO_ALARM


def test_silence_alarm_and_a_new_alarm_sounds_again() -> None:
    pump = operational(SMALL)
    driver = Driver(pump)
    assert driver.send(0.0, C.SILENCE_ALARM) is CommandResult.ACCEPTED
    assert pump.status.alarms == NO_ALARM  # nothing to silence
    pump.load_syringe(0.0, 500.0)
    assert driver.send(0.0, C.SILENCE_ALARM) is CommandResult.ACCEPTED
    assert pump.status.alarms == PumpAlarm.SYRINGE_NEAR_EMPTY | PumpAlarm.SILENCED
    pump.set_occlusion(1.0, True)
    assert pump.status.alarms == PumpAlarm.SYRINGE_NEAR_EMPTY | PumpAlarm.OCCLUSION


def test_clear_alarm_with_nothing_to_clear_is_accepted() -> None:
    pump = operational()
    assert pump.handle_command(0.0, C.CLEAR_ALARM, 1) is CommandResult.ACCEPTED
    assert pump.take_emcy() == []
    assert pump.state is PumpState.STOPPED


def test_emcy_table_lists_every_code() -> None:
    # the codes the pump model raises: not the controller's, not the secure profile's (its bus)
    assert set(EMCY_CODES) == set(EmcyCode) - {
        EmcyCode.BIS_INVALID_OR_STALE,
        EmcyCode.SECURITY_REFUSED,
    }
    assert (EmcyCode.NO_ERROR, EmcyCode.HEARTBEAT, EmcyCode.COMMAND_REJECTED) == (0, 0x8130, 0xFF01)
    assert len({int(c) for c in EmcyCode}) == len(EmcyCode)


def test_status_changed_indication() -> None:
    pump = operational()
    driver = Driver(pump)
    assert pump.status_changed  # never published
    pump.publish_status(0.0)
    assert not pump.status_changed
    driver.send(0.0, C.SET_RATE, 1000)
    assert pump.status_changed  # CmdSeqAck changed
    pump.publish_status(0.0)
    driver.send(0.0, C.RUN)
    assert pump.status_changed
    pump.publish_status(1.0)
    pump.advance(2.0)
    assert not pump.status_changed  # volume moves, status does not


# ------------------------------------------------------------------------------ time, config


def test_time_must_not_go_back() -> None:
    pump = operational()
    pump.advance(5.0)
    with pytest.raises(PumpError, match=r"t_s: 4\.0 is before the pump's time 5\.0 s"):
        pump.advance(4.0)
    with pytest.raises(PumpError, match="t_s: must be finite"):
        pump.advance(float("inf"))


def test_zero_length_delivery() -> None:
    pump = operational()
    Driver(pump).run_at(0.0, 36_000)
    delivery = pump.advance(0.0)
    assert (delivery.volume_ul, delivery.mean_drug_rate_ug_s, delivery.mean_rate_ul_h) == (0, 0, 0)


def test_reconfigure_only_outside_operational() -> None:
    pump = operational()
    with pytest.raises(PumpStateError, match="reconfigure"):
        pump.reconfigure(0.0, REMIFENTANIL_PUMP)
    pump.nmt_command(0.0, NmtCommand.ENTER_PRE_OPERATIONAL)
    pump.reconfigure(0.0, SMALL)
    assert pump.config is SMALL
    assert pump.remaining_ul == 10_000.0


# ------------------------------------------------------------------------------ invariants

_ADVANCE = st.tuples(st.just("advance"), st.floats(min_value=0.0, max_value=4.0))
_CMD = st.tuples(
    st.just("cmd"),
    st.sampled_from([C.KEEPALIVE, C.RUN, C.RUN, C.SET_RATE, C.SET_RATE, C.BOLUS, C.CLEAR_ALARM])
    | st.sampled_from(list(PumpCommand)),
    st.sampled_from([MAX // 4, MAX // 2, MAX, 500, 1000]) | st.integers(0, 2 * MAX),
)
#: weighted towards advancing and commanding, so that infusions run into every event
_ACTIONS = st.one_of(
    _ADVANCE,
    _ADVANCE,
    _ADVANCE,
    _CMD,
    _CMD,
    _CMD,
    _CMD,
    st.tuples(st.just("drop"), st.just(0)),
    st.tuples(st.just("heartbeat"), st.just(0)),
    st.tuples(st.just("nmt"), st.sampled_from([NmtCommand.START] * 4 + list(NmtCommand))),
    st.tuples(st.just("occlusion"), st.sampled_from([False, False, False, True])),
)


@settings(max_examples=150, deadline=None)
@given(
    st.sampled_from([FallbackPolicy.STOP, FallbackPolicy.HOLD]),
    st.lists(_ACTIONS, min_size=1, max_size=80),
)
def test_invariants_under_random_operation(
    fallback: FallbackPolicy, actions: list[tuple[Any, ...]]
) -> None:
    cfg = dataclasses.replace(SMALL, syringe_volume_x10_ml=10, fallback=fallback, hold_max_s=5)
    pump = operational(cfg)
    driver = Driver(pump)
    driver.run_at(0.0, MAX // 2)  # 1000 uL in 6 s, near empty after 5.4 s
    t = 0.0
    delivered_ul = 0.0
    for action in actions:
        kind = action[0]
        if kind == "advance":
            t += float(action[1])
            delivered_ul += pump.advance(t).volume_ul
        elif kind == "cmd":
            command = PumpCommand(action[1])
            argument = int(action[2]) if command is C.SET_RATE else 0
            if command is C.BOLUS:
                argument = int(action[2]) % 1200
            driver.send(t, command, argument)
        elif kind == "drop":
            pump.report_dropped_frame(t)
        elif kind == "heartbeat":
            pump.heartbeat_received(t)
        elif kind == "nmt":
            pump.nmt_command(t, NmtCommand(action[1]))
        else:
            pump.set_occlusion(t, bool(action[1]))
        status = pump.publish_status(t)
        assert 0.0 <= pump.remaining_ul <= cfg.syringe_volume_ul
        assert 0 <= status.rate_ul_h <= cfg.max_rate_ul_h
        if pump.nmt_state is not NmtState.OPERATIONAL:
            assert status.rate_ul_h == 0
            assert status.state in (PumpState.STOPPED, PumpState.ALARM)
        assert bool(status.alarms & PumpAlarm.SYRINGE_NEAR_EMPTY) is (
            pump.remaining_ul <= cfg.near_empty_threshold_ul
        )
        if status.alarms & (PumpAlarm.SYRINGE_EMPTY | PumpAlarm.OCCLUSION):
            assert status.state is PumpState.ALARM
        if status.alarms & COMM_FAULT and status.state is not PumpState.ALARM:
            assert fallback is FallbackPolicy.HOLD
            assert status.state is PumpState.INFUSING
        if status.state is PumpState.ALARM:
            assert status.rate_ul_h == 0
    delivered_ul += pump.advance(t + 100.0).volume_ul
    assert delivered_ul == pytest.approx(cfg.syringe_volume_ul - pump.remaining_ul, abs=1e-6)
    for event in pump.take_emcy():
        assert event.code in EMCY_CODES


# ------------------------------------------------------------------------------ wire


def test_status_encodes_to_the_protocol_reference_frame() -> None:
    # PROTOCOL.md section 3: PUMP_STATUS propofol, INFUSING at 12.5 mL/h, CmdSeqAck 7, counter 1
    pump = operational()
    assert pump.handle_command(0.0, C.RUN, 6) is CommandResult.ACCEPTED
    assert pump.handle_command(0.0, C.SET_RATE, 7, 12_500) is CommandResult.ACCEPTED
    s = pump.publish_status(0.0)
    frame = PumpStatusFrame(
        NODE_PROPOFOL_PUMP, s.state, s.alarms, s.rate_ul_h, s.cmd_seq_ack, counter=1
    )
    assert frame.encode() == bytes.fromhex("ba 11 01 00 d4 30 00 07")


def test_volume_fits_the_wire_and_round_trips() -> None:
    pump = operational(LONG)
    Driver(pump).run_at(0.0, MAX)
    for t in range(0, 160, 7):
        pump.advance(float(t))
        v = pump.volume
        frame = PumpVolumeFrame(NODE_PROPOFOL_PUMP, v.volume_infused_ul, v.syringe_remaining_x10_ml)
        back = PumpVolumeFrame.decode(frame.cob_id, frame.encode())
        assert (back.volume_infused_ul, back.syringe_remaining_x10_ml) == (
            v.volume_infused_ul,
            v.syringe_remaining_x10_ml,
        )
