"""``tiva-bridge``: a serial pump or monitor presented on the bus as its TIVA-CAN node.

``tiva-bridge pump --port P --node 0x21 --drug propofol --concentration 20000`` turns an NE-1000
syringe pump on a serial port (any pyserial URL: ``/dev/ttyUSB0``, a pty) into the pump node of
PROTOCOL.md section 4; ``tiva-bridge monitor --port P`` turns a BIS Vista stream into the monitor
node 0x30 of section 5. The controller cannot tell a bridged device from an emulated one, apart
from timing.

Pump gateway (:class:`PumpGateway`)
-----------------------------------
The CAN side is the emulator's pump: a :class:`patient_emulator.pump.SyringePump` holds the
node's protocol state (NMT, CmdSeq and repeats, rejections, CmdSeqAck, the deadman on
``cmd_timeout`` and on the controller heartbeat of 0x1016:1, EMCY, the fallback policy), and its
object dictionary is served by :func:`bridge.processes.emulator.add_pump_sdo_server`, the
emulator's own SDO server, with the configuration given on the command line (drug code,
concentration, syringe, maximum rate, cmd_timeout...). The real pump is made to follow that
model:

- the model wants the pump running (NMT Operational, State INFUSING or BOLUS, rate > 0): the
  gateway sends ``RAT`` with the model's rate quantised by
  :func:`bridge.serial_ne1000.quantise_rate_ul_h` (mL/h, 4 digits: exact to 1 uL/h below
  10 mL/h, then half a step of the grid, at most 0.05 % of the rate above 10 mL/h) whenever it
  changes, and ``RUN`` if the pump is not infusing;
- otherwise (STOP, rate 0, ALARM, the deadman's fallback, NMT Stop or Pre-operational) it sends
  ``STP`` while the pump is running. A rate of 0 is never sent (the NE-1000 cannot take it).

PUMP_STATUS and PUMP_VOLUME come from the pump's replies: State from its status character
(``I`` INFUSING, or BOLUS while the model is in a bolus; ``S`` and ``P`` STOPPED; ``A``
ALARM), actual rate the realised rate while it infuses (else 0), Alarms and CmdSeqAck from the
model; volume infused from ``DIS`` (the pump's 4 digits: 1 uL below 10 mL, 10 uL below
100 mL...), syringe remaining = the configured syringe volume minus what the pump dispensed
since the gateway started (``CLD INF`` at start and on RESET_VOLUME, whose earlier volume is
kept for the syringe). PDOs, heartbeat and EMCY follow the emulator's rules (PDOs every second
in Pre-operational and Operational, none in Stopped); PUMP_STATUS is also sent at once after a
command is accepted or rejected (its new CmdSeqAck, or bit4) and on a fault.

Faults (Alarms bit3, EMCY 0x8130, State ALARM, the pump stopped):

- the deadman of the model (no valid PUMP_CMD for ``cmd_timeout``, or the controller heartbeat
  missing for the consumer time of 0x1016:1): the model enters its comm-fault and the gateway
  stops the real pump;
- the serial side fails (port closed or unplugged, no valid reply after every retry, or the
  pump's safe-mode timeout alarm ``A?T``): the gateway raises the pump's comm-fault on the bus
  at once. The gateway exchanges with the pump every period (1 s of its clock) and the
  driver's keep-alive period is that period, so a failure is seen within
  :attr:`bridge.serial_ne1000.Ne1000Driver.comm_fault_bound_s` (period + (1 + retries) x
  reply timeout; 2.5 s with the defaults at speed 1) and published within
  :attr:`PumpGateway.comm_fault_bound_s` (that plus one loop wait, :data:`LOOP_S`, wall time).
  The fault is latched: it ends with an accepted CLEAR_ALARM once the pump answers again, and
  the pump stays stopped until the next RUN;
- another alarm of the pump (stall ``A?S``: occlusion or empty syringe, and any other alarm
  code): Alarms bit0 (occlusion), EMCY 0xFF04, State ALARM, latched the same way;
- a command the pump refuses (``?OOR``...): Alarms bit4 in the next status, EMCY 0xFF01; after
  a refused rate the pump is kept stopped until the controller sends another rate.

The NE-1000 runs in safe mode (``SAF``): if the gateway or its host dies, the pump stops by
itself after its safe-mode timeout (``--safe-timeout-s``).

Monitor gateway (:class:`MonitorGateway`)
-----------------------------------------
Each BIS Vista processed-variables message becomes BIS_PROC1, BIS_PROC2, BIS_PROC3 and the
node's heartbeat (the monitor's one-second output is the node's period; a ``None`` value is
0xFFFF; BIS_PROC3 flags: bit0 BIS valid when BIS has a value, bit1 lead off, bit2 artifact).
Without a message for ``--silence-timeout-s`` (default 2 s) the gateway sends BIS invalid
(every value 0xFFFF, flags 0) and the heartbeat once per period. With ``--sim-clock`` a message
is forwarded only once the SIM_CLOCK of its tick has arrived (at most one period later): the
controller takes the monitor's heartbeat after SIM_CLOCK(t) as the end of tick t, and frames
of two producers may reach it through a hub in either order.

Time
----
Device periods, ``cmd_timeout`` and the heartbeat times are in the gateway's seconds
(:class:`GatewayClock`): the monotonic wall clock times ``--speed`` (default 1, a real device;
the emulated devices of ``tiva-hil run --via serial`` may run faster); with ``--sim-clock`` (a
HIL session, where the emulator's simulation clock is on the bus), the time of its SIM_CLOCK
frames, advanced by the scaled wall clock by at most one tick, as the emulator's own devices
do: if the emulator is held up, so are the gateways' deadlines; and no periodic frame is sent
before the first SIM_CLOCK (the emulated devices' first PDOs are those of tick 0). Serial
timeouts are wall time.

Exit codes: 0 on SIGINT or SIGTERM (the real pump is stopped first), 1 bus failure, 2 bad
command line, 5 the serial device cannot be opened or does not answer at start.
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
import threading
import time
from collections.abc import Callable
from decimal import Decimal
from types import FrameType

import can

from bridge.bus import add_bus_arguments, open_bus_from_args
from bridge.node import Endpoint, Received
from bridge.processes.pump_sdo import add_pump_sdo_server
from bridge.secure_bus import KeyFileError, add_secure_arguments, wrap_secure
from bridge.serial_bis import BisCommError, BisReading, BisVistaDriver
from bridge.serial_ne1000 import (
    RUNNING,
    Ne1000AlarmError,
    Ne1000CommError,
    Ne1000Driver,
    Ne1000DriverError,
    quantise_rate_ul_h,
)
from patient_emulator.pump import CommandResult, PumpConfig, PumpError, SyringePump
from protocols.descriptions import DrugCode, bis_monitor_object_dictionary
from protocols.frames import (
    NO_VALUE,
    BisFlags,
    BisProc1,
    BisProc2,
    BisProc3,
    ClockState,
    Emcy,
    EmcyCode,
    ErrorRegister,
    Heartbeat,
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
    COB_SIM_CLOCK,
    NODE_BIS_MONITOR,
    PUMP_NODE_IDS,
    heartbeat_cob_id,
    pump_cmd_cob_id,
)
from protocols.ne1000 import AlarmCode, Ne1000Status
from protocols.session import READY, GatewayExit

__all__ = [
    "LOOP_S",
    "PERIOD_S",
    "GatewayClock",
    "MonitorGateway",
    "PumpGateway",
    "main",
]

logger = logging.getLogger("tiva-bridge")

#: the node's period (PDOs, heartbeat, serial exchanges), s of the gateway clock
PERIOD_S = 1.0
#: longest wait on the bus in the gateway loop, s of wall time
LOOP_S = 0.05
#: the simulation clock's tick, s (PROTOCOL.md section 6)
TICK_S = 1.0
#: without a SIM_CLOCK for this long (gateway s) the gateway's clock runs free again
SIM_CLOCK_LOST_S = 5.0
#: monitor: BIS invalid after this long without a message, s of the gateway clock
DEFAULT_SILENCE_TIMEOUT_S = 2.0

#: command results after which PUMP_STATUS is sent at once ("1 s and on change")
_STATUS_CHANGES = frozenset({CommandResult.ACCEPTED, CommandResult.REJECTED})
_DRUGS = {"propofol": DrugCode.PROPOFOL, "remifentanil": DrugCode.REMIFENTANIL}


class GatewayClock:
    """The gateway's time, s: the monotonic wall clock since start times ``speed``; once a
    SIM_CLOCK is seen (:meth:`on_sim_clock`), the simulation time of the latest one plus the
    scaled wall time since, never more than one tick past it (the emulator's own rule), offset
    so that the time never goes back. Without a SIM_CLOCK for :data:`SIM_CLOCK_LOST_S` it runs
    free again (continuously). :attr:`finished` once a SIM_CLOCK said the session is over (its
    devices then go away: a serial port that fails after it is the expected end)."""

    def __init__(self, speed: float = 1.0, wall: Callable[[], float] = time.monotonic) -> None:
        if not (math.isfinite(speed) and speed > 0.0):
            raise ValueError(f"speed: must be finite and > 0, got {speed!r}")
        self.speed = float(speed)
        self.wall = wall
        self._wall0 = wall()
        self._sim: tuple[float, float, float] | None = None  # (t_s, wall at it, offset)
        self._last = 0.0
        self.finished = False

    def on_sim_clock(self, t_sim_s: float) -> None:
        """A SIM_CLOCK(t) arrived."""
        now = self()
        offset = now - t_sim_s if self._sim is None else self._sim[2]
        self._sim = (t_sim_s, self.wall(), max(offset, now - t_sim_s))

    def _on_frame(self, received: Received) -> None:
        frame = received.frame
        assert isinstance(frame, SimClock)
        self.on_sim_clock(frame.t_s)
        if frame.state is ClockState.FINISHED:
            self.finished = True

    @property
    def following(self) -> bool:
        """True once a SIM_CLOCK was seen."""
        return self._sim is not None

    def follow(self, endpoint: Endpoint) -> None:
        """Follow the SIM_CLOCK frames ``endpoint`` receives."""
        endpoint.on(COB_SIM_CLOCK, self._on_frame)

    def __call__(self) -> float:
        if self._sim is None:
            value = (self.wall() - self._wall0) * self.speed
        else:
            t_s, wall_s, offset = self._sim
            e = (self.wall() - wall_s) * self.speed
            ahead = min(e, TICK_S) if e <= SIM_CLOCK_LOST_S else e - (SIM_CLOCK_LOST_S - TICK_S)
            value = offset + t_s + ahead
        self._last = max(self._last, value)
        return self._last


def _run(gateway: PumpGateway | MonitorGateway, shutdown: Callable[[], None]) -> int:
    """Step ``gateway`` until a stop request (then ``shutdown``); returns the exit code."""
    try:
        while not gateway.stop_requested.is_set():
            gateway.step()
    except can.CanError as exc:
        logger.error("node 0x%02X: the bus failed: %s", gateway.node_id, exc)
        return 1
    finally:
        shutdown()
    return 0


# ------------------------------------------------------------------------------------ pump


class PumpGateway:
    """An NE-1000 on a serial port as pump node ``config``'s drug (see the module docstring).

    Parameters
    ----------
    bus
        The session bus (not shut down here).
    driver
        The pump's driver, not started yet; its keep-alive period must not exceed
        :data:`PERIOD_S` / ``speed`` (see :meth:`make_driver`).
    node_id
        0x21 or 0x22.
    config
        The object dictionary values (drug code, concentration, syringe, maximum rate...).
    speed
        Gateway seconds per wall second.
    wall_clock
        Monotonic wall clock, s.
    sim_clock
        HIL: the gateway's clock follows the SIM_CLOCK frames on the bus (:class:`GatewayClock`),
        and before the first one no periodic frame is sent (as from the emulated devices, whose
        first PDOs are those of tick 0).
    """

    def __init__(
        self,
        bus: can.BusABC,
        driver: Ne1000Driver,
        node_id: int,
        config: PumpConfig,
        *,
        speed: float = 1.0,
        wall_clock: Callable[[], float] = time.monotonic,
        sim_clock: bool = False,
    ) -> None:
        if node_id not in PUMP_NODE_IDS:
            raise ValueError(f"node_id: 0x{node_id:02X} is not a pump node (0x21 or 0x22)")
        self.clock = GatewayClock(speed, wall_clock)
        if driver.keepalive_period_s > PERIOD_S / self.clock.speed + 1e-9:
            raise ValueError(
                f"driver.keepalive_period_s: {driver.keepalive_period_s:g} s exceeds the "
                f"gateway period {PERIOD_S / self.clock.speed:g} s of wall time"
            )
        self.node_id = node_id
        self.driver = driver
        self.model = SyringePump(config, 0.0)
        self.stop_requested = threading.Event()
        self.endpoint = Endpoint(bus, clock=self.clock, name=f"tiva-bridge 0x{node_id:02X}")
        ep = self.endpoint
        self.sim_clock = sim_clock
        if sim_clock:
            self.clock.follow(ep)
        ep.on(pump_cmd_cob_id(node_id), self._on_command)
        ep.on_drop(pump_cmd_cob_id(node_id), self._on_dropped)
        ep.on_nmt(node_id, self._on_nmt)
        self._heard: set[int] = set()
        self._watch_controller()
        self._error_register = 0
        self.sdo = add_pump_sdo_server(
            ep,
            node_id,
            config=lambda: self.model.config,
            reconfigure=self._reconfigure,
            error_register=lambda: self._error_register,
            serving=lambda: self.model.nmt_state is not NmtState.STOPPED,
        )
        # what the gateway knows of the real pump
        self._pump_status: Ne1000Status | None = None
        self._sent_rate_ul_h: int | None = None  # the rate last sent with RAT
        self._realised_ul_h = 0  # the rate the pump realises for it
        self._rate_ok = True  # False: the pump refused the last rate (kept stopped)
        self._infused_ul = 0  # DIS since the last CLD INF
        self._used_before_ul = 0  # dispensed before the last RESET_VOLUME
        # the gateway's own faults, latched until an accepted CLEAR_ALARM
        self._fault_bits = PumpAlarm(0)
        self._hold_stopped = False  # after a fault: stopped until the next accepted RUN
        self._rejected = False  # the pump refused a command: bit4 in the next status
        self._next_period_s = 0.0
        self.fault_events: list[tuple[float, str]] = []

    @staticmethod
    def make_driver(url: str, speed: float = 1.0, **kwargs: object) -> Ne1000Driver:
        """Open the pump's port with the keep-alive period the gateway needs."""
        return Ne1000Driver.open(url, keepalive_period_s=PERIOD_S / speed, **kwargs)

    # ---------------------------------------------------------------- properties

    @property
    def comm_fault_bound_s(self) -> float:
        """Longest wall time from a serial failure to the comm-fault on the bus, s."""
        return self.driver.comm_fault_bound_s + LOOP_S

    @property
    def serial_fault(self) -> bool:
        """True while a serial comm-fault (or pump alarm) is latched."""
        return bool(self._fault_bits)

    # ---------------------------------------------------------------- CAN side

    def _watch_controller(self) -> None:
        c = self.model.config
        if c.consumer_heartbeat_ms:
            self.endpoint.watch_heartbeat(c.heartbeat_producer_id, c.consumer_heartbeat_ms / 1e3)
            if c.heartbeat_producer_id not in self._heard:
                self._heard.add(c.heartbeat_producer_id)
                self.endpoint.on(heartbeat_cob_id(c.heartbeat_producer_id), self._on_heartbeat)

    def _on_heartbeat(self, received: Received) -> None:
        frame = received.frame
        assert isinstance(frame, Heartbeat)
        if frame.node_id == self.model.config.heartbeat_producer_id:
            self.model.heartbeat_received(received.t_s)

    def _reconfigure(self, config: PumpConfig) -> None:
        old = self.model.config
        self.model.reconfigure(self.clock(), config)
        if (config.heartbeat_producer_id, config.consumer_heartbeat_ms) != (
            old.heartbeat_producer_id,
            old.consumer_heartbeat_ms,
        ):
            self._watch_controller()

    def _on_command(self, received: Received) -> None:
        frame = received.frame
        assert isinstance(frame, PumpCmd)
        result = self.model.handle_command(
            received.t_s, frame.command, frame.cmd_seq, frame.argument
        )
        if result is CommandResult.ACCEPTED:
            if frame.command is PumpCommand.CLEAR_ALARM and self._fault_bits:
                self._try_clear_fault()
            elif frame.command is PumpCommand.RUN:
                self._hold_stopped = False
            elif frame.command is PumpCommand.RESET_VOLUME:
                self._reset_volume()
        self._sync()
        if frame.command is not PumpCommand.KEEPALIVE and result in _STATUS_CHANGES:
            self._publish_status()  # PUMP_STATUS on change: the new CmdSeqAck (or bit4)

    def _on_dropped(self, cob_id: int, kind: object, t_s: float) -> None:
        self.model.report_dropped_frame(t_s)
        self._sync()

    def _on_nmt(self, command: NmtCommand, t_s: float) -> None:
        before = self.model.nmt_state
        self.model.nmt_command(t_s, command)
        logger.info(
            "node 0x%02X: NMT %s: %s -> %s",
            self.node_id,
            command.name,
            before.name,
            self.model.nmt_state.name,
        )
        if command in (NmtCommand.RESET_NODE, NmtCommand.RESET_COMMUNICATION):
            self.endpoint.reset_counters(self.node_id)
            self.endpoint.send(Heartbeat(self.node_id, NmtState.BOOTUP))
        self._sync()

    # ---------------------------------------------------------------- serial side

    def _serial(self, what: str, call: Callable[[], object]) -> bool:
        """One driver call; a failure becomes a fault (latched) or a rejection. True if done."""
        try:
            call()
            return True
        except Ne1000CommError as exc:
            self._raise_fault(PumpAlarm.COMMAND_TIMEOUT, f"{what}: serial link failed: {exc}")
        except Ne1000AlarmError as exc:
            if exc.alarm is AlarmCode.SAFE_MODE_TIMEOUT:
                self._raise_fault(PumpAlarm.COMMAND_TIMEOUT, f"{what}: {exc}")
            else:
                self._raise_fault(PumpAlarm.OCCLUSION, f"{what}: {exc}")
        except (Ne1000DriverError, ValueError) as exc:  # refused (?OOR, ?NA...) or unsendable
            logger.warning("node 0x%02X: %s: %s", self.node_id, what, exc)
            self._rejected = True
            self._emcy(EmcyCode.COMMAND_REJECTED, ErrorRegister.MANUFACTURER)
        return False

    def _raise_fault(self, bit: PumpAlarm, text: str) -> None:
        new = not self._fault_bits & bit
        self._fault_bits |= bit
        self._hold_stopped = True
        if new:
            t = self.clock()
            # after the session's last SIM_CLOCK, or once told to stop, the serial devices go
            # away: an expected end
            over = self.clock.finished or self.stop_requested.is_set()
            level = logging.INFO if over else logging.ERROR
            end = " (after the end of the session)" if over else ""
            logger.log(level, "node 0x%02X: t = %.3f s: %s%s", self.node_id, t, text, end)
            self.fault_events.append((t, text))
            if bit is PumpAlarm.COMMAND_TIMEOUT:
                self._emcy(EmcyCode.HEARTBEAT, ErrorRegister.COMMUNICATION)
            else:
                self._emcy(EmcyCode.OCCLUSION, ErrorRegister.MANUFACTURER)
            self._publish_status()  # PUMP_STATUS on change

    def _try_clear_fault(self) -> None:
        try:
            self.driver.status()
        except Ne1000DriverError as exc:
            logger.warning("node 0x%02X: CLEAR_ALARM: the pump still fails: %s", self.node_id, exc)
            return
        self._fault_bits = PumpAlarm(0)
        self._emcy(EmcyCode.NO_ERROR, ErrorRegister.NONE)

    def _wants_running(self) -> bool:
        m = self.model
        return (
            not self._fault_bits
            and not self._hold_stopped
            and m.nmt_state is NmtState.OPERATIONAL
            and m.state in (PumpState.INFUSING, PumpState.BOLUS)
            and m.rate_ul_h > 0
        )

    def _pump_running(self) -> bool:
        return self._pump_status in RUNNING

    def _sync(self) -> None:
        """Drive the real pump to what the model wants (module docstring). While a fault is
        latched the serial side is tried once per period only (:meth:`_period`); after a rate
        the pump refused it is kept stopped until the next rate."""
        self._send_emcy()
        if self._fault_bits:
            return
        wants = self._wants_running()
        if wants and self.model.rate_ul_h != self._sent_rate_ul_h:
            self._set_rate(self.model.rate_ul_h)
        if wants and self._rate_ok:
            if not self._pump_running():
                self._serial("RUN", self._run)
        elif self._pump_running() or self._pump_status is None:
            self._serial("STP", self._stop)
        self._send_emcy()

    def _set_rate(self, rate_ul_h: int) -> None:
        def call() -> None:
            self._realised_ul_h = int(self.driver.set_rate(rate_ul_h))

        self._rate_ok = self._serial(f"RAT {rate_ul_h} uL/h", call)
        self._sent_rate_ul_h = rate_ul_h  # a refused rate is not sent again

    def _run(self) -> None:
        self._pump_status = self.driver.run()

    def _stop(self) -> None:
        self._pump_status = self.driver.stop()

    def _reset_volume(self) -> None:
        def call() -> None:
            self._infused_ul = int(self.driver.infused_ul())
            self.driver.clear_infused()
            self._used_before_ul += self._infused_ul
            self._infused_ul = 0

        self._serial("CLD INF", call)

    def _query(self) -> bool:
        """Status and dispensed volume (also the safe-mode keep-alive); True if answered."""

        def call() -> None:
            self._pump_status = self.driver.status()
            self._infused_ul = int(self.driver.infused_ul().to_integral_value())
            for event in self.driver.receive():
                if not event.solicited:
                    raise Ne1000AlarmError("(auto-alarm)", event.alarm)

        return self._serial("status", call)

    # ---------------------------------------------------------------- frames

    def _emcy(self, code: EmcyCode, register: ErrorRegister) -> None:
        self._error_register = int(register)
        self.endpoint.send(Emcy(self.node_id, int(code), int(register)))

    def _send_emcy(self) -> None:
        for event in self.model.take_emcy():
            self._error_register = int(event.error_register)
            self.endpoint.send(Emcy(self.node_id, int(event.code), int(event.error_register)))

    def status_frame(self) -> PumpStatus:
        """The PUMP_STATUS the gateway sends now (publishes the model's status)."""
        status = self.model.publish_status(self.clock())
        alarms = PumpAlarm(status.alarms) | self._fault_bits
        if self._rejected:
            alarms |= PumpAlarm.COMMAND_REJECTED
            self._rejected = False
        if self._fault_bits or status.state is PumpState.ALARM:
            state = PumpState.ALARM
        elif self._pump_status in RUNNING:
            state = PumpState.BOLUS if status.state is PumpState.BOLUS else PumpState.INFUSING
        elif self._pump_status is Ne1000Status.ALARM:
            state = PumpState.ALARM
        else:
            state = PumpState.STOPPED
        infusing = state in (PumpState.INFUSING, PumpState.BOLUS)
        rate = self._realised_ul_h if infusing else 0
        return PumpStatus(self.node_id, state, alarms, rate, status.cmd_seq_ack)

    def volume_frame(self) -> PumpVolume:
        """The PUMP_VOLUME of the pump's latest DIS."""
        syringe_ul = self.model.config.syringe_volume_ul
        remaining_ul = max(syringe_ul - self._used_before_ul - self._infused_ul, 0)
        return PumpVolume(
            self.node_id, min(self._infused_ul, 0xFFFF_FFFF), min(remaining_ul // 100, NO_VALUE - 1)
        )

    def _publish_status(self) -> None:
        if self.model.nmt_state is not NmtState.STOPPED:
            self.endpoint.send(self.status_frame())

    def _period(self) -> None:
        if self._query() and self._fault_bits and self._pump_running():
            self._serial("STP", self._stop)  # the pump answers again: keep it stopped
        self._sync()
        if self.sim_clock and not self.clock.following:
            return  # like the emulated pumps: no periodic frames before tick 0
        if self.model.nmt_state is not NmtState.STOPPED:
            self.endpoint.send(self.status_frame())
            self.endpoint.send(self.volume_frame())
        self.endpoint.send(Heartbeat(self.node_id, self.model.nmt_state))

    # ---------------------------------------------------------------- the run

    def start(self) -> None:
        """Start the pump (safe mode, stopped, dispensed volume cleared) and boot the node.

        Raises
        ------
        Ne1000DriverError
            The pump does not answer or is not an NE-1000.
        """
        version = self.driver.start()
        self.driver.stop()
        self._pump_status = self.driver.status()
        self.driver.clear_infused()
        self.driver.take_events()  # the power-on reset alarm, acknowledged by start()
        logger.info("node 0x%02X: NE-1000 firmware %s, safe mode", self.node_id, version)
        self.model.boot(self.clock())
        self.endpoint.send(Heartbeat(self.node_id, NmtState.BOOTUP))
        self._next_period_s = self.clock()

    def step(self, timeout_s: float = LOOP_S) -> None:
        """Handle the bus for up to ``timeout_s`` of wall time, then the model, the serial side
        and the periodic frames that are due. Raises ``can.CanError`` if the bus fails."""
        wait = (self._next_period_s - self.clock()) / self.clock.speed
        self.endpoint.poll(max(0.0, min(timeout_s, wait)))
        now = self.clock()
        self.model.advance(now)  # the deadman fires here
        self._sync()
        if now >= self._next_period_s:
            self._next_period_s = max(self._next_period_s + PERIOD_S, now)
            self._period()

    def run(self) -> int:
        """Step until a stop request (then stop the pump); returns the exit code."""
        return _run(self, self.shutdown)

    def shutdown(self) -> None:
        """Stop the real pump (if it answers) and close the port."""
        try:
            self.driver.stop()
        except Ne1000DriverError as exc:
            if self.clock.finished or self.stop_requested.is_set():  # the session is over
                logger.info("node 0x%02X: no stop at exit, port closed: %s", self.node_id, exc)
            else:
                logger.warning("node 0x%02X: stop at exit failed: %s", self.node_id, exc)
        self.driver.close()


# ------------------------------------------------------------------------------------ monitor


def bis_frames(reading: BisReading | None) -> tuple[BisProc1, BisProc2, BisProc3]:
    """BIS_PROC1..3 of a processed-variables message (None: BIS invalid, no values)."""
    if reading is None:
        return (
            BisProc1(NO_VALUE, NO_VALUE, NO_VALUE),
            BisProc2(NO_VALUE, NO_VALUE, NO_VALUE),
            BisProc3(BisFlags(0), 0, NO_VALUE),
        )
    v = reading.values

    def wire(x: int | None) -> int:
        return NO_VALUE if x is None else x

    flags = BisFlags(0)
    if v.bis_tenths is not None:
        flags |= BisFlags.BIS_VALID
    if v.lead_off:
        flags |= BisFlags.LEAD_OFF
    if v.artifact_bits:
        flags |= BisFlags.ARTIFACT
    return (
        BisProc1(wire(v.bis_tenths), wire(v.sqi_permille), wire(v.sr_permille)),
        BisProc2(wire(v.emg_centidb), wire(v.sef95_centihz), wire(v.total_power_centidb)),
        BisProc3(flags, v.bursts_per_min or 0, min(v.impedance_ohm, NO_VALUE)),
    )


_MONITOR_NMT = {NmtCommand.START: NmtState.OPERATIONAL, NmtCommand.STOP: NmtState.STOPPED}


class MonitorGateway:
    """A BIS Vista stream as the monitor node (see the module docstring).

    Parameters
    ----------
    bus
        The session bus (not shut down here).
    driver
        The stream's driver (its clock should be :attr:`clock`; see :meth:`make_driver`).
    node_id
        The node id (0x30).
    speed, wall_clock, sim_clock
        As for :class:`PumpGateway`. With ``sim_clock``, a message is also held until the
        SIM_CLOCK of its tick has been received (at most one period), so that on the bus the
        monitor's frames of tick t, whose heartbeat ends the tick for the controller, follow
        SIM_CLOCK(t) as they do from the emulator itself (at most one period of wall time:
        the gateway's clock stands still while SIM_CLOCK does).
    clock
        The gateway's clock, if the driver already runs on it (:meth:`make`).
    """

    def __init__(
        self,
        bus: can.BusABC,
        driver: BisVistaDriver,
        node_id: int = NODE_BIS_MONITOR,
        *,
        speed: float = 1.0,
        wall_clock: Callable[[], float] = time.monotonic,
        clock: GatewayClock | None = None,
        sim_clock: bool = False,
    ) -> None:
        self.clock = clock or GatewayClock(speed, wall_clock)
        self.node_id = node_id
        self.driver = driver
        self.nmt_state = NmtState.BOOTUP
        self.stop_requested = threading.Event()
        self.endpoint = Endpoint(bus, clock=self.clock, name=f"tiva-bridge 0x{node_id:02X}")
        self.endpoint.on_nmt(node_id, self._on_nmt)
        self.sim_clock = sim_clock
        self._sim_clocks = 0  # SIM_CLOCK frames received
        self._sim_clocks_sent = 0  # ... when the latest message was forwarded
        if sim_clock:
            self.clock.follow(self.endpoint)
            self.endpoint.on(COB_SIM_CLOCK, self._on_sim_clock)
        self._pending: list[BisReading] = []
        self._pending_wall_s = 0.0  # wall time the pending messages arrived
        self.sdo = self.endpoint.add_sdo_server(
            node_id,
            bis_monitor_object_dictionary(node_id),
            lambda: self.nmt_state is not NmtState.STOPPED,
        )
        self._last_sent_s = 0.0
        self.port_failed: str | None = None

    @staticmethod
    def make(
        bus: can.BusABC,
        url: str,
        node_id: int = NODE_BIS_MONITOR,
        *,
        speed: float = 1.0,
        silence_timeout_s: float = DEFAULT_SILENCE_TIMEOUT_S,
        sim_clock: bool = False,
    ) -> MonitorGateway:
        """Open ``url`` and make the gateway, the driver on the gateway's clock."""
        clock = GatewayClock(speed, time.monotonic)
        driver = BisVistaDriver.open(url, silence_timeout_s=silence_timeout_s, clock=clock)
        return MonitorGateway(bus, driver, node_id, clock=clock, sim_clock=sim_clock)

    def _on_sim_clock(self, received: Received) -> None:
        self._sim_clocks += 1

    def _on_nmt(self, command: NmtCommand, t_s: float) -> None:
        if command in (NmtCommand.RESET_NODE, NmtCommand.RESET_COMMUNICATION):
            self.endpoint.reset_counters(self.node_id)
            self.endpoint.send(Heartbeat(self.node_id, NmtState.BOOTUP))
        self.nmt_state = _MONITOR_NMT.get(NmtCommand(command), NmtState.PRE_OPERATIONAL)

    def _send(self, reading: BisReading | None) -> None:
        if self.nmt_state is not NmtState.STOPPED:
            for frame in bis_frames(reading):
                self.endpoint.send(frame)
        self.endpoint.send(Heartbeat(self.node_id, self.nmt_state))
        self._last_sent_s = self.clock()

    def start(self) -> None:
        """Boot the node (boot-up message, Pre-operational)."""
        self.endpoint.send(Heartbeat(self.node_id, NmtState.BOOTUP))
        self.nmt_state = NmtState.PRE_OPERATIONAL
        self._last_sent_s = self.clock()

    def step(self, timeout_s: float = LOOP_S) -> None:
        """Handle the bus, forward every new message; BIS invalid after silence."""
        self.endpoint.poll(0.0)
        if self._pending or self.port_failed is not None:
            self.endpoint.poll(timeout_s)  # the SIM_CLOCK a message waits for
        else:
            try:
                self._pending.extend(self.driver.poll(timeout_s))
                self._pending_wall_s = self.clock.wall()
            except BisCommError as exc:
                self.port_failed = str(exc)
                self.endpoint.poll(0.0)  # the last SIM_CLOCK may have come meanwhile
                if self.clock.finished or self.stop_requested.is_set():  # the session is over
                    logger.info("node 0x%02X: %s, after the end of the session", self.node_id, exc)
                else:
                    logger.error("node 0x%02X: %s: BIS invalid from now on", self.node_id, exc)
        now = self.clock()
        if self._pending:
            if (
                not self.sim_clock
                or self._sim_clocks > self._sim_clocks_sent
                or self.clock.wall() - self._pending_wall_s >= PERIOD_S / self.clock.speed
            ):
                for reading in self._pending:
                    self._send(reading)
                self._pending.clear()
                self._sim_clocks_sent = self._sim_clocks
        elif now - self._last_sent_s >= PERIOD_S and (not self.sim_clock or self.clock.following):
            if self.port_failed is not None or self.driver.is_silent(now):
                self._send(None)
            elif now - self._last_sent_s >= 1.5 * PERIOD_S and not self.sim_clock:
                self.endpoint.send(Heartbeat(self.node_id, self.nmt_state))  # a late message
                self._last_sent_s = now

    def run(self) -> int:
        return _run(self, lambda: self.driver.close())


# ------------------------------------------------------------------------------------ the CLI


def _node_id(text: str) -> int:
    try:
        value = int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"node: {text!r} is not an integer (0x21...)") from None
    if not 1 <= value <= 127:
        raise argparse.ArgumentTypeError(f"node: {value} is out of range 1..127")
    return value


def _number(name: str, kind: type, lo: float, unit: str = "") -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: {text!r} is not a number") from None
        if not (math.isfinite(value) and value >= lo):
            raise argparse.ArgumentTypeError(f"{name}: {text!r} must be >= {lo:g}{unit}")
        return value  # type: ignore[no-any-return]

    return parse


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tiva-bridge",
        description="Serial-to-CAN gateway: an NE-1000 pump or a BIS Vista monitor on a serial "
        "port presented as its TIVA-CAN node.",
    )
    sub = parser.add_subparsers(dest="device", required=True)
    pump = sub.add_parser("pump", help="an NE-1000 syringe pump as node 0x21 or 0x22")
    monitor = sub.add_parser("monitor", help="a BIS Vista monitor as node 0x30")
    for p in (pump, monitor):
        p.add_argument("--port", required=True, help="pyserial URL: /dev/ttyUSB0, a pty...")
        p.add_argument(
            "--speed",
            type=_number("speed", float, 1e-3),
            default=1.0,
            help="gateway seconds per wall second (default 1: a real device)",
        )
        p.add_argument(
            "--sim-clock",
            action="store_true",
            help="HIL: follow the simulation clock on the bus (SIM_CLOCK) as emulated devices do",
        )
        p.add_argument("--log-level", default="INFO", help="logging level (%(default)s)")
        add_bus_arguments(p)
        add_secure_arguments(p)
    pump.add_argument("--node", type=_node_id, required=True, help="0x21 or 0x22")
    pump.add_argument("--drug", choices=sorted(_DRUGS), required=True)
    pump.add_argument(
        "--concentration",
        type=_number("concentration", int, 1, " ug/mL"),
        required=True,
        help="ug/mL (object 0x2001)",
    )
    pump.add_argument("--syringe-x10-ml", type=_number("syringe", int, 1, " x0.1 mL"), default=500)
    pump.add_argument(
        "--max-rate-ul-h", type=_number("max_rate", int, 1, " uL/h"), default=1_200_000
    )
    pump.add_argument("--cmd-timeout-ms", type=_number("cmd_timeout", int, 1, " ms"), default=3000)
    pump.add_argument(
        "--consumer-heartbeat-ms",
        type=_number("consumer_heartbeat", int, 0, " ms"),
        default=3000,
        help="controller heartbeat timeout, object 0x1016:1 (0: not watched)",
    )
    pump.add_argument("--address", type=_number("address", int, 0), default=0)
    pump.add_argument("--safe-timeout-s", type=_number("safe_timeout", int, 1, " s"), default=5)
    pump.add_argument(
        "--reply-timeout-s", type=_number("reply_timeout", float, 1e-3, " s"), default=0.5
    )
    pump.add_argument("--retries", type=_number("retries", int, 0), default=2)
    pump.add_argument("--diameter-mm", type=Decimal, default=None, help="DIA at start (optional)")
    monitor.add_argument("--node", type=_node_id, default=NODE_BIS_MONITOR, help="(0x30)")
    monitor.add_argument(
        "--silence-timeout-s",
        type=_number("silence_timeout", float, 1e-3, " s"),
        default=DEFAULT_SILENCE_TIMEOUT_S,
    )
    return parser


def _install_signals(stop: threading.Event) -> None:
    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, on_signal)


def main(argv: list[str] | None = None) -> int:
    """Run one gateway; returns the exit code (module docstring)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s tiva-bridge %(levelname)s %(message)s"
    )
    config: PumpConfig | None = None
    if args.device == "pump":
        if args.node not in PUMP_NODE_IDS:
            parser.error(f"--node: 0x{args.node:02X} is not a pump node (0x21 or 0x22)")
        try:
            config = PumpConfig(
                drug_code=_DRUGS[args.drug],
                concentration_ug_ml=args.concentration,
                syringe_volume_x10_ml=args.syringe_x10_ml,
                max_rate_ul_h=args.max_rate_ul_h,
                cmd_timeout_ms=args.cmd_timeout_ms,
                consumer_heartbeat_ms=args.consumer_heartbeat_ms,
            )
            quantise_rate_ul_h(config.max_rate_ul_h)  # the rate format must carry it
        except (PumpError, ValueError) as exc:
            parser.error(str(exc))
    try:
        # the gateway is the bridged device's node: it secures its frames and checks the
        # controller's with the key of its configuration (--key-file)
        bus = wrap_secure(
            open_bus_from_args(args), args, f"tiva-bridge 0x{args.node:02X}", (args.node,)
        )
    except (can.CanError, ValueError, KeyFileError) as exc:
        print(f"tiva-bridge: error: cannot open the bus: {exc}", file=sys.stderr)
        return 1
    gateway: PumpGateway | MonitorGateway
    try:
        if config is not None:
            try:
                driver = PumpGateway.make_driver(
                    args.port,
                    args.speed,
                    address=args.address,
                    safe_timeout_s=args.safe_timeout_s,
                    reply_timeout_s=args.reply_timeout_s,
                    retries=args.retries,
                )
                gateway = PumpGateway(
                    bus, driver, args.node, config, speed=args.speed, sim_clock=args.sim_clock
                )
                gateway.start()
                if args.diameter_mm is not None:
                    driver.set_diameter(args.diameter_mm)
            except (Ne1000DriverError, ValueError) as exc:
                print(f"tiva-bridge: error: pump on {args.port}: {exc}", file=sys.stderr)
                return GatewayExit.SERIAL
            logger.info(
                "pump 0x%02X on %s: comm-fault bound %.3f s (wall)",
                args.node,
                args.port,
                gateway.comm_fault_bound_s,
            )
        else:
            try:
                gateway = MonitorGateway.make(
                    bus,
                    args.port,
                    args.node,
                    speed=args.speed,
                    silence_timeout_s=args.silence_timeout_s,
                    sim_clock=args.sim_clock,
                )
            except BisCommError as exc:
                print(f"tiva-bridge: error: monitor on {args.port}: {exc}", file=sys.stderr)
                return GatewayExit.SERIAL
            gateway.start()
        _install_signals(gateway.stop_requested)
        print(READY, flush=True)
        return gateway.run()
    finally:
        bus.shutdown()


if __name__ == "__main__":
    raise SystemExit(main())
