"""Device faults injected into the emulator core (patient_emulator.device_faults)."""

from __future__ import annotations

import pytest

from patient_emulator.device_faults import DeviceFault, DeviceFaultError
from patient_emulator.emulator_core import EmulatorCore, EmulatorSettings
from patient_emulator.models.spec import DEFAULT_COVARIATES, nominal_spec
from protocols.frames import (
    BisFlags,
    BisProc1,
    NmtCommand,
    PumpAlarm,
    PumpCmd,
    PumpCommand,
    PumpState,
)


def _core(*faults: str) -> EmulatorCore:
    settings = EmulatorSettings(faults=tuple(DeviceFault.parse(f) for f in faults))
    core = EmulatorCore(nominal_spec(DEFAULT_COVARIATES), settings)
    core.boot()
    core.advance(0.0)
    for node in (0x21, 0x22, 0x30):
        core.nmt_command(node, NmtCommand.START)
    for node in (0x21, 0x22):
        core.apply_command(node, PumpCmd.set_rate(node, 1, 100_000))
        core.apply_command(node, PumpCmd(node, PumpCommand.RUN, 2))
    return core


def _run_to(core: EmulatorCore, t_end: int) -> None:
    _run_to_from(core, 1, t_end)


def test_an_occlusion_stops_the_pump_for_its_duration() -> None:
    core = _core("occlusion@5:3")
    _run_to(core, 4)
    assert core.record().propofol_state == PumpState.INFUSING.name
    _run_to_from(core, 5, 5)
    record = core.record()
    assert record.propofol_state == PumpState.ALARM.name
    assert record.propofol_alarms & PumpAlarm.OCCLUSION
    assert record.remifentanil_state == PumpState.INFUSING.name  # the other pump goes on


def _run_to_from(core: EmulatorCore, start: int, end: int) -> None:
    for t in range(start, end + 1):
        core.advance(float(t))
        core.heartbeat_received(0x01)
        for node in (0x21, 0x22):
            core.apply_command(node, PumpCmd(node, PumpCommand.KEEPALIVE, 2))


def test_an_empty_syringe_alarms_at_once() -> None:
    core = _core("empty:0x22@3")
    _run_to(core, 3)
    record = core.record()
    assert record.remifentanil_state == PumpState.ALARM.name
    assert record.remifentanil_alarms & PumpAlarm.SYRINGE_EMPTY
    assert record.propofol_state == PumpState.INFUSING.name


def test_a_signal_quality_drop_marks_the_bis_invalid() -> None:
    core = _core("sqi@2:2")
    _run_to(core, 1)
    assert core.advance(2.0).bis_proc1.bis is None
    readings = core.advance(3.0)
    assert not readings.bis_proc3.flags & BisFlags.BIS_VALID
    assert core.advance(4.0).bis_proc1.bis is not None  # over


def test_a_silent_monitor_sends_only_its_heartbeat() -> None:
    core = _core("monitor-silent@2:2")
    readings = core.advance(1.0)
    assert any(isinstance(f, BisProc1) for f in core.tick_frames(readings))
    for t in (2.0, 3.0):
        frames = core.tick_frames(core.advance(t))
        assert not any(isinstance(f, BisProc1) for f in frames)
        assert any(getattr(f, "node_id", None) == 0x30 for f in frames)  # its heartbeat
    assert any(isinstance(f, BisProc1) for f in core.tick_frames(core.advance(4.0)))


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("occlusion", "is not KIND@T"),
        ("melt@5", "unknown kind 'melt'"),
        ("occlusion:0x30@5", "node 0x30 is not a pump"),
        ("sqi@-1", "start_s must be finite and >= 0 s"),
    ],
)
def test_a_bad_device_fault_is_refused_with_its_reason(text: str, message: str) -> None:
    with pytest.raises(DeviceFaultError, match=message):
        DeviceFault.parse(text)
