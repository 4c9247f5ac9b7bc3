"""Controller-side clients: device state with ages, EMCY hand-over, and ControllerLink on the
virtual bus against a peer node (bridge.node.Endpoint with a canopen LocalNode SDO server):
SDO reads and their errors, E2E-stamped PUMP_CMD, delivery in arrival order, bad frames
dropped, heartbeat loss."""

from __future__ import annotations

import time
import uuid
from collections.abc import Iterator

import can
import canopen
import pytest

from bridge.controller_link import ControllerLink, SdoReadError
from bridge.node import Endpoint, Received
from controllers.devices import DeviceClients
from protocols.descriptions import pump_object_dictionary
from protocols.frames import (
    BisFlags,
    BisProc1,
    BisProc3,
    ClockMode,
    ClockState,
    Emcy,
    Frame,
    Heartbeat,
    Nmt,
    NmtCommand,
    NmtState,
    PumpAlarm,
    PumpCmd,
    PumpCommand,
    PumpState,
    PumpStatus,
    PumpVolume,
    SimAck,
    SimClock,
)
from protocols.session import TickCompletion

#: liveness bound for a frame to cross the virtual bus (not a speed requirement)
WAIT_S = 5.0


def test_device_clients_keep_the_latest_frames_with_their_time() -> None:
    clients = DeviceClients()
    status = PumpStatus(0x21, PumpState.INFUSING, PumpAlarm(0), 180, 4)
    clients.update(status, 3.0)
    clients.update(PumpVolume(0x21, 12, 499), 3.0)
    clients.update(BisProc1.from_physical(47.3, 92.0, 0.0), 3.0)
    clients.update(BisProc3(BisFlags.BIS_VALID, 0, 3000), 3.0)
    clients.update(Emcy(0x22, 0xFF01, 0x01), 3.0)
    clients.update(Emcy(0x01, 0xFF10, 0x01), 3.0)  # our own: not a device EMCY
    assert clients.pumps[0x21].cmd_seq_ack == 4
    assert clients.pumps[0x22].cmd_seq_ack is None
    assert clients.monitor.bis_age_s(5.0) == 2.0
    tick = clients.tick_inputs(5.0)
    assert tick.bis1 is not None and tick.bis1.bis == 47.3 and tick.bis1_received_t_s == 3.0
    assert tick.pumps[0x21].status == status and tick.pumps[0x22].status is None
    assert tick.emcy == (Emcy(0x22, 0xFF01, 0x01),)
    assert clients.tick_inputs(6.0).emcy == ()  # handed over once
    assert clients.emcy_log == [(3.0, Emcy(0x22, 0xFF01, 0x01))]


@pytest.fixture
def channel() -> str:
    return f"test-clients-{uuid.uuid4().hex}"


@pytest.fixture
def peer(channel: str) -> Iterator[tuple[Endpoint, list[Received]]]:
    """The pumps' side: an endpoint serving pump 0x21's object dictionary over SDO and
    collecting the PUMP_CMD, NMT and SIM_ACK frames it receives."""
    bus = can.Bus(interface="virtual", channel=channel)
    endpoint = Endpoint(bus, name="peer")
    server = endpoint.add_sdo_server(0x21, pump_object_dictionary(0x21))

    def refuse_0x2006(index: int, subindex: int, od: object) -> None:
        if index == 0x2006:
            raise canopen.SdoAbortedError(0x08000022)  # not in the present device state

    server.add_read_callback(refuse_0x2006)
    got: list[Received] = []
    for cob_id in (0x221, 0x011, 0x701):
        endpoint.on(cob_id, got.append)
    endpoint.on_nmt(0x21, lambda command, t: got.append(command))  # type: ignore[arg-type]
    endpoint.start_receive_thread()
    try:
        yield endpoint, got
    finally:
        endpoint.stop_receive_thread()
        bus.shutdown()


@pytest.fixture
def link(channel: str) -> Iterator[ControllerLink]:
    controller = ControllerLink(
        can.Bus(interface="virtual", channel=channel), heartbeat_timeout_s=3.0, sdo_timeout_s=0.3
    )
    try:
        yield controller
    finally:
        controller.close()


def _wait(condition: object, what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not callable(condition) or not condition():
        if time.monotonic() > deadline:
            pytest.fail(f"{what}: not within {WAIT_S} s")
        time.sleep(0.01)


def test_sdo_reads_the_pump_objects(link: ControllerLink, peer: object) -> None:
    # PROTOCOL.md 4.4 defaults of the propofol pump
    assert link.sdo_read(0x21, 0x2000) == 1
    assert link.sdo_read(0x21, 0x2001) == 20_000
    assert link.sdo_read(0x21, 0x2003) == 1_200_000
    assert link.sdo_read(0x21, 0x1016, 1) == 0x00010BB8


def test_sdo_errors_name_node_and_object(link: ControllerLink, peer: object) -> None:
    with pytest.raises(SdoReadError, match=r"^node 0x21, object 0x2006:0: SDO abort .*0x08000022"):
        link.sdo_read(0x21, 0x2006)
    with pytest.raises(SdoReadError, match=r"^node 0x21, object 0x1018:7: not in the device's EDS"):
        link.sdo_read(0x21, 0x1018, 7)
    with pytest.raises(SdoReadError, match=r"^node 0x22, object 0x2001:0: no SDO response"):
        link.sdo_read(0x22, 0x2001)  # nobody serves 0x22


def test_pump_cmd_is_e2e_stamped_and_nmt_addresses_the_devices(
    link: ControllerLink, peer: tuple[Endpoint, list[Received]]
) -> None:
    _, got = peer
    sent = link.send([PumpCmd.set_rate(0x21, 1, 180), PumpCmd(0x21, PumpCommand.RUN, 2)])
    assert [f.counter for f in sent] == [1, 2]  # type: ignore[union-attr]
    link.nmt(NmtCommand.START)
    link.heartbeat()
    link.sim_ack(5000)
    _wait(lambda: len(got) == 5, "five frames at the peer")
    frames = [g.frame if isinstance(g, Received) else g for g in got]
    assert frames[0] == PumpCmd.set_rate(0x21, 1, 180, counter=1)
    assert frames[1] == PumpCmd(0x21, PumpCommand.RUN, 2, counter=2)
    assert NmtCommand.START in frames
    assert Heartbeat(0x01, NmtState.OPERATIONAL) in frames
    assert SimAck(5000, 0x01, counter=1) in frames


def test_frames_are_delivered_in_order_and_bad_ones_counted(
    link: ControllerLink, peer: tuple[Endpoint, list[Received]]
) -> None:
    endpoint, _ = peer
    status = PumpStatus(0x21, PumpState.INFUSING, PumpAlarm(0), 180, 2)
    endpoint.send(status)
    endpoint.send_raw(0x1A1, bytes(8))  # bad CRC
    endpoint.send(Heartbeat(0x21, NmtState.OPERATIONAL))
    endpoint.send(Nmt(NmtCommand.START, 0x21))  # not a frame the controller consumes
    first = link.get(WAIT_S)
    second = link.get(WAIT_S)
    assert first is not None and first.frame == PumpStatus(
        0x21, PumpState.INFUSING, PumpAlarm(0), 180, 2, counter=1
    )
    assert second is not None and second.frame == Heartbeat(0x21, NmtState.OPERATIONAL)
    assert link.get(0.1) is None
    assert link.endpoint.counts.bad_count() == 1


def test_heartbeat_loss(link: ControllerLink, peer: tuple[Endpoint, list[Received]]) -> None:
    endpoint, _ = peer
    assert link.lost_devices(time.monotonic() + 100.0) == ()  # nothing armed before a beat
    endpoint.send(Heartbeat(0x21, NmtState.OPERATIONAL))
    assert link.get(WAIT_S) is not None
    last = link.last_heartbeat_s(0x21)
    assert last is not None
    assert link.heartbeat_state(0x21) is NmtState.OPERATIONAL
    assert link.lost_devices(last + 2.9) == ()
    assert link.lost_devices(last + 3.0) == (0x21,)
    # in lockstep the silence counts from the later of the beat and the last SIM_ACK
    assert link.lost_devices(last + 3.0, since_s=last + 1.0) == ()
    assert link.lost_devices(last + 4.0, since_s=last + 1.0) == (0x21,)


# ------------------------------------------------------------------ when a tick runs


def _clock(t_s: int, mode: ClockMode = ClockMode.LOCKSTEP) -> SimClock:
    return SimClock(t_s * 1000, mode, ClockState.RUNNING)


def _heartbeat(node: int) -> Heartbeat:
    return Heartbeat(node, NmtState.OPERATIONAL)


def _completed(frames: list[Frame]) -> list[int]:
    """The ticks (t_ms) that TickCompletion runs for this arrival order."""
    ticks = TickCompletion()
    done = (ticks.on_frame(f) for f in frames)
    return [clock.t_ms for clock in done if clock is not None]


def test_a_lockstep_tick_runs_on_the_monitor_heartbeat_after_its_clock() -> None:
    frames: list[Frame] = []
    for t in range(3):
        frames += [_clock(t), _heartbeat(0x21), _heartbeat(0x22), _heartbeat(0x30)]
    ticks = TickCompletion()
    runs = [ticks.on_frame(f) for f in frames]
    # each tick on its own last frame (the monitor's heartbeat), nothing else runs one
    assert [i for i, r in enumerate(runs) if r is not None] == [3, 7, 11]
    assert [r.t_ms for r in runs if r is not None] == [0, 1000, 2000]


def test_a_heartbeat_that_passes_the_clock_completes_the_next_tick_when_it_comes() -> None:
    # through gateways (real time) the monitor's heartbeat of tick 1 arrives before
    # SIM_CLOCK(1): the old rule (the heartbeat after the clock) skipped tick 1
    rt = ClockMode.REAL_TIME
    beat = _heartbeat(0x30)
    order = [_clock(0, rt), beat, beat, _clock(1, rt), _clock(2, rt), beat]
    assert _completed(order) == [0, 1000, 2000]


def test_each_tick_runs_once_and_boot_heartbeats_complete_nothing() -> None:
    boot = [Heartbeat(0x30, NmtState.BOOTUP), _heartbeat(0x30)]
    assert _completed(boot) == []
    order = [*boot, _clock(0), _heartbeat(0x21), _heartbeat(0x30), _heartbeat(0x30), _clock(0)]
    assert _completed(order) == [0]
    # the pump heartbeats are not the tick's end
    assert _completed([_clock(5), _heartbeat(0x21), _heartbeat(0x22)]) == []


def test_a_repeated_monitor_heartbeat_does_not_complete_the_next_lockstep_tick() -> None:
    """Heartbeats carry no E2E counter, so a bus that duplicates a frame delivers the monitor's
    heartbeat twice: in lockstep the second must not complete tick t + 1 on its clock alone
    (before that tick's device frames arrived)."""
    ticks = TickCompletion()
    beat = Heartbeat(0x30, NmtState.OPERATIONAL)
    lockstep = ClockMode.LOCKSTEP
    assert ticks.on_frame(SimClock(1000, lockstep, ClockState.RUNNING)) is None
    assert ticks.on_frame(beat) is not None
    assert ticks.on_frame(beat) is None  # the repeat
    assert ticks.on_frame(SimClock(2000, lockstep, ClockState.RUNNING)) is None
    done = ticks.on_frame(beat)
    assert done is not None and done.t_ms == 2000
