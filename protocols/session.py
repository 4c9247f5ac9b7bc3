"""The session contract: how the processes of a TIVA-CAN HIL session start, tick, end and leave
their files. PROTOCOL.md section 6 gives the simulation clock; this module says what it leaves
open, once, and every process uses it from here.

Processes: ``tiva-emulator`` (the patient, pumps 0x21/0x22 and monitor 0x30 as CANopen nodes,
and the simulation clock), ``tiva-controller`` (node 0x01), and on a serial session one
``tiva-bridge`` gateway per device; the embedded hub (``python -m bridge.processes.hub``) when no
other bus is configured. ``tiva-hil run`` starts them as children of one session folder.

Start-up handshake
    Every child prints :data:`READY` alone on a line of its stdout once it can take part (the
    hub prints ``READY <port>``); the session waits for the controller's line first (an MPC
    builds its solver before it), then starts the emulator. The nodes boot (boot-up heartbeat,
    NMT pre-operational). The controller sends its heartbeat (0x701) every wall second until it
    sees the first SIM_CLOCK; the emulator starts tick 0 once it has seen one, so either may
    start first.

Lockstep tick t (whole seconds of simulation time, one tick per second)
    1. the emulator advances the patient and the devices from t - 1 to t (at t = 0 nothing
       advances: the awake patient, BIS = E0);
    2. it sends SIM_CLOCK(t, lockstep, running);
    3. then, in this order: for pump 0x21, then 0x22, its queued EMCY frames, PUMP_STATUS and
       PUMP_VOLUME; for the monitor BIS_PROC1, BIS_PROC2, BIS_PROC3; then the heartbeats of
       0x21, 0x22 and 0x30 (a node in NMT Stopped sends its heartbeat only);
    4. the controller runs its tick (:class:`TickCompletion`: SIM_CLOCK(t) and the monitor's
       heartbeat, in either order, complete tick t, each tick once) and answers with its
       PUMP_CMD frames (one per pump: SET_RATE where the uL/h changes, KEEPALIVE otherwise),
       its EMCY frames, its heartbeat and SIM_ACK(t);
    5. the emulator waits for SIM_ACK(t) (wall-clock timeout: a miss is counted and recorded),
       serving SDO and NMT meanwhile; the controller's heartbeat and NMT act on arrival at t,
       the PUMP_CMD frames received before the ACK are applied in arrival order at t and hold
       over [t, t + 1); the row of tick t is written; then tick t + 1;
    6. after the last tick the emulator sends SIM_CLOCK(t_end, lockstep, finished).

    In real time tick t starts at wall time t / speed after tick 0 (monotonic clock), SIM_ACK
    is not awaited, and frames act at the simulation time of their arrival (the wall clock
    scaled by the speed, never past the next tick); heartbeat losses are measured on that
    clock.

Where PROTOCOL.md is silent
    - Start: the nodes boot (boot-up heartbeats, NMT Pre-operational); tick 0 begins once a
      controller heartbeat (0x701, any state) has been seen, within ``--startup-timeout-s`` of
      wall time (else exit 4). The controller sends its heartbeat every wall second until it sees
      SIM_CLOCK(0), so either process may start first.
    - NMT commands, SDO requests and the controller heartbeat take effect on arrival, at the tick's
      time t; only PUMP_CMD frames wait for the ACK. After NMT Reset node / Reset communication a
      node sends its boot-up message and its E2E counters restart.
    - PDOs go out in Pre-operational and Operational (PUMP_STATUS Alarms bit6 says "not
      operational"), none in Stopped, where only the heartbeat is sent and SDO is not served.
    - A pump's EMCY is sent in the tick after its event (a command rejected at SIM_ACK(t) is
      reported by EMCY 0xFF01 and Alarms bit4 in tick t + 1).
    - Controller heartbeat lost (the consumer heartbeat time of 0x1016:1, 3 s, on the simulation
      clock: three ticks without one): the pumps' deadman has stopped the infusion at that tick;
      its frames are sent, its row written, and the process exits with code 3.

Files (in the session folder): :data:`BUS_LOG`, :data:`METRICS_FILE`, :data:`SESSION_FILE`,
:data:`PROCESSES_FILE`, the figure :data:`FIGURE_FILE`, the rerun recordings
:data:`RRD_FILES`, and a folder per process (:data:`EMULATOR_DIR`, :data:`CONTROLLER_DIR`) with
its per-tick CSV and its summary.

Exit codes: :class:`EmulatorExit`, :class:`ControllerExit`, :class:`GatewayExit`; 2 is a bad
command line for every process (argparse).
"""

from __future__ import annotations

import enum
from typing import Final

from protocols.frames import ClockMode, Frame, Heartbeat, SimClock
from protocols.ids import NODE_BIS_MONITOR

__all__ = [
    "BUS_LOG",
    "BUS_WIRE_LOG",
    "CONTROLLER_DIR",
    "CONTROLLER_EVENTS_FILE",
    "CONTROLLER_STEPS_FILE",
    "CONTROLLER_SUMMARY_FILE",
    "EMULATOR_CSV_FILE",
    "EMULATOR_DIR",
    "EMULATOR_SUMMARY_FILE",
    "FIGURE_FILE",
    "METRICS_FILE",
    "PROCESSES_FILE",
    "READY",
    "RRD_FILES",
    "SERIAL_FACES_FILE",
    "SESSION_FILE",
    "SESSION_KEY_FILE",
    "TICK_S",
    "ControllerExit",
    "EmulatorExit",
    "GatewayExit",
    "TickCompletion",
    "is_tick_end",
]

#: the simulation tick, s (one tick is 1 s of simulation time)
TICK_S: Final = 1.0
#: the line a child prints on stdout once it can take part in the session (the hub: ``READY
#: <port>``)
READY: Final = "READY"

#: every frame of the session, candump ``.log`` format
BUS_LOG: Final = "bus.log"
#: the wire as it is under the secure profile (secured CAN FD frames, refused ones included)
BUS_WIRE_LOG: Final = "bus_wire.log"
#: the session's key of the secure profile (mode 0600)
SESSION_KEY_FILE: Final = "secoc.key"
#: the induction metrics of the session
METRICS_FILE: Final = "metrics.json"
#: command line, configuration, versions, bus, the children's exit codes and reasons
SESSION_FILE: Final = "session.json"
#: the pids of the session's processes
PROCESSES_FILE: Final = "processes.json"
#: the session at a glance
FIGURE_FILE: Final = "session.png"
#: the rerun recording each side writes in the session folder
RRD_FILES: Final[dict[str, str]] = {
    "emulator": "emulator.rrd",
    "controller": "controller.rrd",
    "replay": "replay.rrd",
}
EMULATOR_DIR: Final = "emulator"
CONTROLLER_DIR: Final = "controller"
#: the emulator's per-tick record and summary (in its folder)
EMULATOR_CSV_FILE: Final = "emulator.csv"
EMULATOR_SUMMARY_FILE: Final = "emulator_summary.json"
#: the serial emulator's pty paths, ``{"0x21": "/dev/pts/N", ...}`` (in its folder)
SERIAL_FACES_FILE: Final = "serial_faces.json"
#: the controller's per-step record, its events and its summary (in its folder)
CONTROLLER_STEPS_FILE: Final = "controller_steps.csv"
CONTROLLER_EVENTS_FILE: Final = "controller_events.csv"
CONTROLLER_SUMMARY_FILE: Final = "controller.json"


class EmulatorExit(enum.IntEnum):
    """``tiva-emulator``'s exit codes."""

    #: the session's end, or SIGINT / SIGTERM (the records are complete to the tick in progress)
    OK = 0
    BUS_FAILED = 1
    CONTROLLER_LOST = 3
    NO_CONTROLLER = 4


class ControllerExit(enum.IntEnum):
    """``tiva-controller``'s exit codes."""

    OK = 0
    #: a bus or start failure
    ERROR = 1
    #: a device's drug code or concentration differs from what the controller was told
    REFUSED = 3
    #: a device's heartbeat was lost (the emulator is gone)
    PEER_LOST = 4
    INTERRUPTED = 130
    TERMINATED = 143


class GatewayExit(enum.IntEnum):
    """``tiva-bridge``'s exit codes."""

    OK = 0
    ERROR = 1
    #: the serial device cannot be opened or does not answer at start
    SERIAL = 5


def is_tick_end(frame: Frame) -> bool:
    """The monitor's heartbeat: the last frame of a lockstep tick (step 3 above)."""
    return isinstance(frame, Heartbeat) and frame.node_id == NODE_BIS_MONITOR


class TickCompletion:
    """When the controller runs a tick: SIM_CLOCK(t) and the monitor's heartbeat, in either
    order, complete tick t, and each tick runs once.

    In lockstep one sender (the emulator) sends SIM_CLOCK(t) first and the monitor's heartbeat
    last, so the tick runs on the heartbeat with all the tick's frames in. In real time through
    ``tiva-bridge`` gateways the clock and the monitor's frames come from different senders and
    may pass each other on the way: a heartbeat that comes before SIM_CLOCK(t) completes tick t
    when the clock comes (a rule that waited for the heartbeat after the clock would skip tick
    t). Heartbeats before the first SIM_CLOCK (boot-up) complete nothing.
    """

    def __init__(self) -> None:
        #: the latest SIM_CLOCK (None before the first)
        self.clock: SimClock | None = None
        self._done_t_ms: int | None = None
        self._end_seen = False

    def on_frame(self, frame: Frame) -> SimClock | None:
        """Take a delivered frame; the clock of the tick it completes, or None."""
        if isinstance(frame, SimClock):
            self.clock = frame
        elif self.clock is not None and is_tick_end(frame):
            # in lockstep the monitor's heartbeat cannot pass the clock: one for a tick already
            # done is a repeat (heartbeats carry no E2E counter) and must not complete the next
            done = self.clock.t_ms == self._done_t_ms
            self._end_seen = not (done and self.clock.mode is ClockMode.LOCKSTEP)
        clock = self.clock
        if not self._end_seen or clock is None or clock.t_ms == self._done_t_ms:
            return None
        self._done_t_ms = clock.t_ms
        self._end_seen = False
        return clock
