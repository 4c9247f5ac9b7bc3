"""Serial drivers (bridge.serial_ne1000, bridge.serial_bis) against scripted peers on real ptys.

The peer side of each pty is scripted here byte by byte (replies built with the pure dialects),
so every transcript, retry and count is exact; the emulated devices of
bridge.processes.serial_faces are tested with the drivers in tests/integration.
"""

from __future__ import annotations

import os
import threading
import tty
from collections.abc import Callable, Iterator
from decimal import Decimal

import pytest
import serial
from hypothesis import given
from hypothesis import strategies as st

from bridge.serial_bis import BisCommError, BisVistaDriver
from bridge.serial_ne1000 import (
    Ne1000AlarmError,
    Ne1000AlarmEvent,
    Ne1000CommError,
    Ne1000Driver,
    Ne1000RejectedError,
    quantise_rate_ul_h,
)
from protocols import bis_vista, ne1000
from protocols.ne1000 import AlarmCode, ErrorCode, Ne1000Status, RateUnit, Reply

REPLY_TIMEOUT_S = 0.2  # generous: a scripted reply is immediate, a silent one costs this


class FakeClock:
    def __init__(self, t_s: float = 100.0) -> None:
        self.t_s = t_s

    def __call__(self) -> float:
        return self.t_s


class ScriptedPump:
    """The master side of a pty: decodes each safe-mode command frame the driver sends and
    writes what ``respond(payload)`` returns (None: stay silent)."""

    def __init__(self, respond: Callable[[bytes], bytes | None]) -> None:
        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.path = os.ttyname(slave)
        self._slave = slave
        self.respond = respond
        self.received: list[bytes] = []
        self.raw = bytearray()
        self._parser = ne1000.Ne1000Parser()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import select

        while not self._stop.is_set():
            ready, _, _ = select.select([self.master], [], [], 0.01)
            if not ready:
                continue
            try:
                data = os.read(self.master, 4096)
            except OSError:
                return
            self.raw += data
            for payload in self._parser.feed(data):
                self.received.append(payload)
                answer = self.respond(payload)
                if answer:
                    os.write(self.master, answer)

    def write(self, data: bytes) -> None:
        os.write(self.master, data)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        os.close(self.master)
        os.close(self._slave)


def ok(status: Ne1000Status = Ne1000Status.STOPPED, data: str = "") -> bytes:
    return Reply(0, status, data).encode()


@pytest.fixture
def peer() -> Iterator[Callable[[Callable[[bytes], bytes | None]], ScriptedPump]]:
    made: list[ScriptedPump] = []

    def make(respond: Callable[[bytes], bytes | None]) -> ScriptedPump:
        made.append(ScriptedPump(respond))
        return made[-1]

    yield make
    for p in made:
        p.close()


def driver_on(pump: ScriptedPump, **kwargs: object) -> Ne1000Driver:
    options: dict[str, object] = {"reply_timeout_s": REPLY_TIMEOUT_S, "retries": 2}
    options.update(kwargs)
    return Ne1000Driver.open(pump.path, **options)


# --------------------------------------------------------------------------------------------
# Rate quantisation


@pytest.mark.parametrize(
    ("rate_ul_h", "value", "realised_ul_h"),
    [
        (1, "0.001", 1),  # the smallest rate: 0.001 mL/h
        (9_999, "9.999", 9_999),  # exact below 10 mL/h
        (12_345, "12.34", 12_340),  # 12.345 mL/h: 2 decimals, half to even
        (12_355, "12.36", 12_360),  # 12.355 -> 12.36 (half to even, the 6)
        (12_500, "12.5", 12_500),  # PROTOCOL.md's 12.5 mL/h
        (123_456, "123.5", 123_500),
        (1_200_000, "1200", 1_200_000),  # the pump maximum, 1200 mL/h
        (9_999_000, "9999", 9_999_000),  # the largest mL/h value
    ],
)
def test_rate_quantisation_by_hand(rate_ul_h: int, value: str, realised_ul_h: int) -> None:
    got_value, got_rate = quantise_rate_ul_h(rate_ul_h)
    assert got_value == Decimal(value)
    assert got_rate == realised_ul_h


@given(st.integers(min_value=1, max_value=9_999_000))
def test_rate_quantisation_error_bound(rate_ul_h: int) -> None:
    _, realised = quantise_rate_ul_h(rate_ul_h)
    if rate_ul_h < 10_000:
        assert realised == rate_ul_h  # exact to 1 uL/h below 10 mL/h
    else:
        assert abs(realised - rate_ul_h) <= Decimal("0.0005") * rate_ul_h  # 0.05 %


def test_rate_quantisation_refuses_with_named_errors() -> None:
    with pytest.raises(ValueError, match=r"rate_ul_h: 0 is below the minimum 1 uL/h"):
        quantise_rate_ul_h(0)
    with pytest.raises(ValueError, match=r"rate_ul_h in MH: 10000.* exceeds the maximum 9999"):
        quantise_rate_ul_h(10_000_000)
    with pytest.raises(TypeError, match="rate_ul_h"):
        quantise_rate_ul_h(12.5)  # type: ignore[arg-type]
    # another unit has its own grid: uL/h is exact, but only up to 9999 uL/h
    assert quantise_rate_ul_h(1_234, RateUnit.UL_H) == (Decimal(1234), Decimal(1234))


# --------------------------------------------------------------------------------------------
# NE-1000 driver: transcripts


def answers(payload: bytes) -> bytes | None:
    """A well-behaved pump for the driver's commands (no alarm pending)."""
    text = payload.decode()
    if text.startswith("0VER"):
        return ok(data="NE1000V3.928")
    if text == "0RUN":
        return ok(Ne1000Status.INFUSING)
    if text == "0STP":
        return ok(Ne1000Status.PAUSED)
    if text == "0DIS":
        return ok(data="I1.234W0.000ML")
    if text == "0RAT":
        return ok(data="12.34MH")
    return ok()


def test_start_transcript_uses_the_reference_saf_frame(peer) -> None:  # type: ignore[no-untyped-def]
    pump = peer(answers)
    with driver_on(pump, safe_timeout_s=10, reply_timeout_s=0.2) as driver:
        version = driver.start()
    assert version == ne1000.VersionData(1000, 3, 928)
    # PROTOCOL.md section 7: SAF10 at address 0
    assert bytes(pump.raw).startswith(bytes.fromhex("02 0a 30 53 41 46 31 30 63 be 03"))
    assert pump.received == [b"0SAF10", b"0VER"]


def test_command_transcript(peer) -> None:  # type: ignore[no-untyped-def]
    pump = peer(answers)
    with driver_on(pump) as driver:
        driver.set_diameter(Decimal("26.59"))
        driver.set_direction()
        assert driver.set_rate(12_345) == 12_340
        driver.set_volume(Decimal("5"))
        assert driver.run() is Ne1000Status.INFUSING
        assert driver.rate_ul_h() == 12_340
        assert driver.infused_ul() == 1_234
        driver.clear_infused()
        assert driver.status() is Ne1000Status.STOPPED
        assert driver.stop() is Ne1000Status.PAUSED
        counters = driver.counters
    assert pump.received == [
        b"0DIA26.59",
        b"0DIRINF",
        b"0RAT12.34MH",
        b"0VOLML",
        b"0VOL5",
        b"0RUN",
        b"0RAT",
        b"0DIS",
        b"0CLDINF",
        b"0",
        b"0STP",
    ]
    # RUN at address 0 is PROTOCOL.md's reference frame
    assert bytes.fromhex("02 08 30 52 55 4e 44 07 03") in pump.raw
    assert (counters.commands, counters.attempts, counters.retries) == (11, 11, 0)


def test_start_retries_saf_after_the_power_on_alarm(peer) -> None:  # type: ignore[no-untyped-def]
    alarm_pending = [True]

    def respond(payload: bytes) -> bytes | None:
        if alarm_pending[0]:
            alarm_pending[0] = False  # the alarm reply acknowledges it
            return Reply(0, Ne1000Status.ALARM, alarm=AlarmCode.RESET).encode()
        return answers(payload)

    pump = peer(respond)
    clock = FakeClock(7.0)
    # a long reply timeout: the alarm reply must not be overtaken by a retry on a loaded machine
    with driver_on(pump, clock=clock, reply_timeout_s=1.0) as driver:
        driver.start()
        events = driver.take_events()
    assert pump.received == [b"0SAF5", b"0SAF5", b"0VER"]
    assert events == [Ne1000AlarmEvent(7.0, AlarmCode.RESET, solicited=True)]


def test_start_from_basic_mode_recovers_by_retry(peer) -> None:  # type: ignore[no-untyped-def]
    """A basic-mode pump with its reset alarm answers the first SAF unframed (STX 00A?R ETX);
    the driver rejects those bytes as a bad frame, times out and sends SAF again."""
    first = [True]

    def respond(payload: bytes) -> bytes | None:
        if first[0]:
            first[0] = False
            return Reply(0, Ne1000Status.ALARM, alarm=AlarmCode.RESET).encode_basic()
        return answers(payload)

    pump = peer(respond)
    with driver_on(pump) as driver:
        driver.start()
        counters = driver.counters
    assert pump.received == [b"0SAF5", b"0SAF5", b"0VER"]
    assert (counters.timeouts, counters.retries, counters.bad_frame) == (1, 1, 1)
    assert not driver.comm_fault


# --------------------------------------------------------------------------------------------
# NE-1000 driver: retries, errors, alarms


def test_silent_pump_gives_a_comm_error_after_bounded_attempts(peer) -> None:  # type: ignore[no-untyped-def]
    pump = peer(lambda payload: None)
    with driver_on(pump, retries=3) as driver:
        with pytest.raises(Ne1000CommError, match=r"'0RUN': no valid reply in 4 attempts"):
            driver.run()
        counters = driver.counters
        assert driver.comm_fault
        bound = driver.comm_fault_bound_s
    assert pump.received == [b"0RUN"] * 4  # exactly 1 + retries frames, then the fault
    assert (counters.attempts, counters.retries, counters.timeouts) == (4, 3, 4)
    assert counters.comm_faults == 1
    assert bound == pytest.approx(5 / 3 + 4 * REPLY_TIMEOUT_S)  # period + attempts x timeout


def test_com_error_reply_is_retried_and_counted(peer) -> None:  # type: ignore[no-untyped-def]
    failures = [2]

    def respond(payload: bytes) -> bytes | None:
        if failures[0]:
            failures[0] -= 1
            return Reply(0, Ne1000Status.STOPPED, error=ErrorCode.COMMUNICATION).encode()
        return answers(payload)

    pump = peer(respond)
    with driver_on(pump) as driver:
        assert driver.run() is Ne1000Status.INFUSING
        counters = driver.counters
    assert pump.received == [b"0RUN"] * 3
    assert (counters.com_errors, counters.retries, counters.comm_faults) == (2, 2, 0)


def test_corrupted_reply_is_counted_and_the_retry_recovers(peer) -> None:  # type: ignore[no-untyped-def]
    first = [True]

    def respond(payload: bytes) -> bytes | None:
        frame = bytearray(answers(payload) or b"")
        if first[0]:
            first[0] = False
            frame[-2] ^= 0x40  # CRC low byte
        return b"\x55\xaa" + bytes(frame)  # and noise before it

    pump = peer(respond)
    with driver_on(pump) as driver:
        assert driver.run() is Ne1000Status.INFUSING
        counters = driver.counters
    assert (counters.bad_checksum, counters.timeouts, counters.retries) == (1, 1, 1)
    assert counters.discarded_bytes >= 4  # the noise twice, and the damaged frame's STX


@pytest.mark.parametrize(
    ("code", "meaning"),
    [
        (ErrorCode.OUT_OF_RANGE, "out of range"),
        (ErrorCode.NOT_APPLICABLE, "not applicable now"),
        (ErrorCode.SYNTAX, "not recognised"),
    ],
)
def test_error_replies_raise_named_errors(peer, code: ErrorCode, meaning: str) -> None:  # type: ignore[no-untyped-def]
    pump = peer(lambda payload: Reply(0, Ne1000Status.INFUSING, error=code).encode())
    with driver_on(pump) as driver, pytest.raises(Ne1000RejectedError) as caught:
        driver.set_rate(600_000)
    assert caught.value.code is code
    assert caught.value.command == "0RAT600MH"
    assert f"'0RAT600MH': pump replied ?{code} ({meaning}), status I" in str(caught.value)
    assert pump.received == [b"0RAT600MH"]  # not retried


def test_alarm_reply_raises_and_auto_alarm_becomes_an_event(peer) -> None:  # type: ignore[no-untyped-def]
    alarm = Reply(0, Ne1000Status.ALARM, alarm=AlarmCode.SAFE_MODE_TIMEOUT).encode()
    pump = peer(lambda payload: alarm)
    clock = FakeClock(50.0)
    with driver_on(pump, clock=clock) as driver:
        pump.write(alarm)  # unprompted (auto-alarm), before any command
        import time

        deadline = time.monotonic() + 2.0
        while not driver._port.in_waiting and time.monotonic() < deadline:
            time.sleep(0.001)
        clock.t_s = 51.0
        with pytest.raises(Ne1000AlarmError, match=r"'0': pump in alarm A\?T"):
            driver.status()
        events = driver.take_events()
        assert driver.last_status is Ne1000Status.ALARM
        counters = driver.counters
    assert events == [
        Ne1000AlarmEvent(51.0, AlarmCode.SAFE_MODE_TIMEOUT, solicited=False),
        Ne1000AlarmEvent(51.0, AlarmCode.SAFE_MODE_TIMEOUT, solicited=True),
    ]
    assert (counters.unsolicited, counters.alarms, counters.retries) == (1, 2, 0)


def test_two_frames_in_one_read_are_both_handled(peer) -> None:  # type: ignore[no-untyped-def]
    """A reply and an auto-alarm in one write: the first answers, the second is kept and
    handled (as an unprompted frame) before the next command."""
    alarm = Reply(0, Ne1000Status.ALARM, alarm=AlarmCode.STALLED).encode()
    sent = [False]

    def respond(payload: bytes) -> bytes | None:
        if not sent[0]:
            sent[0] = True
            return ok(Ne1000Status.INFUSING) + alarm
        return ok()

    pump = peer(respond)
    with driver_on(pump, clock=FakeClock(3.0)) as driver:
        assert driver.status() is Ne1000Status.INFUSING
        assert driver.status() is Ne1000Status.STOPPED
        assert driver.take_events() == [Ne1000AlarmEvent(3.0, AlarmCode.STALLED, False)]
        assert driver.counters.unsolicited == 1


def test_reply_of_another_address_is_not_taken(peer) -> None:  # type: ignore[no-untyped-def]
    pump = peer(lambda payload: Reply(1, Ne1000Status.INFUSING).encode() + ok(Ne1000Status.STOPPED))
    with driver_on(pump) as driver:
        assert driver.status() is Ne1000Status.STOPPED
        assert driver.counters.bad_replies == 1


# --------------------------------------------------------------------------------------------
# NE-1000 driver: keep-alive


def test_keep_alive_queries_only_when_the_period_has_passed(peer) -> None:  # type: ignore[no-untyped-def]
    pump = peer(answers)
    clock = FakeClock(0.0)
    with driver_on(pump, safe_timeout_s=3, keepalive_period_s=1.0, clock=clock) as driver:
        assert driver.keep_alive() is True  # no exchange yet: query at once
        clock.t_s = 0.99
        assert driver.keep_alive() is False
        driver.run()  # any valid exchange restarts the period
        clock.t_s = 1.5
        assert driver.keep_alive(now_s=1.5) is False
        assert driver.keep_alive(now_s=1.98) is False  # 0.99 s after RUN
        assert driver.keep_alive(now_s=2.5) is True
    assert pump.received == [b"0", b"0RUN", b"0"]


def test_keepalive_thread_polls_the_pump(peer) -> None:  # type: ignore[no-untyped-def]
    polled = threading.Event()

    def respond(payload: bytes) -> bytes | None:
        if payload == b"0":
            polled.set()
        return answers(payload)

    pump = peer(respond)
    with driver_on(pump, safe_timeout_s=1, keepalive_period_s=0.05) as driver:
        driver.start_keepalive_thread()
        assert polled.wait(5.0), "the keep-alive thread sent no status query"
    assert driver.keepalive_error is None


def test_driver_arguments_are_checked(peer) -> None:  # type: ignore[no-untyped-def]
    pump = peer(answers)
    with pytest.raises(ValueError, match=r"keepalive_period_s: 4.9 must be in \(0, 4.4\) s"):
        driver_on(pump, safe_timeout_s=5, keepalive_period_s=4.9)
    with pytest.raises(ValueError, match="safe_timeout_s: 0 is basic mode"):
        driver_on(pump, safe_timeout_s=0)
    with pytest.raises(ValueError, match=r"timeout_s: 300 outside 0..255 s"):
        driver_on(pump, safe_timeout_s=300)
    with pytest.raises(Ne1000CommError, match="cannot open"):
        Ne1000Driver.open("/dev/nonexistent-tty-w6")


def test_closed_port_is_a_comm_fault(peer) -> None:  # type: ignore[no-untyped-def]
    pump = peer(answers)
    driver = driver_on(pump)
    driver.status()
    driver._port.close()
    with pytest.raises(Ne1000CommError, match="port failed"):
        driver.status()
    assert driver.comm_fault


def test_loop_url_opens_and_own_echo_is_not_a_reply() -> None:
    """loop:// echoes the command back: it is a CRC-valid frame but no reply, so counted."""
    driver = Ne1000Driver.open("loop://", reply_timeout_s=0.02, retries=1)
    with pytest.raises(Ne1000CommError):
        driver.run()
    assert driver.counters.bad_replies == 2
    driver.close()


# --------------------------------------------------------------------------------------------
# BIS Vista driver


def packet(values: bis_vista.ProcessedVariables, number: int) -> bytes:
    return values.to_message(number).to_packet(number).encode()


VALUES = bis_vista.ProcessedVariables(
    bis_tenths=473,
    sqi_permille=920,
    sr_permille=0,
    sef95_centihz=1446,
    emg_centidb=3546,
    total_power_centidb=6790,
    impedance_ohm=3000,
    bursts_per_min=0,
)
INVALID = bis_vista.ProcessedVariables(None, 100, None, None, None, None, lead_off=True)


def test_bis_driver_decodes_counts_and_resynchronises() -> None:
    clock = FakeClock(10.0)
    driver = BisVistaDriver.open("loop://", clock=clock)
    good = packet(VALUES, 0)
    bad = bytearray(packet(VALUES, 1))
    bad[20] ^= 0xFF  # a payload byte: the checksum fails
    other = bis_vista.VistaMessage(bis_vista.ROUTING_ID_EEG, 0x99, 2, b"xyz").to_packet(2)
    ack = bis_vista.VistaPacket(3, bis_vista.Directive.ACK)
    stream = (
        b"\x00\x13garbage"
        + good
        + bytes(bad)
        + other.encode()
        + ack.encode()
        + packet(INVALID, 4)
        + good[:7]
    )
    readings = driver.feed(stream[:11]) + driver.feed(stream[11:])
    assert [r.values for r in readings] == [VALUES, INVALID]
    assert [(r.packet_number, r.sequence, r.received_s) for r in readings] == [
        (0, 0, 10.0),
        (4, 4, 10.0),
    ]
    assert INVALID.bis_tenths is None and readings[1].values.lead_off
    counters = driver.counters
    assert (counters.readings, counters.bad_checksum, counters.other_messages) == (2, 1, 2)
    assert counters.bad_messages == 0
    driver.close()


def test_bis_driver_counts_an_undecodable_payload() -> None:
    driver = BisVistaDriver.open("loop://")
    message = bis_vista.VistaMessage(bis_vista.ROUTING_ID_EEG, bis_vista.MSG_PROCESSED_VARS, 0)
    assert driver.feed(message.to_packet(0).encode()) == []  # 0 bytes: not 120 or 156
    assert driver.counters.bad_messages == 1
    driver.close()


def test_bis_silence_detection() -> None:
    clock = FakeClock(0.0)
    driver = BisVistaDriver.open("loop://", silence_timeout_s=3.0, clock=clock)
    assert not driver.is_silent()
    assert driver.is_silent(now_s=3.0)  # nothing since the driver was made
    clock.t_s = 5.0
    driver.feed(packet(VALUES, 0))
    assert driver.last_valid_s == 5.0
    assert not driver.is_silent(now_s=7.99)
    driver.feed(bytes(packet(VALUES, 1))[:-1] + b"\x00")  # a bad packet does not count
    assert driver.is_silent(now_s=8.0)
    driver.close()


def test_bis_driver_over_a_pty_and_its_failure() -> None:
    master, slave = os.openpty()
    tty.setraw(slave)
    driver = BisVistaDriver.open(os.ttyname(slave))
    try:
        os.write(master, packet(VALUES, 0) + packet(VALUES, 1)[:50])
        readings = driver.poll(timeout_s=2.0)
        os.write(master, packet(VALUES, 1)[50:])
        readings += driver.poll(timeout_s=2.0)
        assert [r.packet_number for r in readings] == [0, 1]
        os.close(master)
        os.close(slave)
        with pytest.raises(BisCommError, match="BIS port failed"):
            driver.poll(timeout_s=0.5)
    finally:
        driver.close()


def test_bis_open_failure_is_named() -> None:
    with pytest.raises(BisCommError, match="/dev/nonexistent-tty-w6"):
        BisVistaDriver.open("/dev/nonexistent-tty-w6")
    with pytest.raises(ValueError, match="silence_timeout_s: 0 must be > 0 s"):
        BisVistaDriver(serial.serial_for_url("loop://"), silence_timeout_s=0)
