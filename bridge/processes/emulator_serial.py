"""The emulator's serial-faces mode (``tiva-emulator --serial-faces``): its devices on ptys.

Instead of CAN nodes, the emulator presents each pump model of its
:class:`~patient_emulator.emulator_core.EmulatorCore` as an emulated NE-1000
(:class:`~bridge.processes.serial_faces.Ne1000Face`) and its monitor as a BIS Vista stream
(:class:`~bridge.processes.serial_faces.BisVistaFace`), each on a pty; ``tiva-bridge`` processes
connect them to the bus. On the bus the emulator is only the simulation clock.

Real time only (serial devices have no simulation clock): tick t starts at wall time t / speed
after tick 0 (monotonic clock). Per tick: the pump faces are stepped to t, the core advances to
t (the pumps deliver what their faces set over [t - 1, t)), SIM_CLOCK(t, real time, running) is
sent, then the monitor face sends the message of tick t (the core's measured BIS, through a
monitor model of the same configuration, so the stream carries the value the CAN monitor would
send); until the next tick the pump faces answer their gateways at the scaled wall time. The
row of tick t is written at the end of its interval, as in the CAN real-time mode. Before tick
0, while it waits for the controller's heartbeat, the pump faces answer at t = 0 (the gateways
start their pumps then).

If the emulator is held up (a loaded machine) for more than a tick, the simulation slips: the
late tick starts now and the ticks after it follow from there, rather than a burst of ticks
that would give the controller no time to answer (:attr:`SerialFacesEmulator.slips`). The
gateways follow SIM_CLOCK, so their deadlines slip with it.

The pty paths are written to ``OUT/serial_faces.json`` (``{"0x21": "/dev/pts/N", ...}``) and
logged, then ``READY`` is printed on stdout.
"""

from __future__ import annotations

import json
import logging
import math
import select
import threading
import time
from collections.abc import Callable
from pathlib import Path

import can

from bridge.node import Endpoint
from bridge.processes.serial_faces import BisVistaFace, Ne1000Face
from patient_emulator.emulator_core import PUMPS, TICK_S, EmulatorCore, EmulatorRecord
from patient_emulator.monitor import BisMonitor
from protocols.frames import ClockMode, ClockState, SimClock
from protocols.ids import NODE_BIS_MONITOR, NODE_CONTROLLER
from protocols.session import READY, EmulatorExit
from protocols.session import SERIAL_FACES_FILE as FACES_FILE

__all__ = ["SerialFacesEmulator"]

logger = logging.getLogger("tiva-emulator")

#: longest wait for pty input (a face answers as soon as it has some) or a bus poll, s of wall
#: time
_POLL_S = 0.02
#: wall time between the last SIM_CLOCK (FINISHED) and closing the ptys, s: the gateways hear
#: that the session is over before their ports go, and take the closed port for its end
_LINGER_S = 0.5


class SerialFacesEmulator:
    """The emulator's loop with its devices on ptys (see the module docstring).

    Parameters
    ----------
    bus
        The session bus (not shut down here).
    core
        The patient and devices, before tick 0.
    t_end_s
        The last tick, s.
    speed
        Simulated seconds per wall second.
    startup_timeout_s
        Wall-clock wait for the controller's first heartbeat, s.
    heartbeat_timeout_s
        The controller's heartbeat is lost after this long (scaled clock), s.
    on_record
        Called with each tick's row (and False: no SIM_ACK is awaited).
    wall_clock
        Monotonic wall clock, s.
    unplug_s
        Fault injection: close the pty of pump node ``n`` at tick ``unplug_s[n]`` (s), right
        after that tick's SIM_CLOCK (a pulled cable).
    """

    def __init__(
        self,
        bus: can.BusABC,
        core: EmulatorCore,
        t_end_s: float,
        speed: float = 1.0,
        startup_timeout_s: float = 60.0,
        heartbeat_timeout_s: float = 3.0,
        on_record: Callable[[EmulatorRecord, bool], None] | None = None,
        wall_clock: Callable[[], float] = time.monotonic,
        unplug_s: dict[int, float] | None = None,
    ) -> None:
        if not (math.isfinite(speed) and speed > 0.0):
            raise ValueError(f"speed: must be finite and > 0, got {speed!r}")
        self.core = core
        self.n_ticks = round(t_end_s / TICK_S)
        self.speed = float(speed)
        self.startup_timeout_s = startup_timeout_s
        self.on_record = on_record
        self._wall = wall_clock
        self._wall_t0: float | None = None
        self._t = 0.0
        self.stop_requested = threading.Event()
        self.slips = 0
        self.slipped_wall_s = 0.0
        self.endpoint = Endpoint(bus, clock=self._now, name="tiva-emulator")
        self.endpoint.watch_heartbeat(NODE_CONTROLLER, heartbeat_timeout_s)
        core.boot()
        self.pump_faces = {node: Ne1000Face(core.pumps[node], 0.0) for node in PUMPS}
        self.monitor_face = BisVistaFace(BisMonitor(core.settings.monitor, 0.0))
        self.unplug_s = dict(unplug_s or {})
        for node in self.unplug_s:
            if node not in self.pump_faces:
                raise ValueError(f"unplug_s: 0x{node:02X} is not a pump node (0x21 or 0x22)")

    @property
    def port_paths(self) -> dict[str, str]:
        """The pty of each device, by node id (``"0x21"``...)."""
        paths = {f"0x{node:02X}": face.port_path for node, face in self.pump_faces.items()}
        paths[f"0x{NODE_BIS_MONITOR:02X}"] = self.monitor_face.port_path
        return paths

    def announce(self, out: Path) -> None:
        """Write ``out/serial_faces.json``, log the paths, print the ready line."""
        text = json.dumps(self.port_paths)
        (out / FACES_FILE).write_text(text + "\n", encoding="utf-8")
        logger.info("serial faces: %s (%s)", text, out / FACES_FILE)
        print(READY, flush=True)  # alone on stdout: a reader may wait for it with select

    def _now(self) -> float:
        if self._wall_t0 is None:
            return self._t
        elapsed = (self._wall() - self._wall_t0) * self.speed
        return min(max(elapsed, self._t), self._t + TICK_S)

    def _serve(self, until_wall_s: float, done: Callable[[], bool]) -> bool:
        """Answer the pump faces and handle frames until ``done()`` or the wall deadline."""
        fds = [f.fileno for f in self.pump_faces.values() if f.fileno is not None]
        while not done():
            if self.stop_requested.is_set():
                return False
            remaining = until_wall_s - self._wall()
            if remaining <= 0.0:
                break
            select.select(fds, [], [], min(remaining, _POLL_S))
            t = self._now()
            for face in self.pump_faces.values():
                face.step(t)
            self.endpoint.poll(0.0)
        return done()

    def run(self) -> int:
        """Wait for the controller, run every tick; returns the exit code of tiva-emulator."""
        try:
            return self._run()
        except can.CanError as exc:
            logger.error("the bus failed: %s", exc)
            return EmulatorExit.BUS_FAILED
        finally:
            for face in (*self.pump_faces.values(), self.monitor_face):
                face.unplug()

    def _run(self) -> int:
        ep = self.endpoint
        deadline = self._wall() + self.startup_timeout_s
        seen = self._serve(deadline, lambda: ep.heartbeat_state(NODE_CONTROLLER) is not None)
        if self.stop_requested.is_set():
            return EmulatorExit.OK
        if not seen:
            logger.error("no controller heartbeat within %.1f s", self.startup_timeout_s)
            return EmulatorExit.NO_CONTROLLER
        self._wall_t0 = self._wall()
        for k in range(self.n_ticks + 1):
            late_s = self._wall() - (self._wall_t0 + k * TICK_S / self.speed)
            if late_s > TICK_S / self.speed:  # held up for more than a tick: slip, not burst
                self._wall_t0 += late_s
                self.slips += 1
                self.slipped_wall_s += late_s
            self._t = t = k * TICK_S
            for face in self.pump_faces.values():
                face.step(t)
            self.core.advance(t)
            ep.send(SimClock(round(t * 1000), ClockMode.REAL_TIME, ClockState.RUNNING))
            for node, t_unplug in self.unplug_s.items():
                if t >= t_unplug and self.pump_faces[node].plugged:
                    self.pump_faces[node].unplug()
                    logger.warning(
                        "t = %g s: pump 0x%02X's pty unplugged (fault injection)", t, node
                    )
            now = self.core.record()
            self.monitor_face.step(t, now.bis_true + now.noise_bis)
            if NODE_CONTROLLER in ep.lost_heartbeats(t):
                logger.error("t = %g s: controller heartbeat lost, stopping", t)
                self._emit()
                return EmulatorExit.CONTROLLER_LOST
            self._serve(self._wall_t0 + (k + 1) * TICK_S / self.speed, lambda: False)
            self._emit()
            if self.stop_requested.is_set():
                return EmulatorExit.OK
        ep.send(SimClock(round(self._t * 1000), ClockMode.REAL_TIME, ClockState.FINISHED))
        self._serve(self._wall() + _LINGER_S, lambda: False)
        return EmulatorExit.OK

    def _emit(self) -> None:
        if self.on_record is not None:
            self.on_record(self.core.record(), False)
