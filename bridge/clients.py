"""The controller's side of the bus: clients of the two pumps and the BIS monitor, the NMT
master, SDO through the canopen package, and the heartbeat consumer of every device.

Two layers:

* :class:`PumpClient`, :class:`MonitorClient` and :class:`DeviceClients` keep what the controller
  knows of each device: its latest frames (PUMP_STATUS with its CmdSeqAck, PUMP_VOLUME,
  BIS_PROC1..3), the simulation time at which each arrived (so a BIS has an age), and the EMCY
  frames received since the last tick. No I/O: the owner feeds them delivered frames
  (:meth:`DeviceClients.update`) with the current simulation time, and reads
  :meth:`DeviceClients.tick_inputs` for :class:`controllers.supervisor.ControllerCore`.
* :class:`ControllerLink` attaches node 0x01 to the bus through a
  :class:`bridge.node.Endpoint` (E2E counters and receivers, dispatch that survives bad frames,
  heartbeat watches): every delivered frame goes to a queue that the owner drains in arrival
  order (:meth:`ControllerLink.get`), so a lockstep tick is handled in one thread,
  deterministically. The owner's thread receives in :meth:`ControllerLink.get` itself (no
  hand-off between threads per frame, which is most of a fast lockstep tick's cost), except while
  blocking canopen SDO transfers run (:meth:`ControllerLink.sdo_read`, a ``canopen.RemoteNode``
  with our EDS per device; :meth:`ControllerLink.receiving` for several): then the endpoint's
  receive thread feeds them and the queue. It sends PUMP_CMD (E2E-stamped by the endpoint),
  EMCY, NMT, the controller heartbeat and SIM_ACK.

KEEPALIVE at least every 1 s: the controller sends one PUMP_CMD per pump per tick
(:mod:`controllers.supervisor`), and a tick lasts 1 s of simulation time, i.e. at most 1 s of
wall time in real-time mode with a speed factor >= 1 and less in lockstep.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import queue
import time
from collections.abc import Iterable, Iterator
from typing import Final

import can
import canopen

from bridge.node import Endpoint, Received
from controllers.supervisor import PumpObservation, TickInputs
from protocols.descriptions import bis_monitor_object_dictionary, pump_object_dictionary
from protocols.frames import (
    BisProc1,
    BisProc2,
    BisProc3,
    Emcy,
    Frame,
    Heartbeat,
    Nmt,
    NmtCommand,
    NmtState,
    PumpStatus,
    PumpVolume,
    SimAck,
    SimClock,
)
from protocols.ids import (
    COB_BIS_PROC1,
    COB_BIS_PROC2,
    COB_BIS_PROC3,
    COB_SIM_CLOCK,
    NODE_BIS_MONITOR,
    NODE_CONTROLLER,
    PUMP_NODE_IDS,
    emcy_cob_id,
    heartbeat_cob_id,
    pump_status_cob_id,
    pump_volume_cob_id,
    sdo_tx_cob_id,
)

__all__ = [
    "DEVICE_NODE_IDS",
    "HEARTBEAT_TIMEOUT_S",
    "SDO_TIMEOUT_S",
    "ControllerLink",
    "DeviceClients",
    "MonitorClient",
    "PumpClient",
    "SdoReadError",
    "TickCompletion",
    "is_tick_end",
]

logger = logging.getLogger(__name__)

#: every device the controller consumes the heartbeat of: both pumps, then the monitor
DEVICE_NODE_IDS: Final = (*PUMP_NODE_IDS, NODE_BIS_MONITOR)
#: a device whose heartbeat is missing this long is lost (3 periods of its 1000 ms 0x1017), s
HEARTBEAT_TIMEOUT_S: Final = 3.0
#: how long one SDO request waits for its response, s (canopen's default is 0.3 s)
SDO_TIMEOUT_S: Final = 1.0


class SdoReadError(RuntimeError):
    """An SDO upload failed (abort or no response); names the node and the object."""


@dataclasses.dataclass
class PumpClient:
    """What the controller knows of one pump: its latest PUMP_STATUS and PUMP_VOLUME (with the
    simulation time each arrived, s)."""

    node_id: int
    status: PumpStatus | None = None
    status_t_s: float | None = None
    volume: PumpVolume | None = None
    volume_t_s: float | None = None

    @property
    def cmd_seq_ack(self) -> int | None:
        """The pump's last accepted CmdSeq (None before its first PUMP_STATUS)."""
        return None if self.status is None else self.status.cmd_seq_ack

    def update(self, frame: PumpStatus | PumpVolume, t_s: float) -> None:
        if isinstance(frame, PumpStatus):
            self.status, self.status_t_s = frame, t_s
        else:
            self.volume, self.volume_t_s = frame, t_s

    def observation(self) -> PumpObservation:
        return PumpObservation(self.status, self.volume)


@dataclasses.dataclass
class MonitorClient:
    """What the controller knows of the BIS monitor: its latest BIS_PROC1..3 (with the
    simulation time each arrived, s)."""

    bis1: BisProc1 | None = None
    bis1_t_s: float | None = None
    bis2: BisProc2 | None = None
    bis3: BisProc3 | None = None
    bis3_t_s: float | None = None

    def bis_age_s(self, t_s: float) -> float | None:
        """Age of the latest BIS_PROC1 at ``t_s``, s (None before the first)."""
        return None if self.bis1_t_s is None else t_s - self.bis1_t_s

    def update(self, frame: BisProc1 | BisProc2 | BisProc3, t_s: float) -> None:
        if isinstance(frame, BisProc1):
            self.bis1, self.bis1_t_s = frame, t_s
        elif isinstance(frame, BisProc2):
            self.bis2 = frame
        else:
            self.bis3, self.bis3_t_s = frame, t_s


class DeviceClients:
    """The two pump clients, the monitor client and the EMCY frames not yet handed to a tick."""

    def __init__(self) -> None:
        self.pumps = {node: PumpClient(node) for node in PUMP_NODE_IDS}
        self.monitor = MonitorClient()
        self._emcy: list[Emcy] = []
        #: every device EMCY received, with the simulation time, s
        self.emcy_log: list[tuple[float, Emcy]] = []

    def update(self, frame: Frame, t_s: float) -> None:
        """Take one delivered frame received at simulation time ``t_s`` (others are ignored)."""
        if isinstance(frame, PumpStatus | PumpVolume):
            self.pumps[frame.node_id].update(frame, t_s)
        elif isinstance(frame, BisProc1 | BisProc2 | BisProc3):
            self.monitor.update(frame, t_s)
        elif isinstance(frame, Emcy) and frame.node_id in DEVICE_NODE_IDS:
            self._emcy.append(frame)
            self.emcy_log.append((t_s, frame))

    def tick_inputs(self, t_s: float) -> TickInputs:
        """The inputs of tick ``t_s``; hands over (and forgets) the pending EMCY frames."""
        emcy, self._emcy = tuple(self._emcy), []
        return TickInputs(
            t_s=t_s,
            bis1=self.monitor.bis1,
            bis1_received_t_s=self.monitor.bis1_t_s,
            bis3=self.monitor.bis3,
            pumps={node: pump.observation() for node, pump in self.pumps.items()},
            emcy=emcy,
        )


#: the COB-IDs the controller consumes: the clock, the devices' process frames, EMCY, heartbeat
_CONSUMED: Final = (
    COB_SIM_CLOCK,
    *(pump_status_cob_id(n) for n in PUMP_NODE_IDS),
    *(pump_volume_cob_id(n) for n in PUMP_NODE_IDS),
    COB_BIS_PROC1,
    COB_BIS_PROC2,
    COB_BIS_PROC3,
    *(emcy_cob_id(n) for n in DEVICE_NODE_IDS),
    *(heartbeat_cob_id(n) for n in DEVICE_NODE_IDS),
)


class ControllerLink:
    """Node 0x01 on the bus: receive queue, NMT master, SDO client, heartbeat consumer, sender.

    Parameters
    ----------
    bus
        An open python-can bus (shut down by :meth:`close`).
    heartbeat_timeout_s
        A device whose heartbeat is missing this long (monotonic wall clock) is lost, s.
    sdo_timeout_s
        Response timeout of one SDO request, s.
    """

    def __init__(
        self,
        bus: can.BusABC,
        heartbeat_timeout_s: float = HEARTBEAT_TIMEOUT_S,
        sdo_timeout_s: float = SDO_TIMEOUT_S,
    ) -> None:
        self.bus = bus
        self.endpoint = Endpoint(bus, clock=time.monotonic, name="controller")
        # SimpleQueue (C): a put from the receive thread costs no Condition hand-off
        self._queue: queue.SimpleQueue[Received] = queue.SimpleQueue()
        for cob_id in _CONSUMED:
            self.endpoint.on(cob_id, self._queue.put)
        for node in DEVICE_NODE_IDS:
            self.endpoint.watch_heartbeat(node, heartbeat_timeout_s)
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self.nodes: dict[int, canopen.RemoteNode] = {}
        for node in DEVICE_NODE_IDS:
            od = (
                bis_monitor_object_dictionary(node)
                if node == NODE_BIS_MONITOR
                else pump_object_dictionary(node)
            )
            remote = canopen.RemoteNode(node, od)
            remote.sdo.RESPONSE_TIMEOUT = sdo_timeout_s
            self.endpoint.network.add_node(remote)
            self.endpoint.forward_to_canopen(sdo_tx_cob_id(node))
            self.nodes[node] = remote
        self._closed = False

    # ------------------------------------------------------------------ receiving

    def get(self, timeout_s: float) -> Received | None:
        """The next delivered frame, in arrival order, or None after ``timeout_s``.

        Raises ``can.CanOperationError`` on a bus failure (here, or in the receive thread of
        :meth:`receiving` once the queue is empty).
        """
        receiving = self.endpoint.receiving
        if not receiving and self._queue.empty():
            self.endpoint.poll(timeout_s)  # in this thread: the handlers fill the queue
        try:
            return self._queue.get(block=receiving, timeout=timeout_s)
        except queue.Empty:
            error = self.endpoint.receive_error
            if error is not None:
                raise can.CanOperationError(f"controller: the bus failed ({error})") from error
            return None

    def last_heartbeat_s(self, node_id: int) -> float | None:
        """Monotonic time of the latest heartbeat of device ``node_id`` (None before it)."""
        return self.endpoint.last_heartbeat_s(node_id)

    def heartbeat_state(self, node_id: int) -> NmtState | None:
        return self.endpoint.heartbeat_state(node_id)

    def lost_devices(self, now_s: float, since_s: float | None = None) -> tuple[int, ...]:
        """Devices whose heartbeat is overdue at ``now_s`` (monotonic, s).

        A device counts as lost when neither its latest heartbeat nor ``since_s`` (the moment
        the controller last let the session go on: its SIM_ACK in lockstep) is within
        :attr:`heartbeat_timeout_s` of ``now_s``. Before a device's first heartbeat nothing is
        lost.
        """
        lost = []
        for node in DEVICE_NODE_IDS:
            last = self.endpoint.last_heartbeat_s(node)
            if last is None:
                continue
            reference = last if since_s is None else max(last, since_s)
            if now_s >= reference + self.heartbeat_timeout_s:
                lost.append(node)
        return tuple(lost)

    # ------------------------------------------------------------------ sending

    def send(self, frames: Iterable[Frame]) -> list[Frame]:
        """Send frames in order (process frames get their E2E counter); returns them as sent."""
        return [self.endpoint.send(frame) for frame in frames]

    def nmt(self, command: NmtCommand, node_ids: Iterable[int] = DEVICE_NODE_IDS) -> None:
        """NMT master: send ``command`` to each of ``node_ids`` (0 = all nodes)."""
        self.send(Nmt(command, node) for node in node_ids)

    def heartbeat(self) -> None:
        """The controller's own heartbeat (Operational)."""
        self.endpoint.send(Heartbeat(NODE_CONTROLLER, NmtState.OPERATIONAL))

    def sim_ack(self, t_ms: int) -> None:
        """SIM_ACK of tick ``t_ms``."""
        self.endpoint.send(SimAck(t_ms, NODE_CONTROLLER))

    # ------------------------------------------------------------------ SDO

    @contextlib.contextmanager
    def receiving(self) -> Iterator[None]:
        """A block during which the endpoint's receive thread handles the bus (delivered frames
        still go to :meth:`get`'s queue), as blocking canopen SDO transfers need. Nested blocks
        share the thread of the outermost."""
        if self.endpoint.receiving:
            yield
            return
        self.endpoint.start_receive_thread()
        try:
            yield
        finally:
            self.endpoint.stop_receive_thread()

    def sdo_read(self, node_id: int, index: int, subindex: int = 0) -> int:
        """Upload an integer object of device ``node_id`` over SDO (canopen ``RemoteNode``).

        Raises
        ------
        SdoReadError
            On an SDO abort or no response; the message names the node and the object.
        """
        node = self.nodes[node_id]
        where = f"node 0x{node_id:02X}, object 0x{index:04X}:{subindex}"
        try:
            entry = node.sdo[index]
            variable = entry[subindex] if subindex else entry
        except KeyError:
            raise SdoReadError(f"{where}: not in the device's EDS") from None
        try:
            with self.receiving():
                value = variable.raw  # type: ignore[union-attr]
        except canopen.SdoAbortedError as exc:
            raise SdoReadError(f"{where}: SDO abort ({exc})") from exc
        except canopen.SdoCommunicationError as exc:
            raise SdoReadError(f"{where}: no SDO response ({exc})") from exc
        if isinstance(value, bool) or not isinstance(value, int):
            raise SdoReadError(f"{where}: expected an integer, read {value!r}")
        return value

    # ------------------------------------------------------------------ closing

    def close(self) -> None:
        """Stop receiving and shut the bus down (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self.endpoint.stop_receive_thread()
        self.bus.shutdown()


def is_tick_end(frame: Frame) -> bool:
    """The monitor's heartbeat: the last frame of a lockstep tick (SESSION_CONTRACT step 3)."""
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
            self._end_seen = True
        clock = self.clock
        if not self._end_seen or clock is None or clock.t_ms == self._done_t_ms:
            return None
        self._done_t_ms = clock.t_ms
        self._end_seen = False
        return clock
