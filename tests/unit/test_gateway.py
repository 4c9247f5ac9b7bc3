"""The serial-to-CAN gateways (bridge.processes.gateway) against the emulated serial devices.

A gateway talks to a real pty: an :class:`~bridge.processes.serial_faces.Ne1000Face` (or a
:class:`~bridge.processes.serial_faces.BisVistaFace`) backed by the emulator's device model and
stepped by a thread; its CAN side is a python-can ``virtual`` bus, with a test "controller"
(an :class:`~bridge.node.Endpoint`) on a second connection to the same channel.

Time is a fake wall clock that the test advances: the gateway and the face both read it, so
every deadline (period, cmd_timeout, heartbeat, the comm-fault bound) is checked on exact
times, never on how long something took. Only the driver's reply timeouts run on the real
monotonic clock (a silent pump is a pump that is not stepped).
"""

from __future__ import annotations

import contextlib
import itertools
import select
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from decimal import Decimal

import can
import pytest

from bridge.node import Endpoint, Received
from bridge.processes.gateway import (
    LOOP_S,
    PERIOD_S,
    SIM_CLOCK_LOST_S,
    GatewayClock,
    MonitorGateway,
    PumpGateway,
    bis_frames,
)
from bridge.processes.serial_faces import BisVistaFace, Ne1000Face
from bridge.serial_bis import BisVistaDriver
from bridge.serial_ne1000 import Ne1000Driver, quantise_rate_ul_h
from patient_emulator.monitor import BisMonitor, MonitorConfig
from patient_emulator.pump import PROPOFOL_PUMP, PumpConfig, SyringePump
from protocols.descriptions import DrugCode
from protocols.frames import (
    NO_VALUE,
    BisFlags,
    BisProc1,
    BisProc3,
    ClockMode,
    Emcy,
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
    SimClock,
)
from protocols.ids import (
    NODE_BIS_MONITOR,
    NODE_CONTROLLER,
    NODE_PROPOFOL_PUMP,
    heartbeat_cob_id,
    pump_status_cob_id,
    pump_volume_cob_id,
)

NODE = NODE_PROPOFOL_PUMP
HANG_S = 10.0  # only turns a hang into a failure
_channels = itertools.count()


class FakeWall:
    """A wall clock the test advances (read by the gateway and by the face thread)."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class FaceThread:
    """Steps a face at the fake time whenever its pty has input (or every 2 ms)."""

    def __init__(
        self, step: Callable[[float], None], fileno: Callable[[], int | None], wall: FakeWall
    ) -> None:
        self.step = step
        self.wall = wall
        self.fileno = fileno
        self.lock = threading.Lock()
        self.paused = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.error: BaseException | None = None
        self._thread.start()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                fd = self.fileno()
                if fd is None:
                    return
                select.select([fd], [], [], 0.002)
                if not self.paused.is_set():
                    with self.lock:
                        self.step(self.wall())
        except BaseException as error:
            self.error = error

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(HANG_S)


@dataclass
class Controller:
    """The test's controller node: sends commands with E2E, collects what the gateway sends."""

    endpoint: Endpoint
    frames: list[tuple[float, object]] = field(default_factory=list)
    seq: int = 0

    def collect(self, received: Received) -> None:
        self.frames.append((received.t_s, received.frame))

    def command(self, command: PumpCommand, argument: int = 0) -> None:
        if command is not PumpCommand.KEEPALIVE:
            self.seq = self.seq % 255 + 1
        self.endpoint.send(PumpCmd(NODE, command, self.seq, argument))

    def of(self, kind: type) -> list:
        return [f for _, f in self.frames if isinstance(f, kind)]


@dataclass
class PumpRig:
    wall: FakeWall
    model: SyringePump  # the emulated pump behind the pty
    face: Ne1000Face
    thread: FaceThread
    gateway: PumpGateway
    ctl: Controller

    def run_for(
        self, seconds: float, *, keepalive: bool = True, heartbeat: bool = True, dt: float = 0.01
    ) -> None:
        """Advance the fake clock by ``seconds`` in steps of ``dt``; every second of it the
        controller sends a KEEPALIVE and its heartbeat (unless told not to)."""
        end = self.wall.t + seconds
        next_s = self.wall.t
        while self.wall.t < end - 1e-9:
            if self.wall.t >= next_s:
                if keepalive:
                    self.ctl.command(PumpCommand.KEEPALIVE)
                if heartbeat:
                    self.ctl.endpoint.send(Heartbeat(NODE_CONTROLLER, NmtState.OPERATIONAL))
                next_s += 1.0
            self.wall.t = round(self.wall.t + dt, 9)
            self.gateway.step(0.0)
            self.ctl.endpoint.poll(0.0)
        assert self.thread.error is None

    def until(self, condition: Callable[[], bool], limit_s: float, **kwargs: bool) -> float:
        """Advance in steps until ``condition()``; returns the fake time it took."""
        start = self.wall.t
        while not condition():
            assert self.wall.t - start <= limit_s, f"not within {limit_s} s of fake time"
            self.run_for(0.01, **kwargs)
        return self.wall.t - start

    def last_status(self) -> PumpStatus:
        return self.ctl.of(PumpStatus)[-1]

    def start_infusion(self, rate_ul_h: int) -> None:
        self.ctl.endpoint.send(Nmt(NmtCommand.START, NODE))
        self.ctl.command(PumpCommand.SET_RATE, rate_ul_h)
        self.ctl.command(PumpCommand.RUN)
        self.run_for(1.5)


def _buses() -> tuple[can.BusABC, can.BusABC]:
    channel = f"test-gateway-{next(_channels)}"
    return can.Bus(interface="virtual", channel=channel), can.Bus(
        interface="virtual", channel=channel
    )


@contextlib.contextmanager
def make_rig(face_config: PumpConfig = PROPOFOL_PUMP) -> Iterator[PumpRig]:
    """A gateway for the propofol pump (PROTOCOL.md defaults) on an emulated NE-1000 whose
    model has ``face_config``."""
    wall = FakeWall()
    model = SyringePump(face_config, 0.0)
    face = Ne1000Face(model, 0.0)
    thread = FaceThread(face.step, lambda: face.fileno, wall)
    gw_bus, ctl_bus = _buses()
    driver = Ne1000Driver.open(
        face.port_path, keepalive_period_s=PERIOD_S, reply_timeout_s=0.05, retries=2
    )
    gateway = PumpGateway(gw_bus, driver, NODE, PROPOFOL_PUMP, wall_clock=wall)
    ctl = Controller(Endpoint(ctl_bus, clock=wall, name="test-controller"))
    for cob in (pump_status_cob_id(NODE), pump_volume_cob_id(NODE), 0x80 + NODE):
        ctl.endpoint.on(cob, ctl.collect)
    ctl.endpoint.on(heartbeat_cob_id(NODE), ctl.collect)
    try:
        gateway.start()
        yield PumpRig(wall, model, face, thread, gateway, ctl)
    finally:
        thread.stop()
        face.unplug()
        driver.close()
        gw_bus.shutdown()
        ctl_bus.shutdown()


@pytest.fixture
def rig() -> Iterator[PumpRig]:
    with make_rig() as r:
        yield r


def test_boot_pre_operational_pdos_and_sdo_of_the_command_line(rig: PumpRig) -> None:
    rig.run_for(1.05)
    beats = rig.ctl.of(Heartbeat)
    assert beats[0].state is NmtState.BOOTUP
    assert beats[-1].state is NmtState.PRE_OPERATIONAL
    status = rig.last_status()
    assert status.state is PumpState.STOPPED
    assert status.alarms & PumpAlarm.NOT_OPERATIONAL
    # SDO expedited upload of 0x2001 (concentration): request 40 01 20 00, by hand
    answers: list[bytes] = []
    rig.ctl.endpoint.on_raw(0x580 + NODE, lambda m: answers.append(bytes(m.data)))
    rig.ctl.endpoint.send_raw(0x600 + NODE, bytes([0x40, 0x01, 0x20, 0, 0, 0, 0, 0]))
    rig.run_for(0.05)
    assert answers == [bytes([0x43, 0x01, 0x20, 0]) + (20_000).to_bytes(4, "little")]


def test_set_rate_runs_the_real_pump_at_the_quantised_rate(rig: PumpRig) -> None:
    # 12.345 mL/h has 5 digits: the NE-1000 gets 12.34 (half to even), 12 340 uL/h
    assert quantise_rate_ul_h(12_345) == (Decimal("12.34"), Decimal("12340.000"))
    rig.start_infusion(12_345)
    assert rig.model.state is PumpState.INFUSING
    assert rig.model.rate_ul_h == 12_340
    status = rig.last_status()
    assert (status.state, status.rate_ul_h, status.cmd_seq_ack) == (
        PumpState.INFUSING,
        12_340,
        rig.ctl.seq,
    )
    assert not status.alarms
    # a new rate while running, then rate 0: the pump is stopped (RAT 0 cannot be sent)
    rig.ctl.command(PumpCommand.SET_RATE, 600_000)
    rig.run_for(1.0)
    assert rig.model.rate_ul_h == 600_000 and rig.last_status().rate_ul_h == 600_000
    rig.ctl.command(PumpCommand.SET_RATE, 0)
    rig.run_for(1.0)
    assert rig.model.state is PumpState.STOPPED
    status = rig.last_status()
    assert (status.state, status.rate_ul_h) == (PumpState.STOPPED, 0)


def test_volume_comes_from_the_pumps_dis_reply(rig: PumpRig) -> None:
    rig.start_infusion(360_000)  # 100 uL/s
    rig.run_for(10.0)
    volume = rig.ctl.of(PumpVolume)[-1]
    # about 1.1 mL: DIS has 4 digits in mL (1 uL below 10 mL); the DIS was read at most one
    # period (100 uL here) before the model's volume now
    assert 0 <= rig.model.infused_ul - volume.volume_infused_ul <= 100 + 1
    assert volume.syringe_remaining_x10_ml == (50_000 - volume.volume_infused_ul) // 100


def test_nmt_stop_stops_the_pump_and_silences_the_pdos(rig: PumpRig) -> None:
    rig.start_infusion(100_000)
    rig.ctl.endpoint.send(Nmt(NmtCommand.STOP, NODE))
    rig.run_for(0.05)
    assert rig.model.state is PumpState.STOPPED
    n = len(rig.ctl.of(PumpStatus))
    rig.run_for(2.0)
    assert len(rig.ctl.of(PumpStatus)) == n
    assert rig.ctl.of(Heartbeat)[-1].state is NmtState.STOPPED


def test_pre_operational_stops_the_pump(rig: PumpRig) -> None:
    rig.start_infusion(100_000)
    rig.ctl.endpoint.send(Nmt(NmtCommand.ENTER_PRE_OPERATIONAL, NODE))
    rig.run_for(1.0)
    assert rig.model.state is PumpState.STOPPED
    assert rig.last_status().state is PumpState.STOPPED


def _comm_faults(rig: PumpRig) -> list[Emcy]:
    return [e for e in rig.ctl.of(Emcy) if e.error_code == 0x8130]


def test_deadman_no_command_for_cmd_timeout_stops_the_pump(rig: PumpRig) -> None:
    rig.start_infusion(100_000)
    t0 = rig.wall.t  # the last KEEPALIVE was sent at t0 - 0.5
    took = rig.until(lambda: bool(_comm_faults(rig)), 4.0, keepalive=False)
    # cmd_timeout 3 s after the last command (sent at t0 - 0.5 s), seen at the next step
    assert 3.0 - 0.5 <= took <= 3.0 - 0.5 + 0.02
    rig.run_for(1.0, keepalive=False)
    assert rig.model.state is PumpState.STOPPED
    status = rig.last_status()
    assert status.state is PumpState.ALARM and status.alarms & PumpAlarm.COMMAND_TIMEOUT
    assert rig.wall.t > t0


def test_deadman_controller_heartbeat_missing_stops_the_pump(rig: PumpRig) -> None:
    rig.start_infusion(100_000)
    rig.until(lambda: bool(_comm_faults(rig)), 4.0, heartbeat=False)
    rig.run_for(1.0, heartbeat=False)
    assert rig.model.state is PumpState.STOPPED
    assert rig.last_status().alarms & PumpAlarm.COMMAND_TIMEOUT


def test_unplugged_pty_raises_comm_fault_within_the_bound(rig: PumpRig) -> None:
    rig.start_infusion(100_000)
    assert not _comm_faults(rig)
    with rig.thread.lock:
        rig.face.unplug()
    took = rig.until(lambda: bool(_comm_faults(rig)), 5.0)
    # a closed port fails at the next exchange: at most one period (plus a loop wait) later,
    # within the gateway's stated bound
    assert took <= PERIOD_S + LOOP_S <= rig.gateway.comm_fault_bound_s
    rig.run_for(0.05)
    status = rig.last_status()
    assert status.state is PumpState.ALARM
    assert status.alarms & PumpAlarm.COMMAND_TIMEOUT
    assert status.rate_ul_h == 0
    assert rig.gateway.driver.counters.comm_faults >= 1


def test_silent_pump_raises_comm_fault_after_every_retry(rig: PumpRig) -> None:
    rig.start_infusion(100_000)
    timeouts0 = rig.gateway.driver.counters.timeouts
    rig.thread.paused.set()  # the pump stops answering (its port stays open)
    took = rig.until(lambda: bool(_comm_faults(rig)), 5.0)
    assert took <= PERIOD_S + LOOP_S
    counters = rig.gateway.driver.counters
    assert counters.timeouts - timeouts0 == 1 + 2  # the first attempt and two retries
    assert rig.gateway.comm_fault_bound_s == pytest.approx(PERIOD_S + 3 * 0.05 + LOOP_S)
    # the pump answers again: CLEAR_ALARM clears the fault, the pump stays stopped until RUN
    rig.thread.paused.clear()
    rig.ctl.command(PumpCommand.CLEAR_ALARM)
    rig.run_for(1.5)
    assert not rig.gateway.serial_fault
    assert rig.model.state is PumpState.STOPPED
    assert rig.last_status().state is PumpState.STOPPED


def test_pump_refusing_a_rate_reports_command_rejected() -> None:
    # the gateway allows 1200 mL/h, the pump behind it only 500 mL/h: it answers ?OOR
    with make_rig(PumpConfig(DrugCode.PROPOFOL, 20_000, max_rate_ul_h=500_000)) as rig:
        rig.start_infusion(800_000)
        assert [e for e in rig.ctl.of(Emcy) if e.error_code == 0xFF01]
        assert any(s.alarms & PumpAlarm.COMMAND_REJECTED for s in rig.ctl.of(PumpStatus))
        # refused once (not retried), and the pump is not run at its old stored rate
        assert len([e for e in rig.ctl.of(Emcy) if e.error_code == 0xFF01]) == 1
        assert rig.model.state is PumpState.STOPPED


# --------------------------------------------------------------------------------------------
# Monitor


def test_bis_vista_messages_become_bis_proc_and_silence_makes_bis_invalid() -> None:
    wall = FakeWall()
    config = MonitorConfig()
    face = BisVistaFace(BisMonitor(config, 0.0))
    truth = BisMonitor(config, 0.0)  # the same model, sampled by the test
    gw_bus, ctl_bus = _buses()
    gateway = MonitorGateway.__new__(MonitorGateway)
    clock = GatewayClock(1.0, wall)
    driver = BisVistaDriver.open(face.port_path, silence_timeout_s=2.0, clock=clock)
    MonitorGateway.__init__(gateway, gw_bus, driver, NODE_BIS_MONITOR, clock=clock)
    ctl = Controller(Endpoint(ctl_bus, clock=wall))
    for cob in (0x1B0, 0x2B0, 0x3B0, heartbeat_cob_id(NODE_BIS_MONITOR)):
        ctl.endpoint.on(cob, ctl.collect)
    try:
        gateway.start()
        for k, bis in enumerate((97.7, 61.25, 44.0)):
            wall.t = float(k)
            face.step(wall.t, bis)
            sample = truth.sample(wall.t, bis)
            deadline = time.monotonic() + HANG_S
            while len(ctl.of(BisProc1)) < k + 1:
                assert time.monotonic() < deadline
                gateway.step(0.01)
                ctl.endpoint.poll(0.0)
            p1 = ctl.of(BisProc1)[-1]
            expected = BisProc1.from_physical(
                sample.bis, sample.sqi_pct, sample.suppression_ratio_pct
            )
            assert (p1.bis_x10, p1.sqi_x10_pct, p1.sr_x10_pct) == (
                expected.bis_x10,
                expected.sqi_x10_pct,
                expected.sr_x10_pct,
            )
            assert ctl.of(BisProc3)[-1].flags & BisFlags.BIS_VALID
            assert isinstance(ctl.frames[-1][1], Heartbeat)  # the message's last frame
        # silence: nothing for 2 s -> BIS invalid, once per period
        n = len(ctl.of(BisProc1))
        while wall.t < 5.5:
            wall.t = round(wall.t + 0.01, 9)
            gateway.step(0.0)
            ctl.endpoint.poll(0.0)
        invalid = ctl.of(BisProc1)[n:]
        assert invalid and all(p.bis_x10 == NO_VALUE for p in invalid)
        assert len(invalid) == 2  # t = 4 (2 s after the last message), then t = 5
        assert not ctl.of(BisProc3)[-1].flags & BisFlags.BIS_VALID
    finally:
        face.unplug()
        driver.close()
        gw_bus.shutdown()
        ctl_bus.shutdown()


def test_bis_frames_of_no_reading_are_all_no_value() -> None:
    p1, p2, p3 = bis_frames(None)
    assert (p1.bis_x10, p1.sqi_x10_pct, p1.sr_x10_pct) == (NO_VALUE,) * 3
    assert (p2.emg_x100_db, p2.sef95_x100_hz, p2.total_power_x100_db) == (NO_VALUE,) * 3
    assert p3.flags == BisFlags(0)


def test_gateway_clock_follows_the_simulation_clock_and_never_goes_back() -> None:
    wall = FakeWall()
    clock = GatewayClock(10.0, wall)  # speed 10
    wall.t = 2.0
    assert clock() == pytest.approx(20.0)  # free running before any SIM_CLOCK
    clock.on_sim_clock(0.0)  # tick 0 at gateway time 20: offset 20
    wall.t = 2.05
    assert clock() == pytest.approx(20.5)
    wall.t = 2.3  # the emulator is held up: at most one tick past its last SIM_CLOCK
    assert clock() == pytest.approx(21.0)
    clock.on_sim_clock(1.0)
    assert clock() == pytest.approx(21.0)
    wall.t = 2.32
    assert clock() == pytest.approx(21.2)
    # no SIM_CLOCK for SIM_CLOCK_LOST_S: free running again, continuously
    wall.t = 2.3 + SIM_CLOCK_LOST_S / 10.0
    assert clock() == pytest.approx(21.0 + 1.0)
    wall.t += 0.1
    assert clock() == pytest.approx(22.0 + 1.0)
    clock.on_sim_clock(2.0)  # a late clock: the time holds, never goes back
    assert clock() == pytest.approx(23.0)
    wall.t += 0.05
    assert clock() == pytest.approx(23.5)


def test_with_sim_clock_a_bis_message_waits_for_the_sim_clock_of_its_tick() -> None:
    wall = FakeWall()
    face = BisVistaFace(BisMonitor(MonitorConfig(), 0.0))
    gw_bus, ctl_bus = _buses()
    clock = GatewayClock(1.0, wall)
    driver = BisVistaDriver.open(face.port_path, silence_timeout_s=2.0, clock=clock)
    gateway = MonitorGateway(gw_bus, driver, NODE_BIS_MONITOR, clock=clock, sim_clock=True)
    emulator = Endpoint(ctl_bus, clock=wall)  # the simulation clock's sender, and a listener
    order: list[str] = []
    emulator.on(0x1B0, lambda r: order.append("BIS_PROC1"))
    try:
        gateway.start()

        def step_until(condition: Callable[[], bool], limit_s: float) -> float:
            start = wall.t
            deadline = time.monotonic() + HANG_S
            while not condition():
                assert time.monotonic() < deadline and wall.t - start <= limit_s
                wall.t = round(wall.t + 0.01, 9)
                gateway.step(0.005)
                emulator.poll(0.0)
            return wall.t - start

        # tick 0: the message comes first, the SIM_CLOCK 0.2 s later: BIS_PROC1 follows it
        face.step(0.0, 97.0)
        step_until(lambda: bool(gateway._pending), 0.5)
        step_until(lambda: wall.t >= 0.2, 0.5)
        assert order == []
        emulator.send(SimClock(0, ClockMode.REAL_TIME))
        step_until(lambda: bool(order), 0.1)
        # tick 1: no SIM_CLOCK at all: forwarded after one period of wall time
        wall.t = 1.0
        face.step(1.0, 96.0)
        step_until(lambda: bool(gateway._pending), 0.5)
        arrived = wall.t
        step_until(lambda: len(order) == 2, 1.5)
        assert PERIOD_S <= wall.t - arrived <= PERIOD_S + 0.02
    finally:
        face.unplug()
        driver.close()
        gw_bus.shutdown()
        ctl_bus.shutdown()


def test_command_line_refuses_bad_input_at_the_edge(capsys: pytest.CaptureFixture[str]) -> None:
    from bridge.processes.gateway import main
    from protocols.session import GatewayExit

    channel = f"test-gateway-{next(_channels)}"
    common = ["--drug", "propofol", "--concentration", "20000"]
    common += ["--interface", "virtual", "--channel", channel, "--can-profile", "classic"]
    with pytest.raises(SystemExit) as bad_node:
        main(["pump", "--port", "loop://", "--node", "0x30", *common])
    assert bad_node.value.code == 2
    assert "--node: 0x30 is not a pump node (0x21 or 0x22)" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["pump", "--port", "loop://", "--node", "0x21", *common, "--max-rate-ul-h", "2e7"])
    assert "max_rate" in capsys.readouterr().err
    code = main(["pump", "--port", "/dev/no-such-port", "--node", "0x21", *common])
    assert code == GatewayExit.SERIAL
    assert "cannot open" in capsys.readouterr().err
