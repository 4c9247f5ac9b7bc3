"""The controller's side of the bus: node 0x01 as NMT master, SDO client (the canopen
package) and heartbeat consumer of every device.

:class:`ControllerLink` attaches node 0x01 to the bus through a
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
import logging
import queue
import time
from collections.abc import Iterable, Iterator
from typing import Final

import can
import canopen

from bridge.node import Endpoint, Received
from protocols.descriptions import bis_monitor_object_dictionary, pump_object_dictionary
from protocols.errors import TivaHilError
from protocols.frames import (
    Frame,
    Heartbeat,
    Nmt,
    NmtCommand,
    NmtState,
    SimAck,
)
from protocols.ids import (
    COB_BIS_PROC1,
    COB_BIS_PROC2,
    COB_BIS_PROC3,
    COB_SIM_CLOCK,
    DEVICE_NODE_IDS,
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
    "HEARTBEAT_TIMEOUT_S",
    "SDO_TIMEOUT_S",
    "ControllerLink",
    "SdoReadError",
]

logger = logging.getLogger(__name__)

#: a device whose heartbeat is missing this long is lost (3 periods of its 1000 ms 0x1017), s
HEARTBEAT_TIMEOUT_S: Final = 3.0
#: how long one SDO request waits for its response, s (canopen's default is 0.3 s)
SDO_TIMEOUT_S: Final = 1.0


class SdoReadError(TivaHilError, RuntimeError):
    """An SDO upload failed (abort or no response); names the node and the object."""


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
