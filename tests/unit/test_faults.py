"""Fault injection on a real python-can bus (bridge.faults), over the ``virtual`` interface."""

from __future__ import annotations

import uuid
from collections.abc import Iterator

import can
import pytest

from bridge.faults import FaultSpec, FaultSpecError, FaultyBus, wrap_faulty
from protocols.e2e_p11 import E2EReceiver, RxStatus
from protocols.frames import ClockMode, ClockState, PumpCmd, PumpCommand, SimClock


@pytest.fixture
def channel() -> str:
    return f"faults-{uuid.uuid4()}"


@pytest.fixture
def receiver(channel: str) -> Iterator[can.BusABC]:
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    yield bus
    bus.shutdown()


def _sender(channel: str, spec: str, clock: list[float] | None = None) -> FaultyBus:
    inner = can.Bus(interface="virtual", channel=channel)
    wall = (lambda: clock[0]) if clock is not None else None
    if wall is None:
        return FaultyBus(inner, FaultSpec.parse(spec), "test")
    return FaultyBus(inner, FaultSpec.parse(spec), "test", wall_clock=wall)


def _frames(n: int, start: int = 0) -> list[can.Message]:
    return [
        can.Message(arbitration_id=0x221, data=bytes([i % 256] * 8), is_extended_id=False)
        for i in range(start, start + n)
    ]


def _received(bus: can.BusABC) -> list[int]:
    out = []
    while (msg := bus.recv(0.05)) is not None:
        out.append(msg.data[0])
    return out


def _clock(t_s: float) -> can.Message:
    data = SimClock(round(t_s * 1000), ClockMode.LOCKSTEP, ClockState.RUNNING).encode()
    return can.Message(arbitration_id=0x010, data=data, is_extended_id=False)


def test_drop_is_seeded_and_reproducible(channel: str, receiver: can.BusABC) -> None:
    kept = []
    for _ in range(2):
        sender = _sender(channel, "seed=7,drop=0.3")
        for msg in _frames(100):
            sender.send(msg)
        kept.append(_received(receiver))
        assert sender.injected["drop"] == 100 - len(kept[-1])
        sender.shutdown()
    assert kept[0] == kept[1]
    assert 55 <= len(kept[0]) <= 85  # about 70 of 100


def test_duplicate_sends_a_frame_twice(channel: str, receiver: can.BusABC) -> None:
    sender = _sender(channel, "duplicate=1")
    sender.send(_frames(1)[0])
    assert _received(receiver) == [0, 0]
    sender.shutdown()


def test_a_corrupted_frame_fails_its_e2e_check(channel: str, receiver: can.BusABC) -> None:
    sender = _sender(channel, "seed=1,corrupt=1")
    frame = PumpCmd(0x21, PumpCommand.KEEPALIVE, 0, counter=1).encode()
    sender.send(can.Message(arbitration_id=0x221, data=frame, is_extended_id=False))
    msg = receiver.recv(1.0)
    assert msg is not None and bytes(msg.data) != frame
    assert E2EReceiver(0x221).check(msg.data) is RxStatus.CRC_ERROR
    sender.shutdown()


def test_reorder_swaps_a_frame_with_the_next(channel: str, receiver: can.BusABC) -> None:
    sender = _sender(channel, "seed=0,reorder=1")
    for msg in _frames(2):
        sender.send(msg)
    assert _received(receiver) == [1, 0]
    sender.shutdown()


def test_delay_holds_a_frame_for_its_wall_time(channel: str, receiver: can.BusABC) -> None:
    clock = [100.0]
    sender = _sender(channel, "delay=1:0.5", clock)
    sender.send(_frames(1)[0])
    assert _received(receiver) == []
    clock[0] = 100.6
    sender.recv(0.0)  # any use of the bus releases what is due
    assert _received(receiver) == [0]
    sender.shutdown()


def test_a_burst_loses_consecutive_frames(channel: str, receiver: can.BusABC) -> None:
    sender = _sender(channel, "seed=0,burst=1:4")
    for msg in _frames(4):
        sender.send(msg)
    assert _received(receiver) == []
    assert sender.injected["burst"] == 4
    sender.shutdown()


def test_silence_and_from_follow_the_simulation_clock(channel: str, receiver: can.BusABC) -> None:
    sender = _sender(channel, "silence=10:5,from=2")
    sender.send(_clock(9.0))
    sender.send(_frames(1, 1)[0])
    sender.send(_clock(10.0))  # silent from here: the clock itself is not sent
    sender.send(_frames(1, 2)[0])
    sender.send(_clock(15.0))
    sender.send(_frames(1, 3)[0])
    assert [d for d in _received(receiver)] == [_clock(9.0).data[0], 1, _clock(15.0).data[0], 3]
    assert sender.injected["silence"] == 2
    sender.shutdown()


def test_ids_limit_the_faults_to_a_cob_id_range(channel: str, receiver: can.BusABC) -> None:
    sender = _sender(channel, "drop=1,ids=0x1A0-0x1AF")
    sender.send(_frames(1)[0])  # 0x221: not in the range
    assert _received(receiver) == [0]
    sender.shutdown()


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("drop=2", "faults: 'drop=2': probability 2.0 is outside 0..1"),
        ("jitter=0.1", "faults: unknown fault 'jitter'"),
        ("drop", "faults: 'drop' is not name=value"),
        ("ids=x-y", "faults: 'ids=x-y': not a COB-ID range A-B"),
    ],
)
def test_a_bad_spec_names_the_term(spec: str, message: str) -> None:
    with pytest.raises(FaultSpecError, match=message.replace("(", r"\(").replace(".", r"\.")):
        FaultSpec.parse(spec)


def test_no_fault_no_wrapper(channel: str) -> None:
    bus = can.Bus(interface="virtual", channel=channel)
    assert wrap_faulty(bus, None, "x") is bus
    assert wrap_faulty(bus, FaultSpec.parse("seed=3"), "x") is bus
    assert isinstance(wrap_faulty(bus, FaultSpec.parse("drop=0.1"), "x"), FaultyBus)
    bus.shutdown()
