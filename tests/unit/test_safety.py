"""The controller's safety monitor (controllers.safety), rule by rule."""

from __future__ import annotations

from controllers.safety import SafetyKind, SafetyMonitor
from protocols.frames import NmtState, PumpAlarm, PumpState, PumpStatus

P = 0x21
BOOT = {
    "drug_code": 1,
    "concentration_ug_ml": 20_000,
    "max_rate_ul_h": 1_200_000,
    "cmd_timeout_ms": 3000,
    "fallback": 0,
}


def status(rate_ul_h: int, ack: int, state: PumpState = PumpState.INFUSING) -> PumpStatus:
    return PumpStatus(P, state, PumpAlarm(0), rate_ul_h, ack)


def monitor() -> SafetyMonitor:
    m = SafetyMonitor({P: BOOT})
    m.commanded(0.0, P, 1000, [1, 2])  # boot: SET_RATE 1000 (seq 1), RUN (seq 2)
    return m


def kinds(findings: list) -> list[SafetyKind]:  # type: ignore[type-arg]
    return [f.kind for f in findings]


def test_a_pump_that_follows_its_commands_gives_no_finding() -> None:
    m = monitor()
    op = {P: NmtState.OPERATIONAL}
    assert m.check(1.0, {P: status(1000, 2)}, op) == []
    m.commanded(1.0, P, 5000, [3])
    # the status of tick 2 shows the command of tick 1; one tick late is allowed too
    assert m.check(2.0, {P: status(1000, 2)}, op) == []
    assert m.check(3.0, {P: status(5000, 3)}, op) == []
    m.commanded(3.0, P, 0, [4])
    assert m.check(4.0, {P: status(5000, 3)}, op) == []  # the decrease not applied yet
    assert m.check(5.0, {P: status(0, 4)}, op) == []


def test_a_rate_above_what_was_commanded_is_a_finding_once() -> None:
    m = monitor()
    m.commanded(1.0, P, 0, [3])
    m.commanded(2.0, P, 0, [])
    m.commanded(3.0, P, 0, [])
    op = {P: NmtState.OPERATIONAL}
    findings = m.check(4.0, {P: status(1_200_000, 3)}, op)
    assert kinds(findings) == [SafetyKind.RATE_MISMATCH]
    assert findings[0].message.startswith("reports 1200000 uL/h, more than the 0 uL/h")
    assert m.check(5.0, {P: status(1_200_000, 3)}, op) == []  # reported once


def test_a_bolus_is_always_foreign() -> None:
    m = monitor()
    found = m.check(1.0, {P: status(1000, 2, PumpState.BOLUS)}, {P: NmtState.OPERATIONAL})
    assert kinds(found) == [SafetyKind.RATE_MISMATCH]
    assert "BOLUS" in found[0].message


def test_a_cmd_seq_the_controller_never_sent_is_a_foreign_command() -> None:
    m = monitor()
    found = m.check(1.0, {P: status(1000, 9)}, {P: NmtState.OPERATIONAL})
    assert kinds(found) == [SafetyKind.FOREIGN_COMMAND]
    assert found[0].message.startswith("CmdSeqAck 9: a CmdSeq the controller never sent")


def test_an_nmt_change_is_a_finding_and_asks_for_a_reread() -> None:
    m = monitor()
    assert m.check(1.0, {}, {P: NmtState.OPERATIONAL}) == []
    assert m.rereads_due(1.0) == ()  # the boot's reads count as the first
    found = m.check(2.0, {}, {P: NmtState.PRE_OPERATIONAL})
    assert kinds(found) == [SafetyKind.NMT_CHANGE]
    assert m.rereads_due(2.0) == (P,)
    assert m.config_read(2.0, P, BOOT) == []
    assert m.rereads_due(3.0) == ()
    assert m.check(3.0, {}, {P: NmtState.OPERATIONAL}) == []  # back: re-read again
    assert m.rereads_due(3.0) == (P,)


def test_the_safety_objects_are_reread_periodically_and_compared() -> None:
    m = monitor()
    m.check(1.0, {}, {P: NmtState.OPERATIONAL})
    assert m.rereads_due(1.0) == ()
    assert m.rereads_due(30.0) == ()
    assert m.rereads_due(31.0) == (P,)
    found = m.config_read(31.0, P, {**BOOT, "concentration_ug_ml": 100_000})
    assert kinds(found) == [SafetyKind.CONFIG_CHANGE]
    assert found[0].message.endswith("concentration_ug_ml 20000 -> 100000")
    assert m.rereads_due(32.0) == ()
