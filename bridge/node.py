"""A node endpoint: one process's attachment to the TIVA-CAN bus.

The python-can analogue of a CANopen stack's communication layer: the endpoint owns what every
node needs (E2E counters and receivers, dispatch by COB-ID, bad-frame counts, heartbeat
consumption, NMT reception, SDO through the canopen package); an adapter fills in what the
device or the controller does, by registering handlers.

Sending
    :meth:`Endpoint.send` takes a frame value of :mod:`protocols.frames`; a process frame
    (``protocols.ids.E2E_COB_IDS``) is stamped with the next E2E counter of its COB-ID (one
    :class:`~protocols.e2e_p11.E2ECounter` per stream; every stream has one producer, so the
    sending process owns it) and encoded. EMCY, NMT and heartbeat go out plain (CiA 301).

Receiving
    :meth:`Endpoint.handle` processes one ``can.Message``; :meth:`Endpoint.poll` receives and
    handles what arrives within a timeout. Nothing happens behind the caller's back: frames are
    handled only inside these calls, in arrival order, so a lockstep loop is deterministic. For
    real time, :meth:`Endpoint.start_receive_thread` runs ``poll`` in a thread of its own that
    survives every bad frame and every failing handler (unlike a python-can ``Notifier``, whose
    thread stops on the first exception); only a bus failure (hub gone) ends it, and
    :attr:`Endpoint.receive_error` tells why.

    Per message, in order:

    1. error, remote and 29-bit frames: counted ``UNSUPPORTED``;
    2. a raw handler (:meth:`Endpoint.on_raw`, e.g. SDO for canopen) takes the message as is;
    3. a process frame on a COB-ID nobody handles is counted ``ignored`` (not ours); otherwise
       its stream's :class:`~protocols.e2e_p11.E2EReceiver` (one per (producer, COB-ID): each
       COB-ID has exactly one producer in TIVA-CAN v1, :func:`producer_of`) applies PROTOCOL.md
       section 3: a repeat is ignored and counted, a drop (bad CRC or DataID, wrong length,
       sequence error, re-synchronisation) is counted by kind and reported to the drop
       handlers; an accepted frame is decoded (a bad field: ``DECODE``, reported as a drop too);
    4. a plain frame is decoded (an unknown COB-ID is ``UNKNOWN_COB_ID``, SDO traffic nobody
       serves is ``ignored``; a wrong DLC is ``LENGTH``, another bad field ``DECODE``);
       heartbeats feed the watches (:meth:`Endpoint.watch_heartbeat`; a boot-up message resets
       the E2E receivers of that producer's streams), NMT commands go to the NMT handlers of
       the addressed local nodes (:meth:`Endpoint.on_nmt`);
    5. the frame handlers of the COB-ID (:meth:`Endpoint.on`) get a :class:`Received`. A handler
       that raises is counted ``HANDLER`` and logged; the next frame is handled as usual.

Time
    The endpoint never reads a clock of its own: ``clock`` (a callable returning seconds) is
    given by the owner and stamps every :class:`Received` and every heartbeat. In lockstep it is
    the simulation clock (the adapter's current tick time); in real time a monotonic wall clock
    (the default, ``time.monotonic``). Heartbeat timeouts are checked on the same clock by
    :meth:`Endpoint.lost_heartbeats`.

SDO
    :attr:`Endpoint.network` is a ``canopen.Network`` on the same bus that is never
    ``connect``-ed (no Notifier thread): canopen objects send through it, and the endpoint feeds
    them the COB-IDs they should see (:meth:`Endpoint.forward_to_canopen`).
    :meth:`Endpoint.add_sdo_server` makes a ``canopen.LocalNode`` serving an object dictionary
    (its wall-clock heartbeat task is disabled: heartbeats are the owner's, on its clock).
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable
from typing import Final, TypeVar

import can
import canopen

from protocols.e2e_p11 import E2ECounter, E2EReceiver, RxStatus
from protocols.errors import DecodeError, UnknownCobIdError
from protocols.frames import Frame, Heartbeat, Nmt, NmtCommand, NmtState, decode
from protocols.ids import (
    COB_BIS_PROC1,
    COB_BIS_PROC2,
    COB_BIS_PROC3,
    COB_SIM_ACK,
    COB_SIM_CLOCK,
    E2E_COB_IDS,
    NODE_BIS_MONITOR,
    NODE_CONTROLLER,
    NODE_ID_MAX,
    NODE_ID_MIN,
    PUMP_NODE_IDS,
    RPDO1_BASE,
    TPDO1_BASE,
    TPDO2_BASE,
    is_sdo,
    sdo_rx_cob_id,
)

__all__ = [
    "SIM_CLOCK_PRODUCER",
    "BadFrame",
    "Endpoint",
    "FrameCounts",
    "Received",
    "producer_of",
]

logger = logging.getLogger(__name__)

#: producer id used for SIM_CLOCK, whose producer (the emulator's clock) has no node id
SIM_CLOCK_PRODUCER: Final = 0
_F = TypeVar("_F", bound=Frame)
#: how long one wait of the receive thread lasts, s (bounds the time ``stop`` takes)
_THREAD_POLL_S: Final = 0.01


def _producers() -> dict[int, int]:
    table = {
        COB_SIM_CLOCK: SIM_CLOCK_PRODUCER,
        COB_SIM_ACK: NODE_CONTROLLER,
        COB_BIS_PROC1: NODE_BIS_MONITOR,
        COB_BIS_PROC2: NODE_BIS_MONITOR,
        COB_BIS_PROC3: NODE_BIS_MONITOR,
    }
    for pump in PUMP_NODE_IDS:
        table[RPDO1_BASE + pump] = NODE_CONTROLLER
        table[TPDO1_BASE + pump] = pump
        table[TPDO2_BASE + pump] = pump
    assert set(table) == E2E_COB_IDS
    return table


_PRODUCER_OF: Final = _producers()


def producer_of(cob_id: int) -> int:
    """The node that produces the process frame ``cob_id`` (PROTOCOL.md section 2).

    SIM_CLOCK has no node id: :data:`SIM_CLOCK_PRODUCER` (0). Raises ``KeyError`` for a COB-ID
    that is not a process frame.
    """
    try:
        return _PRODUCER_OF[cob_id]
    except KeyError:
        raise KeyError(f"cob_id: 0x{cob_id:03X} is not a TIVA-CAN process frame") from None


class BadFrame(enum.Enum):
    """Why a received frame was not delivered (each kind is counted)."""

    CRC = "bad CRC or DataID (E2E)"
    SEQUENCE = "sequence error (E2E)"
    SYNCING = "dropped while re-synchronising (E2E)"
    LENGTH = "wrong DLC"
    DECODE = "bad field"
    UNKNOWN_COB_ID = "unknown COB-ID"
    UNSUPPORTED = "error, remote or 29-bit frame"
    HANDLER = "a handler raised"


_RX_BAD: Final = {
    RxStatus.CRC_ERROR: BadFrame.CRC,
    RxStatus.WRONG_SEQUENCE: BadFrame.SEQUENCE,
    RxStatus.SYNCING: BadFrame.SYNCING,
    RxStatus.LENGTH_ERROR: BadFrame.LENGTH,
}


@dataclasses.dataclass(frozen=True, slots=True)
class FrameCounts:
    """What an endpoint received since it was made (numbers of frames).

    ``received`` counts every message handled; ``delivered`` those given to handlers (or to a
    raw handler); ``ignored`` process frames nobody here consumes and SDO traffic for other
    nodes; ``repeated`` E2E repeats (ignored, not a drop); ``lost`` frames the E2E counters say
    never arrived; ``bad`` the drops by :class:`BadFrame` kind.
    """

    received: int = 0
    delivered: int = 0
    ignored: int = 0
    repeated: int = 0
    lost: int = 0
    bad: tuple[tuple[BadFrame, int], ...] = ()

    def bad_count(self, kind: BadFrame | None = None) -> int:
        """Frames dropped for ``kind`` (all kinds if None)."""
        return sum(n for k, n in self.bad if kind is None or k is kind)


@dataclasses.dataclass(frozen=True, slots=True)
class Received:
    """A frame delivered to a handler.

    Attributes
    ----------
    frame
        The decoded frame (its ``counter`` is the received E2E counter).
    t_s
        The endpoint's clock when it was handled, s (simulation time in lockstep).
    status
        The E2E verdict (OK or OK_SOME_LOST) for process frames, None for plain frames.
    message
        The python-can message as received.
    """

    frame: Frame
    t_s: float
    status: RxStatus | None
    message: can.Message


FrameHandler = Callable[[Received], None]
RawHandler = Callable[[can.Message], None]
#: called with the COB-ID, the kind of drop and the endpoint's time, s
DropHandler = Callable[[int, BadFrame, float], None]
#: called with the command and the endpoint's time, s
NmtHandler = Callable[[NmtCommand, float], None]


@dataclasses.dataclass
class _Watch:
    timeout_s: float
    last_s: float | None = None
    state: NmtState | None = None


class Endpoint:
    """One process's attachment to the bus (see the module docstring).

    Parameters
    ----------
    bus
        An open python-can bus (the endpoint does not shut it down).
    clock
        Current time in s: the simulation clock in lockstep, a monotonic clock in real time.
    name
        For the log.
    """

    def __init__(
        self,
        bus: can.BusABC,
        clock: Callable[[], float] = time.monotonic,
        name: str = "endpoint",
    ) -> None:
        self.bus = bus
        self.clock = clock
        self.name = name
        self._send_lock = threading.Lock()
        self.network = canopen.Network(bus)
        self.network.send_lock = self._send_lock  # one lock for our frames and canopen's
        self._counters: dict[int, E2ECounter] = {}
        self._receivers: dict[int, E2EReceiver] = {}
        self._handlers: dict[int, list[FrameHandler]] = {}
        self._raw: dict[int, list[RawHandler]] = {}
        self._drop_handlers: dict[int, list[DropHandler]] = {}
        self._nmt: dict[int, list[NmtHandler]] = {}
        self._watches: dict[int, _Watch] = {}
        self._bad: Counter[BadFrame] = Counter()
        self._n = Counter[str]()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.receive_error: BaseException | None = None

    # ------------------------------------------------------------------------------ sending

    def send(self, frame: _F) -> _F:
        """Send ``frame``; a process frame gets the next E2E counter of its COB-ID.

        Returns the frame as sent (with its counter). Raises ``can.CanError`` if the bus fails.
        """
        cob_id = frame.cob_id
        if cob_id in E2E_COB_IDS:
            frame = self._counters.setdefault(cob_id, E2ECounter()).stamp(frame)
        self.send_raw(cob_id, frame.encode())
        return frame

    def sending_together(self) -> contextlib.AbstractContextManager[None]:
        """A block whose frames (sent by this thread) may leave together when it ends, e.g. the
        frames of one tick: on a hub bus (:meth:`bridge.bus.HubBus.sending_together`) one
        system call instead of one per frame; on other buses each frame goes at once. Order
        and content are the same either way."""
        together = getattr(self.bus, "sending_together", None)
        return contextlib.nullcontext() if together is None else together()

    def send_raw(self, cob_id: int, data: bytes) -> None:
        """Send ``data`` on ``cob_id`` as it is (11-bit identifier, data frame)."""
        msg = can.Message(arbitration_id=cob_id, data=data, is_extended_id=False)
        with self._send_lock:
            self.bus.send(msg)

    def reset_counters(self, producer: int) -> None:
        """Restart the E2E counters of every stream ``producer`` sends (a CiA 301 reset of its
        communication: its next frame carries counter 1 again)."""
        for cob_id in list(self._counters):
            if producer_of(cob_id) == producer:
                del self._counters[cob_id]

    # ------------------------------------------------------------------------------ handlers

    def on(self, cob_id: int, handler: FrameHandler) -> None:
        """Deliver the frames received on ``cob_id`` to ``handler`` (after E2E and decoding)."""
        self._handlers.setdefault(cob_id, []).append(handler)
        if cob_id in E2E_COB_IDS:
            self._receivers.setdefault(cob_id, E2EReceiver(cob_id))

    def on_drop(self, cob_id: int, handler: DropHandler) -> None:
        """Tell ``handler`` about every frame on ``cob_id`` dropped by E2E or decoding."""
        self._drop_handlers.setdefault(cob_id, []).append(handler)

    def on_raw(self, cob_id: int, handler: RawHandler) -> None:
        """Give every message on ``cob_id`` to ``handler`` as it is (no E2E, no decoding)."""
        self._raw.setdefault(cob_id, []).append(handler)

    def on_nmt(self, node_id: int, handler: NmtHandler) -> None:
        """Give NMT commands addressed to local node ``node_id`` (or to all, 0) to ``handler``."""
        if not NODE_ID_MIN <= node_id <= NODE_ID_MAX:
            raise ValueError(f"node_id: {node_id!r} is out of range {NODE_ID_MIN}..{NODE_ID_MAX}")
        self._nmt.setdefault(node_id, []).append(handler)

    def forward_to_canopen(self, cob_id: int) -> None:
        """Feed the messages on ``cob_id`` to :attr:`network` (its canopen subscribers)."""
        self.on_raw(
            cob_id,
            lambda msg: self.network.notify(msg.arbitration_id, msg.data, msg.timestamp),
        )

    def add_sdo_server(
        self,
        node_id: int,
        od: canopen.ObjectDictionary,
        serving: Callable[[], bool] | None = None,
    ) -> canopen.LocalNode:
        """A ``canopen.LocalNode`` serving ``od`` over SDO (0x600 + id in, 0x580 + id out).

        NMT and heartbeat stay with the owner (on its clock): the node's canopen NMT service
        never sees a frame and its wall-clock heartbeat task is disabled (a write of 0x1017 is
        stored, the owner reads it). Register read and write callbacks on the returned node to
        tie objects to the device. While ``serving()`` is False (e.g. NMT Stopped, where CiA 301
        has no SDO) requests are not answered (counted ``ignored``).
        """
        node = canopen.LocalNode(node_id, od)
        # LocalNode registers its NMT service for 0x1017 writes, which would start a
        # python-can periodic task on the wall clock; heartbeats are sent by the owner.
        node._write_callbacks.remove(node.nmt.on_write)
        self.network.add_node(node)

        def request(msg: can.Message) -> None:
            if serving is not None and not serving():
                self._n["ignored"] += 1
                return
            node.sdo.on_request(msg.arbitration_id, msg.data, msg.timestamp)

        self.on_raw(sdo_rx_cob_id(node_id), request)
        return node

    # ------------------------------------------------------------------------------ heartbeat

    def watch_heartbeat(self, node_id: int, timeout_s: float) -> None:
        """Consume ``node_id``'s heartbeat: lost once ``timeout_s`` passes without one.

        The watch is armed by the first heartbeat (CiA 301); before it nothing is lost. Watching
        a watched node again changes its timeout and keeps what was seen.
        """
        if not timeout_s > 0.0:
            raise ValueError(f"timeout_s: must be > 0 s, got {timeout_s!r}")
        self._watches.setdefault(node_id, _Watch(float(timeout_s))).timeout_s = float(timeout_s)

    def heartbeat_state(self, node_id: int) -> NmtState | None:
        """The NMT state in ``node_id``'s latest heartbeat (None before the first)."""
        return self._watches[node_id].state

    def last_heartbeat_s(self, node_id: int) -> float | None:
        """The endpoint time of ``node_id``'s latest heartbeat, s (None before the first)."""
        return self._watches[node_id].last_s

    def lost_heartbeats(self, now_s: float | None = None) -> tuple[int, ...]:
        """The watched nodes whose heartbeat is overdue at ``now_s`` (default: the clock):
        ``now_s >= last heartbeat + timeout``."""
        now = self.clock() if now_s is None else now_s
        return tuple(
            node
            for node, w in sorted(self._watches.items())
            if w.last_s is not None and now >= w.last_s + w.timeout_s
        )

    # ------------------------------------------------------------------------------ receiving

    @property
    def counts(self) -> FrameCounts:
        """A snapshot of the receive counts."""
        n = self._n
        return FrameCounts(
            received=n["received"],
            delivered=n["delivered"],
            ignored=n["ignored"],
            repeated=n["repeated"],
            lost=sum(r.stats.lost for r in self._receivers.values()),
            bad=tuple((k, self._bad[k]) for k in BadFrame if self._bad[k]),
        )

    def receiver(self, cob_id: int) -> E2EReceiver:
        """The E2E receiver of stream ``cob_id`` (exists once a handler is registered)."""
        return self._receivers[cob_id]

    def handle(self, msg: can.Message) -> Received | None:
        """Process one received message (the steps of the module docstring).

        Returns what was delivered to the frame handlers, or None. Never raises for a bad frame
        or a failing handler: both are counted.
        """
        self._n["received"] += 1
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            self._bad[BadFrame.UNSUPPORTED] += 1
            return None
        cob_id = msg.arbitration_id
        now = self.clock()
        raw = self._raw.get(cob_id)
        if raw is not None:
            self._n["delivered"] += 1
            for handler in raw:
                self._call(handler, msg)
            return None
        data = bytes(msg.data)
        status: RxStatus | None = None
        if cob_id in E2E_COB_IDS:
            receiver = self._receivers.get(cob_id)
            if receiver is None:
                self._n["ignored"] += 1
                return None
            status = receiver.check(data)
            if status is RxStatus.REPEATED:
                self._n["repeated"] += 1
                return None
            if not status.accepted:
                self._drop(cob_id, _RX_BAD[status], now)
                return None
        try:
            frame = decode(cob_id, data)
        except UnknownCobIdError:
            if is_sdo(cob_id):
                self._n["ignored"] += 1
            else:
                self._bad[BadFrame.UNKNOWN_COB_ID] += 1
            return None
        except DecodeError as exc:
            kind = BadFrame.LENGTH if exc.field == "dlc" else BadFrame.DECODE
            logger.debug("%s: dropped: %s", self.name, exc)
            self._drop(cob_id, kind, now)
            return None
        received = Received(frame, now, status, msg)
        if isinstance(frame, Heartbeat):
            self._heartbeat(frame, now)
        elif isinstance(frame, Nmt):
            self._nmt_command(frame, now)
        frame_handlers = self._handlers.get(cob_id, ())
        if not frame_handlers and not isinstance(frame, Heartbeat | Nmt):
            self._n["ignored"] += 1
            return None
        self._n["delivered"] += 1
        for frame_handler in frame_handlers:
            self._call(frame_handler, received)
        return received

    def poll(self, timeout_s: float | None = 0.0) -> int:
        """Wait up to ``timeout_s`` (None: forever) for a message, then handle it and every
        message already queued. Returns the number handled.

        Raises ``can.CanError`` if the bus fails (e.g. the hub is gone).
        """
        msg = self.bus.recv(timeout_s)
        n = 0
        while msg is not None:
            self.handle(msg)
            n += 1
            msg = self.bus.recv(0.0)
        return n

    def start_receive_thread(self) -> None:
        """Handle messages in a thread until :meth:`stop_receive_thread` (real-time mode)."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._receive_loop, name=self.name, daemon=True)
        self._thread.start()

    def stop_receive_thread(self) -> None:
        """Stop and join the receive thread (idempotent)."""
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stop.set()
            thread.join()

    @property
    def receiving(self) -> bool:
        """True while the receive thread runs."""
        return self._thread is not None and self._thread.is_alive()

    # ------------------------------------------------------------------------------ internals

    def _receive_loop(self) -> None:
        while not self._stop.is_set():
            try:
                self.poll(_THREAD_POLL_S)
            except can.CanError as exc:
                self.receive_error = exc
                logger.error("%s: receiving stopped, the bus failed: %s", self.name, exc)
                return

    def _call(self, handler: Callable[..., None], *args: object) -> None:
        try:
            handler(*args)
        except Exception:
            self._bad[BadFrame.HANDLER] += 1
            logger.exception("%s: a handler failed (frame counted, receiving goes on)", self.name)

    def _drop(self, cob_id: int, kind: BadFrame, now: float) -> None:
        self._bad[kind] += 1
        for handler in self._drop_handlers.get(cob_id, ()):
            self._call(handler, cob_id, kind, now)

    def _heartbeat(self, frame: Heartbeat, now: float) -> None:
        if frame.state is NmtState.BOOTUP:
            for cob_id, receiver in self._receivers.items():
                if producer_of(cob_id) == frame.node_id:
                    receiver.reset()
        watch = self._watches.get(frame.node_id)
        if watch is not None:
            watch.last_s = now
            watch.state = frame.state

    def _nmt_command(self, frame: Nmt, now: float) -> None:
        targets: Iterable[int] = self._nmt if frame.node_id == 0 else (frame.node_id,)
        for node_id in list(targets):
            for handler in self._nmt.get(node_id, ()):
                self._call(handler, frame.command, now)
