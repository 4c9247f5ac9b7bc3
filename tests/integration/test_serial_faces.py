"""The serial faces of the emulated devices over real ptys: our drivers, and nesp-lib as oracle.

Three kinds of test:

- the NE-1000 face stepped by hand (a pyserial client on the pty, simulation time given
  explicitly), so that the watchdog, alarms and framing rules are checked at exact times;
- our drivers (bridge.serial_ne1000, bridge.serial_bis) against the faces run by a
  RealTimeRunner: set-up, rate changes, run, volume read-back, stop, the watchdog kept alive and
  then lost, corrupted bytes, unplugging;
- nesp-lib 2.0.0, an independent NE-1000 driver, against the same face in basic mode (its
  default) and in safe mode.

Every wait on a thread has a generous deadline that only turns a hang into a failure; no
assertion is about how long something took.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from decimal import Decimal

import nesp_lib
import pytest
import serial

from bridge.processes.serial_faces import (
    BisVistaFace,
    Ne1000Face,
    RealTimeRunner,
    processed_variables_of,
)
from bridge.serial_bis import BisCommError, BisReading, BisVistaDriver
from bridge.serial_ne1000 import (
    Ne1000AlarmError,
    Ne1000AlarmEvent,
    Ne1000CommError,
    Ne1000Driver,
    Ne1000RejectedError,
)
from patient_emulator.monitor import BisMonitor, LeadOff
from patient_emulator.pump import PROPOFOL_PUMP, SyringePump
from protocols import bis_vista, ne1000
from protocols.frames import PumpState
from protocols.ne1000 import AlarmCode, ErrorCode, Ne1000Status

HANG_S = 10.0  # a deadline that only catches hangs


def wait_for(condition: Callable[[], object], what: str) -> None:
    deadline = time.monotonic() + HANG_S
    while not condition():
        assert time.monotonic() < deadline, f"hang: {what}"
        time.sleep(0.002)


# --------------------------------------------------------------------------------------------
# The NE-1000 face stepped by hand


class HandClient:
    """A pyserial client on the face's pty; the test steps the face itself."""

    def __init__(self, face: Ne1000Face) -> None:
        self.face = face
        self.port = serial.Serial(face.port_path, 9600, timeout=0)
        self.parser = ne1000.Ne1000Parser()

    def exchange(self, t_s: float, data: bytes) -> bytes:
        """Write ``data``, step the face at ``t_s``, return every byte it sent back."""
        self.port.write(data)
        self.port.flush()
        time.sleep(0.002)  # the pty moves bytes at once; let the kernel hand them over
        self.face.step(t_s)
        time.sleep(0.002)
        return self.port.read(4096)

    def replies(self, t_s: float, data: bytes = b"") -> list[str]:
        """Safe-mode replies to ``data`` at ``t_s``, as text."""
        return [p.decode() for p in self.parser.feed(self.exchange(t_s, data))]


def frame(text: str) -> bytes:
    return ne1000.encode_frame(text.encode())


@pytest.fixture
def hand() -> Iterator[HandClient]:
    face = Ne1000Face(SyringePump(PROPOFOL_PUMP), power_on_alarm=False)
    client = HandClient(face)
    yield client
    client.port.close()
    face.unplug()


def test_face_watchdog_stops_the_pump_at_the_timeout(hand: HandClient) -> None:
    pump = hand.face.pump
    assert hand.replies(0.0, frame("0SAF1")) == ["00S"]
    assert hand.face.safe_mode
    assert hand.replies(0.1, frame("0RAT600MH")) == ["00S"]
    assert hand.replies(0.2, frame("0RUN")) == ["00I"]
    assert hand.replies(1.19) == []  # 0.99 s after the last valid packet
    assert pump.state is PumpState.INFUSING
    assert hand.replies(1.5) == ["00A?T"]  # auto-alarm, at the step after 1.2 s
    assert hand.face.watchdog_fired_s == pytest.approx(1.2)
    assert pump.state is PumpState.STOPPED
    # stopped at exactly 1.2 s: 1.0 s at 600 mL/h
    assert pump.infused_ul == pytest.approx(600_000 / 3600 * 1.0, abs=1e-9)
    # the timer is off until the next valid packet: no second alarm
    assert hand.replies(5.0) == []
    # the next command is answered with the alarm (acknowledging it), not executed
    assert hand.replies(5.1, frame("0RUN")) == ["00A?T"]
    assert pump.state is PumpState.STOPPED
    assert hand.replies(5.2, frame("0")) == ["00S"]
    assert hand.face.counters.watchdog_timeouts == 1
    assert hand.face.counters.auto_alarms == 1


def test_face_framing_follows_the_mode(hand: HandClient) -> None:
    stx, etx = b"\x02", b"\x03"
    # basic mode (power-on default here): lines stripped and upper-cased, unframed replies
    assert hand.exchange(0.0, b"0 ver\r") == stx + b"00SNE1000V3.928" + etx
    # a safe-mode frame is understood in basic mode; the reply is in the mode the pump is in
    assert hand.exchange(0.1, frame("0DIA")) == stx + b"00S26.70" + etx
    # SAF answers in the mode it sets
    assert hand.exchange(0.2, frame("0SAF10")) == frame("00S")
    assert hand.replies(0.3, frame("SAF")) == ["00S10"]  # no address: this pump answers
    # in safe mode basic lines are ignored; another address gets no reply
    assert hand.exchange(0.4, b"0VER\r") == b""
    assert hand.replies(0.5, frame("1VER")) == []
    assert hand.face.counters.ignored_basic == 1
    assert hand.face.counters.other_address == 1
    # SAF0 (the manual's own packet, without an address) returns to basic mode
    assert hand.exchange(0.6, bytes.fromhex("02 08 53 41 46 30 55 43 03")) == stx + b"00S" + etx
    assert not hand.face.safe_mode


def test_face_com_error_and_inter_byte_timeout(hand: HandClient) -> None:
    hand.replies(0.0, frame("0SAF10"))
    damaged = bytearray(frame("0RUN"))
    damaged[3] ^= 0x01  # 'R' -> 'S': the CRC fails
    assert hand.replies(0.1, bytes(damaged)) == ["00S?COM"]
    assert hand.face.pump.state is PumpState.STOPPED
    # half a frame, then 0.5 s without a byte: discarded; the next frame is read on its own
    run = frame("0RUN")
    assert hand.replies(0.2, run[:4]) == []
    assert hand.replies(0.75) == []
    assert hand.face.parser_counters.truncated >= 1  # the frame, and its tail as basic lines
    assert hand.replies(0.8, run) == ["00I"]
    assert hand.face.counters.com_errors == 1


def test_face_power_on_alarm_acknowledged_by_the_first_command() -> None:
    face = Ne1000Face(SyringePump(PROPOFOL_PUMP), safe_mode_timeout_s=5)
    assert face.pending_alarm is AlarmCode.RESET
    client = HandClient(face)
    try:
        assert client.replies(0.0, frame("0RUN")) == ["00A?R"]
        assert face.pump.state is PumpState.STOPPED  # not executed
        assert client.replies(0.1, frame("0RUN")) == ["00I"]
    finally:
        client.port.close()
        face.unplug()


def test_face_rate_volume_and_direction_rules(hand: HandClient) -> None:
    pump = hand.face.pump
    hand.replies(0.0, frame("0SAF100"))
    assert hand.replies(0.1, frame("0RAT1201MH")) == ["00S?OOR"]  # above 1200 mL/h
    assert hand.replies(0.1, frame("0RAT0.4UH")) == ["00S?OOR"]  # rounds to 0 uL/h
    assert hand.replies(0.1, frame("0DIRWDR")) == ["00S?NA"]  # the model cannot withdraw
    assert hand.replies(0.1, frame("0DIA81")) == ["00S?OOR"]
    assert hand.replies(0.1, frame("0FOO")) == ["00S?"]
    assert hand.replies(0.2, frame("0VOLUL")) == ["00S"]
    assert hand.replies(0.2, frame("0VOL250")) == ["00S"]  # 250 uL
    assert hand.replies(0.2, frame("0VOL")) == ["00S250.0UL"]
    assert hand.replies(0.2, frame("0RAT1000UM")) == ["00S"]  # 60 mL/h
    assert pump.set_rate_ul_h == 60_000
    assert hand.replies(1.0, frame("0RUN")) == ["00I"]
    assert hand.replies(2.0, frame("0RAT2MH")) == ["00I?NA"]  # units cannot change running
    assert hand.replies(2.0, frame("0RAT1200")) == ["00I"]  # 1200 uL/min, unit kept: 72 mL/h
    assert hand.replies(2.0, frame("0RAT")) == ["00I1200.UM"]
    assert hand.replies(2.0, frame("0VOL300")) == ["00I?NA"]
    # 1 s at 60 mL/h = 16.667 uL, then 20 uL/s (72 mL/h): 236.667 uL at 13 s; the remaining
    # 13.333 uL take 0.6667 s more, so the 250 uL target ends the infusion at 13.6667 s
    assert hand.replies(13.0, frame("0DIS")) == ["00II236.7W0.000UL"]
    assert hand.replies(14.0, frame("0")) == ["00S"]
    assert pump.state is PumpState.STOPPED
    assert pump.infused_ul == pytest.approx(250.0, abs=1e-9)
    assert hand.replies(14.0, frame("0DIS")) == ["00SI250.0W0.000UL"]
    assert hand.replies(14.1, frame("0CLDINF")) == ["00S"]
    assert hand.replies(14.1, frame("0DIS")) == ["00SI0.000W0.000UL"]


def test_face_stop_pauses_then_stops(hand: HandClient) -> None:
    hand.replies(0.0, frame("0SAF10"))
    assert hand.replies(0.1, frame("0RUN")) == ["00I"]
    assert hand.replies(0.2, frame("0STP")) == ["00P"]
    assert hand.replies(0.3, frame("0STP")) == ["00S"]
    assert hand.face.pump.state is PumpState.STOPPED


def test_face_model_alarm_is_a_stall_alarm(hand: HandClient) -> None:
    pump = hand.face.pump
    hand.replies(0.0, frame("0SAF10"))
    hand.replies(0.1, frame("0RUN"))
    pump.set_occlusion(0.5, True)
    assert hand.replies(0.6) == ["00A?S"]  # auto-alarm
    assert hand.replies(0.7, frame("0")) == ["00A?S"]  # acknowledged; cause persists
    assert hand.replies(0.8, frame("0")) == ["00A?S"]
    pump.set_occlusion(0.9, False)
    assert hand.replies(1.0, frame("0")) == ["00A?S"]  # acknowledged; CLEAR_ALARM accepted
    assert hand.replies(1.1, frame("0")) == ["00S"]
    assert hand.replies(1.2, frame("0RUN")) == ["00I"]


def test_face_arguments_are_checked() -> None:
    pump = SyringePump(PROPOFOL_PUMP)
    with pytest.raises(ValueError, match=r"timeout_s: 256 outside 0..255 s"):
        Ne1000Face(pump, safe_mode_timeout_s=256)
    with pytest.raises(ValueError, match=r"rate_value: 1300 MH is 1300000 uL/h, outside"):
        Ne1000Face(pump, rate_value=Decimal(1300))
    with pytest.raises(TypeError, match="pump"):
        Ne1000Face(object())  # type: ignore[arg-type]
    face = Ne1000Face(pump, t0_s=10.0)
    try:
        with pytest.raises(ValueError, match=r"t_s: 9.0 is before the face's time 10.0 s"):
            face.step(9.0)
    finally:
        face.unplug()


# --------------------------------------------------------------------------------------------
# Our NE-1000 driver against the face


class Rig:
    def __init__(self, face: Ne1000Face, runner: RealTimeRunner) -> None:
        self.face = face
        self.pump = face.pump
        self.runner = runner


@pytest.fixture
def rig() -> Iterator[Rig]:
    face = Ne1000Face(SyringePump(PROPOFOL_PUMP))
    runner = RealTimeRunner(face.step, fds=lambda: [face.fileno]).start()
    yield Rig(face, runner)
    runner.stop()
    face.unplug()
    assert runner.error is None


def open_driver(face: Ne1000Face, **kwargs: object) -> Ne1000Driver:
    options: dict[str, object] = {"safe_timeout_s": 5, "reply_timeout_s": 0.5, "retries": 2}
    options.update(kwargs)
    return Ne1000Driver.open(face.port_path, **options)


def test_driver_session_with_the_emulated_pump(rig: Rig) -> None:
    with open_driver(rig.face) as driver:
        assert driver.start() == ne1000.VersionData(1000, 3, 928)
        assert rig.face.safe_mode and rig.face.safe_mode_timeout_s == 5
        driver.set_diameter(Decimal("26.59"))
        driver.set_direction()
        assert driver.set_rate(12_345) == 12_340  # 12.34 mL/h (module docstring)
        with rig.runner.lock:
            assert rig.pump.set_rate_ul_h == 12_340
        driver.clear_infused()
        assert driver.run() is Ne1000Status.INFUSING
        assert driver.set_rate(654_321) == 654_300  # while running, same unit (654.3 mL/h)
        assert driver.rate_ul_h() == 654_300
        with rig.runner.lock:
            assert rig.pump.rate_ul_h == 654_300
        wait_for(lambda: rig.pump.infused_ul > 20.0, "some volume infused")
        assert driver.stop() is Ne1000Status.PAUSED
        with rig.runner.lock:
            assert rig.pump.state is PumpState.STOPPED
            model_ul = Decimal(rig.pump.infused_ul)
        # DIS is the model's volume on the pump's 4-digit grid (26.59 mm: mL)
        expected = ne1000.quantise_number(model_ul / 1000, "dis") * 1000
        assert driver.infused_ul() == expected
        assert driver.stop() is Ne1000Status.STOPPED
        counters = driver.counters
    assert counters.comm_faults == 0
    # the power-on reset alarm of a basic-mode pump costs start() exactly one timeout
    assert (counters.timeouts, counters.retries) == (1, 1)


def test_driver_keeps_the_watchdog_alive_then_the_pump_stops(rig: Rig) -> None:
    with open_driver(
        rig.face, safe_timeout_s=2, reply_timeout_s=0.2, keepalive_period_s=0.2
    ) as driver:
        driver.start()
        driver.set_rate(100_000)
        driver.run()
        driver.start_keepalive_thread()
        with rig.runner.lock:
            t_start_s = rig.runner.now_s()
        wait_for(lambda: rig.runner.now_s() > t_start_s + 3.0, "3 s of keep-alives")
        with rig.runner.lock:
            assert rig.face.counters.watchdog_timeouts == 0
            assert rig.pump.state is PumpState.INFUSING
        driver.stop_keepalive_thread()
        assert driver.keepalive_error is None
        events: list[Ne1000AlarmEvent] = []

        def alarmed() -> bool:
            events.extend(driver.receive())
            return bool(events)

        wait_for(alarmed, "the A?T auto-alarm")
        assert [(e.alarm, e.solicited) for e in events] == [(AlarmCode.SAFE_MODE_TIMEOUT, False)]
        with rig.runner.lock:
            assert rig.pump.state is PumpState.STOPPED
            assert rig.face.watchdog_fired_s == pytest.approx(rig.face.last_valid_packet_s + 2.0)
        with pytest.raises(Ne1000AlarmError) as caught:
            driver.status()  # the reply acknowledges the alarm
        assert caught.value.alarm is AlarmCode.SAFE_MODE_TIMEOUT
        assert driver.status() is Ne1000Status.STOPPED


def test_corrupted_bytes_are_counted_and_recovered(rig: Rig) -> None:
    with open_driver(rig.face) as driver:
        driver.start()
        base = driver.counters
        # towards the pump: a flipped bit fails the CRC, the pump answers ?COM, the driver resends
        with rig.runner.lock:
            rig.face.corrupt_rx()
        assert driver.run() is Ne1000Status.INFUSING
        after_rx = driver.counters
        assert after_rx.com_errors - base.com_errors == 1
        assert after_rx.retries - base.retries == 1
        assert rig.face.counters.com_errors == 1
        # towards the driver: a bad CRC is dropped and counted, the retry gets the answer
        with rig.runner.lock:
            rig.face.corrupt_tx()
        assert driver.status() is Ne1000Status.INFUSING
        after_tx = driver.counters
        assert after_tx.bad_checksum - after_rx.bad_checksum == 1
        assert after_tx.timeouts - after_rx.timeouts == 1
        # noise on the line, with a start byte and a length that claims the next reply
        with rig.runner.lock:
            rig.face.inject_tx(b"\x02\x30zz\xff\x00noise")
        assert driver.stop() is Ne1000Status.PAUSED
        after_noise = driver.counters
        assert after_noise.discarded_bytes > after_tx.discarded_bytes
        assert after_noise.comm_faults == 0


def test_unplugging_the_pump_is_a_comm_fault(rig: Rig) -> None:
    with open_driver(
        rig.face, safe_timeout_s=2, reply_timeout_s=0.2, keepalive_period_s=0.1
    ) as driver:
        driver.start()
        driver.start_keepalive_thread()
        # stated time: at most one keep-alive period plus every attempt's reply timeout
        assert driver.comm_fault_bound_s == pytest.approx(0.1 + 3 * 0.2)
        with rig.runner.lock:
            rig.face.unplug()
        wait_for(lambda: driver.keepalive_error is not None, "the comm fault")
        assert isinstance(driver.keepalive_error, Ne1000CommError)
        assert driver.comm_fault
        with pytest.raises(Ne1000CommError):
            driver.status()


def test_rejected_command_names_the_pump_answer(rig: Rig) -> None:
    with open_driver(rig.face) as driver:
        driver.start()
        with pytest.raises(Ne1000RejectedError) as caught:
            driver.set_rate(1_300_000)  # above the model's maximum 1200 mL/h
        assert caught.value.code is ErrorCode.OUT_OF_RANGE
        with rig.runner.lock:
            assert rig.pump.set_rate_ul_h == 1000  # unchanged (power-on 1 mL/h)


# --------------------------------------------------------------------------------------------
# nesp-lib, an independent client, against the face


@pytest.fixture
def fast_rig() -> Iterator[Rig]:
    face = Ne1000Face(SyringePump(PROPOFOL_PUMP))
    runner = RealTimeRunner(face.step, speed=10.0, fds=lambda: [face.fileno]).start()
    yield Rig(face, runner)
    runner.stop()
    face.unplug()
    assert runner.error is None


def test_nesp_lib_drives_the_emulated_pump_in_basic_mode(fast_rig: Rig) -> None:
    rig = fast_rig
    with nesp_lib.Port(rig.face.port_path) as port:
        pump = nesp_lib.Pump(port, model_number=1000)  # SAF0 (acknowledges A?R), then VER
        assert (pump.model_number, pump.firmware_version, pump.firmware_upgrade) == (
            1000,
            (3, 928),
            0,
        )
        assert pump.safe_mode_timeout_s == 0
        pump.syringe_diameter_mm = 26.59
        assert pump.syringe_diameter_mm == 26.59
        pump.pumping_direction = nesp_lib.PumpingDirection.INFUSE
        assert pump.pumping_direction is nesp_lib.PumpingDirection.INFUSE
        # 12.5 mL/h: nesp-lib sends 208.3 uL/min (it truncates to 5 characters)
        pump.pumping_rate_ml_per_min = 12.5 / 60
        assert pump.pumping_rate_ml_per_min == pytest.approx(0.2083)
        with rig.runner.lock:
            assert rig.pump.set_rate_ul_h == 12_498  # 208.3 x 60
        # a 50 uL target at 100 mL/h: nesp-lib waits while running; the pump stops itself
        pump.pumping_rate_ml_per_min = 100 / 60  # sent as 1.666 mL/min
        pump.pumping_volume_ml = 0.05
        assert pump.pumping_volume_ml == pytest.approx(0.05)
        pump.volume_infused_clear()
        assert pump.volume_infused_ml == 0.0
        pump.run(wait_while_running=True)
        assert pump.status is nesp_lib.Status.STOPPED
        assert pump.volume_infused_ml == pytest.approx(0.05)
        with rig.runner.lock:
            assert rig.pump.infused_ul == pytest.approx(50.0, abs=1e-9)
        # rate changes while running, read back, stop
        pump.pumping_volume_ml = 9.999  # a target that is not reached here
        pump.run(wait_while_running=False)
        assert pump.status is nesp_lib.Status.INFUSING
        pump.pumping_rate_ml_per_min = 0.2  # 200 uL/min, the unit it runs in
        assert pump.pumping_rate_ml_per_min == pytest.approx(0.2)
        with rig.runner.lock:
            assert rig.pump.rate_ul_h == 12_000
        wait_for(lambda: rig.pump.infused_ul > 60.0, "volume infused")
        pump.stop(wait_while_running=True)
        assert pump.status is nesp_lib.Status.PAUSED
        with rig.runner.lock:
            assert rig.pump.state is PumpState.STOPPED
            model_ul = rig.pump.infused_ul
        # DIS in uL (the unit nesp-lib set with VOL) on the 4-digit grid: 0.01 uL below 100
        assert 50.0 < model_ul < 100.0
        assert pump.volume_infused_ml * 1000 == pytest.approx(round(model_ul, 2), abs=1e-9)
        assert pump.volume_withdrawn_ml == 0.0
    # our driver opens the same pump afterwards and reads the rate nesp-lib set
    with open_driver(rig.face) as driver:
        driver.start()
        assert driver.rate_ul_h() == 12_000


def test_nesp_lib_in_safe_mode_keeps_the_pump_alive() -> None:
    face = Ne1000Face(SyringePump(PROPOFOL_PUMP), safe_mode_timeout_s=2)  # stored safe mode
    runner = RealTimeRunner(face.step, fds=lambda: [face.fileno]).start()
    try:
        with nesp_lib.Port(face.port_path) as port:
            pump = nesp_lib.Pump(port, model_number=1000, safe_mode_timeout_s=2)
            assert pump.safe_mode_timeout_s == 2
            pump.pumping_rate_ml_per_min = 1.0
            pump.run(wait_while_running=False)
            t_start = runner.now_s()
            # nesp-lib's heartbeat thread queries the status every 1 s
            wait_for(lambda: runner.now_s() > t_start + 3.0, "3 s of nesp-lib heartbeats")
            with runner.lock:
                assert face.counters.watchdog_timeouts == 0
                assert face.pump.state is PumpState.INFUSING
            pump.stop(wait_while_running=True)
            # nesp-lib 2.0.0 reads its safe-mode flag before it takes its port lock: a heartbeat
            # due while SAF0 is in flight goes out in safe framing after the pump is back in
            # basic mode, and waits for a safe reply for ever. A 255 s timeout first (safe to
            # safe, harmless) puts its next heartbeat 127 s away, beyond the switch below.
            pump.safe_mode_timeout_s = 255
            pump.safe_mode_timeout_s = 0  # back to basic mode; ends its heartbeat thread
            assert not face.safe_mode
        with runner.lock:
            assert face.parser_counters.bad_checksum == 0
            assert face.counters.com_errors == 0
    finally:
        runner.stop()
        face.unplug()
    assert runner.error is None


# --------------------------------------------------------------------------------------------
# BIS Vista


def test_bis_driver_reads_the_emulated_monitor() -> None:
    monitor = BisMonitor()
    monitor.inject(LeadOff(start_s=4.0, end_s=6.0))
    face = BisVistaFace(monitor)
    bis = 80.0
    sample_times_s: list[float] = []

    def step(t_s: float) -> None:
        if monitor.is_due(t_s):
            sample_times_s.append(t_s)
        face.step(t_s, bis)

    # the driver is open before the clock starts, so no packet precedes it, whatever the load
    runner = RealTimeRunner(step, speed=10.0)
    readings: list[BisReading] = []
    driver = BisVistaDriver.open(face.port_path, clock=runner.now_s)
    runner.start()
    try:
        while len(readings) < 8:
            readings += driver.poll(timeout_s=0.05)
            assert runner.error is None
            assert runner.now_s() < 8 * 20, "hang: 8 readings"
            if len(readings) == 2:
                with runner.lock:
                    face.inject_tx(b"\xba\xab\x00\x01garbage\xba")
        counters = driver.counters
    finally:
        driver.close()
        runner.stop()
        face.unplug()
    assert runner.error is None
    # BIS 80 by hand (monitor model): SQI 95 %, SR 0, SEF95 5 + 0.2 x 80 = 21 Hz,
    # EMG 26 + 0.2 x 80 = 42 dB, total power 75 - 0.15 x 80 = 63 dB, impedance 3000 ohm
    awake = bis_vista.ProcessedVariables(800, 950, 0, 2100, 4200, 6300, 3000, bursts_per_min=0)
    lead_off = bis_vista.ProcessedVariables(
        None, 0, None, None, None, None, 0, lead_off=True, bursts_per_min=0
    )
    numbers = [r.packet_number for r in readings]
    assert numbers == list(range(numbers[0], numbers[0] + len(numbers)))  # none lost
    for reading in readings:
        t_s = sample_times_s[reading.packet_number]  # packets are numbered from 0
        expected = lead_off if 4.0 <= t_s < 6.0 else awake
        assert reading.values == expected, f"packet {reading.packet_number} at {t_s} s"
    assert any(r.values == lead_off for r in readings)
    assert counters.discarded_bytes > 0 and counters.readings == len(readings)
    assert counters.bad_messages == 0


def test_bis_face_values_are_the_monitor_samples() -> None:
    monitor = BisMonitor()
    face = BisVistaFace(monitor)
    driver = BisVistaDriver.open(face.port_path)
    try:
        got = []
        for second, bis in enumerate([97.0, 55.5, 35.0, 12.3]):
            face.step(float(second), bis)
            wait_for(lambda: driver._port.in_waiting, "a packet")
            got += driver.poll(timeout_s=1.0)
            assert face.last_sample is not None
            assert got[-1].values == processed_variables_of(face.last_sample)
        # burst suppression at BIS 12.3: SR = 100 - 2 x 12.3 = 75.4 %
        assert got[-1].values.sr_permille == 754
        assert got[2].values.sr_permille == 200  # 4 x (40 - 35) = 20 %
    finally:
        driver.close()
        face.unplug()


def test_bis_silence_and_unplugging() -> None:
    face = BisVistaFace(BisMonitor())
    runner = RealTimeRunner(lambda t_s: face.step(t_s, 50.0), speed=20.0).start()
    driver = BisVistaDriver.open(face.port_path, silence_timeout_s=3.0, clock=runner.now_s)
    try:
        wait_for(lambda: driver.poll(timeout_s=0.05), "a reading")
        assert not driver.is_silent()
        runner.stop()  # the monitor goes quiet; the clock (simulation time) runs on
        wait_for(driver.is_silent, "silence detected")
        assert runner.now_s() - driver.last_valid_s >= 3.0
        face.unplug()
        with pytest.raises(BisCommError):
            driver.poll(timeout_s=0.5)
    finally:
        driver.close()
        runner.stop()
        face.unplug()


def test_face_vol_0_clears_the_volume_target(hand: HandClient) -> None:
    pump = hand.face.pump
    hand.replies(0.0, frame("0SAF100"))
    assert hand.replies(0.1, frame("0VOLUL")) == ["00S"]
    assert hand.replies(0.1, frame("0VOL10")) == ["00S"]  # 10 uL
    assert hand.replies(0.1, frame("0VOL0")) == ["00S"]  # no target: infuse until stopped
    assert hand.replies(0.1, frame("0VOL")) == ["00S0.000UL"]
    assert hand.replies(0.1, frame("0RAT3600UH")) == ["00S"]  # 1 uL/s
    assert hand.replies(0.2, frame("0RUN")) == ["00I"]
    # well past the 10 uL the cleared target would have stopped at
    assert hand.replies(30.2, frame("0")) == ["00I"]
    assert pump.infused_ul == pytest.approx(30.0, abs=1e-9)
