"""The embedded CAN hub: a python-can-remote server on the loopback interface.

Where the kernel has no SocketCAN (no ``AF_CAN``, no ``vcan0``), processes of one session meet on
a hub instead: a ``can_remote.RemoteServer`` listening on 127.0.0.1 to which every process
connects with python-can's ``remote`` interface (``ws://127.0.0.1:PORT/``).

How frames flow. For each client connection the server opens its own backend bus with the
server's configuration; the hub configures that backend as python-can's ``virtual`` interface on
one channel private to the hub, which holds the client's bus arguments (``can_filters``,
``receive_own_messages``). A frame a client sends is forwarded by the thread that reads that
connection straight to every other client whose filters match (what the virtual bus's ``send``
did, without its queues and a thread hand-off per frame and receiver), encoded once for all of
them; frames read in one go leave in one write per receiver (:class:`BufferedSocket`). Bytes
a receiver's socket does not take at once are sent by that connection's own thread, so a slow
client never stalls the others. Consequences, checked by the tests:

- every client sees every other client's frames, in the order each sender sent them (also a
  client that connects while frames flow: until it is listed they wait in its backend queue);
- a client does **not** receive its own frames (``virtual``'s ``receive_own_messages=False``),
  unless it opens its bus with ``receive_own_messages=True``, which python-can-remote passes to
  its backend bus (so do ``can_filters``: they are applied inside the hub);
- timestamps of received frames are the hub's ``time.time()`` at forwarding (wall clock, as
  python-can's ``virtual`` interface stamps them): use them for logs, not for measuring
  intervals;
- the bytes on the wire are python-can-remote's (protocol ``can.binary+json.v1``, or
  ``can.json.v1`` for a client that offers only that).

Two ways to run it: :class:`Hub` in a thread of the calling process, and :class:`HubProcess`, a
child process ``python -m bridge.processes.hub --port P``. Both bind 127.0.0.1 only
(python-can-remote's own default is 0.0.0.0), wait until the hub accepts connections, stop
idempotently, and are context
managers. The child exits on SIGTERM or SIGINT (exit code 0) and by itself when its parent dies.
"""

from __future__ import annotations

import contextlib
import copy
import hmac
import ipaddress
import logging
import queue
import random
import socket
import struct
import subprocess
import sys
import threading
import time
import uuid
from collections import Counter
from collections.abc import Callable, Iterator
from typing import Any, Self
from urllib.parse import urlparse

import can
import can_remote
from can.interfaces import virtual
from can_remote.protocol import (
    BINARY_MESSAGE_TYPE,
    IS_BRS,
    IS_ERROR_FRAME,
    IS_ESI,
    IS_EXTENDED_ID,
    IS_FD,
    IS_REMOTE_FRAME,
)
from can_remote.server import ClientRequestHandler, RemoteServer
from can_remote.websocket import BINARY as _WS_BINARY
from can_remote.websocket import WebsocketClosed

from bridge.hub_auth import (
    HUB_PROOF_HEADER,
    NONCE_HEADER,
    PROOF_HEADER,
    create_secret,
    hub_proof,
    proof,
    remove_secret,
)
from protocols.errors import TivaHilError

logger = logging.getLogger(__name__)

#: the only address the hub listens on
HUB_HOST = "127.0.0.1"
#: port of the embedded default hub (python-can-remote's own default port)
DEFAULT_HUB_PORT: int = can_remote.DEFAULT_PORT
#: how long start() waits for the hub to accept connections, s
READY_TIMEOUT_S = 10.0
#: how long stop() waits for a child hub to exit after SIGTERM before killing it, s
STOP_TIMEOUT_S = 5.0

_LOOPBACK_NAMES = frozenset({"localhost"})


class HubStartError(TivaHilError, can.CanInitializationError):
    """The hub could not be started, or did not accept connections in time."""


class NonLoopbackHostError(TivaHilError, ValueError):
    """A host that is not on the loopback interface was given for bus traffic."""


def require_loopback(host: str, field: str = "host") -> str:
    """Return ``host`` if it is a loopback address, else raise :class:`NonLoopbackHostError`.

    Accepted: ``localhost`` and literal addresses in 127.0.0.0/8 or ``::1`` (with or without
    brackets). Host names are never resolved, so the check itself sends nothing.
    """
    bare = host.strip("[]")
    if bare.lower() in _LOOPBACK_NAMES:
        return host
    try:
        if ipaddress.ip_address(bare).is_loopback:
            return host
    except ValueError:
        pass
    raise NonLoopbackHostError(
        f"{field}: {host!r} is not a loopback address (allowed: 127.0.0.0/8, ::1, localhost); "
        "tiva-hil keeps its bus traffic on this machine"
    )


def hub_url(port: int, host: str = HUB_HOST) -> str:
    """The python-can ``remote`` channel of a hub: ``ws://host:port/``."""
    return f"ws://{host}:{port}/"


def bus_environment(url: str) -> dict[str, str]:
    """Environment variables that make python-can (and :func:`bridge.bus.open_bus`) in a child
    process connect to the hub at ``url``: ``CAN_INTERFACE=remote``, ``CAN_CHANNEL=url``.

    Merge them into ``os.environ`` for ``subprocess``; an explicit ``--interface`` or
    ``--channel`` of the child still wins.
    """
    require_loopback(urlparse(url).hostname or "", f"url (host of {url})")
    return {"CAN_INTERFACE": "remote", "CAN_CHANNEL": url}


def wait_until_accepting(
    port: int,
    host: str = HUB_HOST,
    timeout_s: float = READY_TIMEOUT_S,
    process: subprocess.Popen[Any] | None = None,
) -> None:
    """Block until ``host:port`` accepts a TCP connection.

    Raises
    ------
    HubStartError
        If nothing accepts within ``timeout_s`` (monotonic clock), or ``process`` exits first.
    """
    require_loopback(host)
    deadline = time.monotonic() + timeout_s
    last_error: OSError | None = None
    while True:
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return
        except OSError as exc:
            last_error = exc
        if process is not None and process.poll() is not None:
            raise HubStartError(
                f"hub process exited with code {process.returncode} before accepting "
                f"connections on {host}:{port}"
            )
        if time.monotonic() >= deadline:
            raise HubStartError(
                f"hub: no connection accepted on {host}:{port} within {timeout_s} s "
                f"(last error: {last_error})"
            )
        time.sleep(0.02)


def is_accepting(port: int, host: str = HUB_HOST) -> bool:
    """Whether something accepts TCP connections on ``host:port`` right now."""
    require_loopback(host)
    try:
        with socket.create_connection((host, port), timeout=0.5):
            return True
    except OSError:
        return False


#: most bytes one read of a hub connection takes from the kernel
_RECV_SIZE = 65536
#: how long closing a hub connection waits for its queued bytes to go out, s
_DRAIN_TIMEOUT_S = 1.0
#: longest wait of a connection's writer thread (bounds how long it takes to notice the end), s
_WRITER_POLL_S = 0.5

# per thread: the buffered sockets this thread has written to without sending yet, or None
_deferred = threading.local()


class BufferedSocket:
    """A hub connection's socket as python-can-remote's ``WebSocket`` uses it, with fewer
    system calls and wake-ups; the bytes on the wire are the same.

    python-can-remote reads a WebSocket frame in three exact ``recv_into`` calls and writes each
    frame with its own ``sendall``. Here:

    - a read takes what the kernel has (up to 64 KiB) into a buffer that serves the exact reads,
      so a burst of frames costs one system call; :meth:`has_data` says whether bytes wait in
      that buffer (``select`` on the socket would not see them);
    - a write inside :func:`sending_together` (of the writing thread) is queued and sent with
      the thread's other queued writes, one system call per connection, when the block ends;
    - with ``writer`` (the hub's side of a connection) writes never block the writing thread:
      what the kernel does not take at once is sent by :meth:`run_writer` in the connection's
      own thread, in order, so a slow client cannot stall the others (python-can's virtual
      bus, which the hub used before, queued without bound too).

    ``fileno``, ``shutdown`` and ``close`` keep the socket's meaning; other attributes are the
    socket's.
    """

    def __init__(self, sock: socket.socket, writer: bool = False) -> None:
        self._sock = sock
        self._writer = writer
        self._rx = b""
        self._rx_pos = 0
        self._unread: tuple[int, bytearray] | None = None
        self._tx = bytearray()
        self._sending = False  # the writer thread is sending bytes it took from _tx
        self._error: OSError | None = None
        self._cond = threading.Condition()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._sock, name)

    def fileno(self) -> int:
        return self._sock.fileno()

    # ---------------------------------------------------------------- reading (one thread)

    def has_data(self) -> bool:
        """Whether received bytes (or a frame put back by :meth:`unread_frame`) wait."""
        return self._rx_pos < len(self._rx) or self._unread is not None

    def read_frame(self, read_slowly: Callable[[], tuple[int, bytearray]]) -> tuple[int, bytearray]:
        """The next WebSocket frame as ``(opcode, unmasked payload)``, what python-can-remote's
        ``WebSocket.read_frame`` returns: cut from the buffer at once when it holds the whole
        frame (short frames, the only ones CAN traffic makes), else read by ``read_slowly``
        (python-can-remote's own ``read_frame``, whose exact reads block until they are
        served from this buffer and the socket)."""
        if self._unread is not None:
            unread, self._unread = self._unread, None
            return unread
        if self._rx_pos >= len(self._rx):  # one system call takes what the kernel has
            data = self._fill()
            if not data:
                raise WebsocketClosed(1006, "Socket closed unexpectedly")
            self._rx, self._rx_pos = data, 0
        frame = self.take_frame()
        return read_slowly() if frame is None else frame

    def take_frame(self) -> tuple[int, bytearray] | None:
        """The next frame if the buffer holds all of it and it is short (< 126 bytes, as
        CAN messages are), else None; never blocks and never reads the socket."""
        rx, pos = self._rx, self._rx_pos
        if len(rx) - pos < 2 or self._unread is not None:
            return None
        b1, b2 = rx[pos], rx[pos + 1]
        length = b2 & 0x7F
        start = pos + (6 if b2 & 0x80 else 2)
        end = start + length
        if length >= 126 or end > len(rx):
            return None
        self._rx_pos = end
        if b2 & 0x80:
            return b1 & 0xF, unmask(rx[start:end], rx[pos + 2 : start])
        return b1 & 0xF, bytearray(rx[start:end])

    def unread_frame(self, frame: tuple[int, bytearray]) -> None:
        """Put ``frame`` back: the next :meth:`read_frame` returns it."""
        self._unread = frame

    def _fill(self) -> bytes:
        """One ``recv`` of what the kernel has (it may block). What this thread queued
        (:func:`sending_together`) goes out first, as before a wait: a reader that blocks in
        the middle of its input must not hold back the frames it has forwarded."""
        if getattr(_deferred, "sockets", None) is not None:
            try:
                flush_deferred()
            except OSError as exc:  # that connection's own reader or writer sees it too
                logger.debug("hub: a queued send failed (%s)", exc)
        return self._sock.recv(_RECV_SIZE)

    def recv_into(self, buffer: Any, nbytes: int = 0) -> int:
        if self._rx_pos >= len(self._rx):
            data = self._fill()
            if not data:
                return 0
            self._rx, self._rx_pos = data, 0
        view = memoryview(buffer).cast("B")
        n = min(nbytes or len(view), len(self._rx) - self._rx_pos)
        view[:n] = self._rx[self._rx_pos : self._rx_pos + n]
        self._rx_pos += n
        return n

    # ---------------------------------------------------------------- writing

    def sendall(self, data: bytes | bytearray) -> None:
        with self._cond:
            if self._error is not None:
                raise OSError(self._error.errno, f"hub connection lost ({self._error})")
            self._tx += data
            pending = getattr(_deferred, "sockets", None)
            if pending is not None:
                pending[self] = None
                return
            self._flush_locked()

    def flush(self) -> None:
        """Send the queued bytes (with ``writer``: what the kernel takes now, the rest by the
        writer thread)."""
        with self._cond:
            if self._error is not None:
                raise OSError(self._error.errno, f"hub connection lost ({self._error})")
            self._flush_locked()

    def _flush_locked(self) -> None:
        if not self._tx:
            return
        if not self._writer:
            data = bytes(self._tx)
            self._tx.clear()
            self._sock.sendall(data)
            return
        if self._sending:
            return  # the writer thread takes these after what it is sending
        try:
            while self._tx:
                n = self._sock.send(self._tx, socket.MSG_DONTWAIT)
                del self._tx[:n]
        except BlockingIOError:
            self._cond.notify()
        except OSError as exc:
            self._fail(exc)

    def _fail(self, exc: OSError) -> None:
        self._error = exc
        self._tx.clear()
        self._cond.notify_all()

    def run_writer(self, running: Any) -> None:
        """Send what :meth:`sendall` could not, until ``running()`` is false or the connection
        fails (the hub's thread of the connection)."""
        while running():
            with self._cond:
                if not self._tx or self._error is not None:
                    self._cond.wait(_WRITER_POLL_S)
                    continue
                data = bytes(self._tx)
                self._tx.clear()
                self._sending = True
            try:
                self._sock.sendall(data)
            except OSError as exc:
                with self._cond:
                    self._fail(exc)
                logger.info("hub: client connection lost while forwarding (%s)", exc)
                return
            finally:
                with self._cond:
                    self._sending = False
                    self._cond.notify_all()

    def shutdown(self, how: int) -> None:
        with self._cond:
            with contextlib.suppress(OSError):
                self._flush_locked()
            if self._writer:
                self._cond.wait_for(
                    lambda: self._error is not None or not (self._tx or self._sending),
                    _DRAIN_TIMEOUT_S,
                )
        self._sock.shutdown(how)

    def close(self) -> None:
        self._sock.close()


@contextlib.contextmanager
def sending_together() -> Iterator[None]:
    """Within the block, this thread's writes to hub connections (:class:`BufferedSocket`) are
    queued; at its end each connection sends them with one system call. Nested blocks join
    the outermost. Raises what the sending raises (``OSError``)."""
    if getattr(_deferred, "sockets", None) is not None:
        yield
        return
    _deferred.sockets = {}
    try:
        yield
    finally:
        flush_deferred()


def flush_deferred() -> None:
    """Send what this thread queued (see :func:`sending_together`) and stop queueing."""
    pending = getattr(_deferred, "sockets", None)
    _deferred.sockets = None
    error: OSError | None = None
    for sock in pending or ():
        try:
            sock.flush()
        except OSError as exc:
            error = error or exc
    if error is not None:
        raise error


def buffer_websocket(websocket: Any, writer: bool = False) -> BufferedSocket:
    """Put a :class:`BufferedSocket` under a python-can-remote ``WebSocket`` (after its
    handshake): its reads come from the buffer, its wait for data looks there first, and what
    its thread queued in a :func:`sending_together` block goes out before it waits."""
    with contextlib.suppress(OSError):  # python-can-remote's client leaves Nagle on
        websocket.socket.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock = BufferedSocket(websocket.socket, writer)
    websocket.socket = sock
    wait = websocket.wait

    def buffered_wait(timeout: float | None = None) -> bool:
        if sock.has_data():
            return True
        if getattr(_deferred, "sockets", None) is not None:
            try:
                flush_deferred()
            except OSError as exc:  # that connection's own reader or writer sees it too
                logger.debug("hub: a queued send failed (%s)", exc)
        return bool(wait(timeout))

    websocket.wait = buffered_wait
    read_slowly = websocket.read_frame
    websocket.read_frame = lambda: sock.read_frame(read_slowly)
    if websocket.mask:
        websocket.send_frame = _masked_sender(websocket)
    return sock


def unmask(data: bytes | bytearray, key: bytes | bytearray) -> bytearray:
    """``data`` XOR the repeated 4-byte masking ``key`` (RFC 6455 section 5.3; the operation
    both masks and unmasks), in one integer XOR."""
    n = len(data)
    stream = (bytes(key) * (n // 4 + 1))[:n]
    return bytearray(
        (int.from_bytes(data, "big") ^ int.from_bytes(stream, "big")).to_bytes(n, "big")
    )


def _frame_header(opcode: int, length: int, masked: bool) -> bytearray:
    """The header of a final WebSocket frame (RFC 6455 section 5.2), without the masking key."""
    mask = 0x80 if masked else 0
    if length <= 125:
        return bytearray((0x80 | opcode, mask | length))
    if length <= 0xFFFF:
        return bytearray((0x80 | opcode, mask | 126)) + struct.pack(">H", length)
    return bytearray((0x80 | opcode, mask | 127)) + struct.pack(">Q", length)


def masked_frame(opcode: int, data: bytes | bytearray) -> bytearray:
    """A final client WebSocket frame (masked, RFC 6455 section 5.2): the bytes
    python-can-remote's client writes, with the masking key drawn as it draws it."""
    frame = _frame_header(opcode, len(data), masked=True)
    key = bytes([random.getrandbits(8) for _ in range(4)])
    frame += key
    if data:
        frame += unmask(data, key)
    return frame


#: python-can-remote's binary CAN message: type byte, then timestamp (s), identifier, DLC, flags
_BINARY_MSG = struct.Struct(">BdIBB")
#: bytes before the data of a binary CAN message
BINARY_HEADER_SIZE = _BINARY_MSG.size
_TIMESTAMP = struct.Struct(">d")


def binary_payload(msg: can.Message) -> bytearray:
    """``msg`` as python-can-remote's binary protocol carries it (``send_msg`` of
    ``can_remote.protocol``): the WebSocket payload."""
    flags = (
        (IS_EXTENDED_ID if msg.is_extended_id else 0)
        | (IS_REMOTE_FRAME if msg.is_remote_frame else 0)
        | (IS_ERROR_FRAME if msg.is_error_frame else 0)
        | (IS_FD if msg.is_fd else 0)
        | (IS_BRS if msg.bitrate_switch else 0)
        | (IS_ESI if msg.error_state_indicator else 0)
    )
    payload = bytearray(
        _BINARY_MSG.pack(BINARY_MESSAGE_TYPE, msg.timestamp, msg.arbitration_id, msg.dlc, flags)
    )
    payload += msg.data
    return payload


def is_binary_message(opcode: int, payload: bytearray) -> bool:
    """Whether a WebSocket frame is a binary CAN message of python-can-remote."""
    return (
        opcode == _WS_BINARY
        and len(payload) >= BINARY_HEADER_SIZE
        and payload[0] == BINARY_MESSAGE_TYPE
    )


def message_from_binary(payload: bytearray) -> can.Message:
    """The ``can.Message`` of a binary CAN message (as python-can-remote decodes it)."""
    _, timestamp, arbitration_id, dlc, flags = _BINARY_MSG.unpack_from(payload)
    return can.Message(
        timestamp=timestamp,
        arbitration_id=arbitration_id,
        dlc=dlc,
        is_extended_id=bool(flags & IS_EXTENDED_ID),
        is_remote_frame=bool(flags & IS_REMOTE_FRAME),
        is_error_frame=bool(flags & IS_ERROR_FRAME),
        is_fd=bool(flags & IS_FD),
        bitrate_switch=bool(flags & IS_BRS),
        error_state_indicator=bool(flags & IS_ESI),
        data=payload[BINARY_HEADER_SIZE:],
    )


def _masked_sender(websocket: Any) -> Any:
    """``websocket.send_frame`` for a client (:func:`masked_frame`: the payload masked in one
    integer XOR instead of python-can-remote's loop over the bytes, the costliest step of
    sending a frame). Same bytes on the wire."""

    def send_frame(opcode: int, data: bytes | bytearray = b"") -> None:
        frame = masked_frame(opcode, data)
        with websocket._send_lock:
            if not websocket.closed:
                websocket.socket.sendall(frame)

    return send_frame


def server_frame(payload: bytes | bytearray) -> bytes:
    """A final binary WebSocket frame from the hub (unmasked, RFC 6455 section 5.2)."""
    return bytes(_frame_header(_WS_BINARY, len(payload), masked=False) + payload)


def _channel_queues(bus: Any) -> list[Any]:
    """The queues of every backend bus on ``bus``'s virtual channel, but ``bus``'s own."""
    with virtual.channels_lock:
        return [q for q in virtual.channels.get(bus.channel_id, ()) if q is not bus.queue]


class _ClientList(list[Any]):
    """``RemoteServer.clients``, which forwards the frames (module docstring) and makes a
    vanished client end cleanly.

    Each listed connection gets a :class:`BufferedSocket` under its WebSocket, its backend
    bus's ``send`` becomes the forwarding to the other clients, and its send thread (which
    python-can-remote ran to move frames from the backend bus to the client) sends what the
    client's socket did not take at once.

    python-can-remote forwards frames to a client in a per-client send thread, which shuts the
    client's backend bus down when it ends. When the client vanished without the close
    handshake (a killed process), forwarding raises ``BrokenPipeError`` and kills that thread
    with a traceback, leaving the backend bus on the virtual channel to queue every later frame
    forever. Here a failed forward ends the connection's loops instead, and a departing
    client's backend bus is shut down in any case.
    """

    def __init__(self) -> None:
        super().__init__()
        #: held while frames are forwarded and while the list changes
        self.lock = threading.Lock()

    def append(self, protocol: Any) -> None:
        # called by the request handler (the connection's reading thread) before protocol.run()
        # starts the send thread
        send_to_client = protocol.send_msg

        def send_msg(msg: can.Message) -> None:
            try:
                send_to_client(msg)
            except OSError as exc:
                logger.info("hub: client connection lost while forwarding (%s)", exc)
                protocol.running = False

        protocol.send_msg = send_msg
        sock = buffer_websocket(protocol._ws, writer=True)
        reader = threading.current_thread()
        backend = protocol.bus
        clients = self

        def fan_out(msg: can.Message, timeout: float | None = None) -> None:
            """What the backend bus's send did (python-can's virtual interface), without its
            queues and per-frame thread hand-offs (for a frame that came as a ``can.Message``:
            a JSON client's, a periodic task's)."""
            stamped = copy.copy(msg)
            stamped.timestamp = time.time()
            forward([binary_payload(stamped)])

        def forward(payloads: list[bytearray]) -> None:
            """Every other client (and the sender if it asked for its own frames) gets the
            frames ``payloads`` (python-can-remote's binary CAN messages, stamped with the hub's
            time.time()) that its filters pass, in order: one write per client for the lot.
            A ``can.Message`` is made only for a client that needs one (filters, JSON)."""
            if threading.current_thread() is reader and getattr(_deferred, "sockets", None) is None:
                _deferred.sockets = {}  # sent by the reader before it waits for more input
            wire = b"".join(map(server_frame, payloads))
            messages: list[can.Message] | None = None
            with clients.lock:
                for other in clients:
                    if other is protocol and not backend.receive_own_messages:
                        continue
                    data = wire
                    if other.bus._filters is not None or not other._use_binary:
                        messages = messages or [message_from_binary(p) for p in payloads]
                        passed = [
                            (m, p)
                            for m, p in zip(messages, payloads, strict=True)
                            if other.bus._matches_filters(m)
                        ]
                        if not other._use_binary:
                            for m, _ in passed:
                                other.send_msg(m)  # a can.json.v1 client
                            continue
                        data = b"".join(server_frame(p) for _, p in passed)
                    try:
                        if data and not other._ws.closed:
                            other._ws.socket.sendall(data)
                    except OSError as exc:
                        logger.info("hub: client connection lost while forwarding (%s)", exc)
                        other.running = False
                # a client that connects now: its backend bus is on the channel, but the
                # client is not in the list yet (see below)
                others = _channel_queues(backend)
                if len(others) >= len(clients):
                    listed = clients.queues()
                    for q in others:
                        if q not in listed:
                            for p in payloads:
                                q.put(message_from_binary(p))

        read_message = protocol.recv
        websocket = protocol._ws

        def recv(timeout: float | None = None) -> Any:
            """python-can-remote's ``recv`` for the connection's reading loop, but binary CAN
            messages are forwarded as they came (restamped; no ``can.Message`` on the way),
            every one the read brought at once, and None returned for them, as for a frame that
            is not an event."""
            if not websocket.wait(timeout):
                return None
            frame: tuple[int, bytearray] | None = websocket.read_frame()
            payloads = []
            stamp = _TIMESTAMP.pack(time.time())
            while frame is not None and is_binary_message(*frame):
                payload = frame[1]
                payload[1:9] = stamp
                payloads.append(payload)
                frame = sock.take_frame()
            if payloads:
                forward(payloads)
            if frame is None:
                return None
            sock.unread_frame(frame)
            return read_message(0.0)

        protocol.recv = recv
        backend.send = fan_out
        with self.lock:
            # frames sent to this client between its backend bus's creation and now waited in
            # that bus's queue, as before; from now on frames come straight from fan_out
            while True:
                try:
                    early = backend.queue.get_nowait()
                except queue.Empty:
                    break
                if backend._matches_filters(early):
                    send_msg(early)
            super().append(protocol)
        # the connection's send thread sends what the kernel did not take at once (its backend
        # bus receives nothing now: frames go straight to the clients)
        protocol._send_thread = threading.Thread(
            target=self._write, args=(protocol, sock), daemon=True
        )

    @staticmethod
    def _write(protocol: Any, sock: BufferedSocket) -> None:
        try:
            sock.run_writer(lambda: protocol.running)
        finally:
            protocol.running = False
            protocol.bus.shutdown()

    def queues(self) -> list[Any]:
        """The backend buses' queues of the clients in the list (call with :attr:`lock`)."""
        return [p.bus.queue for p in self]

    def remove(self, protocol: Any) -> None:
        # the departing connection's reader: send what it forwarded last
        with contextlib.suppress(OSError):
            flush_deferred()
        with self.lock:
            super().remove(protocol)
        protocol.bus.shutdown()  # idempotent in python-can


class _HubRequestHandler(ClientRequestHandler):  # type: ignore[misc]
    """python-can-remote's connection handler, serving the bus and nothing else: a request that
    is not a WebSocket handshake gets 404 (no files are served), a handshake is refused (403)
    with a browser's ``Origin``, without a valid proof of the hub's secret, or with a nonce
    seen before (:mod:`bridge.hub_auth`); each refusal is logged and counted."""

    server: _HubServer
    #: the hub's proof for the 101 response being made (:func:`bridge.hub_auth.hub_proof`)
    _hub_proof: str | None = None

    def do_GET(self) -> None:
        if self.headers.get("Upgrade", "").lower() != "websocket":
            self._refuse(404, "not a WebSocket handshake", "the hub serves no files")
            return
        if self.headers.get("Origin") is not None:
            self._refuse(403, "a browser origin", repr(self.headers["Origin"]))
            return
        nonce = self.headers.get(NONCE_HEADER, "")
        given = self.headers.get(PROOF_HEADER, "")
        if not nonce or not hmac.compare_digest(given, proof(self.server.secret, nonce)):
            self._refuse(403, "no valid proof", "of the hub's secret")
            return
        with self.server.auth_lock:
            replayed = nonce in self.server.nonces
            self.server.nonces.add(nonce)
        if replayed:
            self._refuse(403, "a replayed handshake", "its nonce was seen before")
            return
        self._hub_proof = hub_proof(self.server.secret, nonce)  # sent with the 101 response
        self.start_websocket()

    def end_headers(self) -> None:
        proof_of_hub = self._hub_proof
        if proof_of_hub is not None:
            self._hub_proof = None
            self.send_header(HUB_PROOF_HEADER, proof_of_hub)
        super().end_headers()

    def do_HEAD(self) -> None:
        self._refuse(404, "not a WebSocket handshake", "the hub serves no files")

    def _refuse(self, code: int, why: str, detail: str) -> None:
        with self.server.auth_lock:
            self.server.refused[why] += 1
        logger.warning(
            "hub: refused %s %s from %s: %s (%s)",
            self.command,
            self.path[:80],
            self.client_address[0],
            why,
            detail,
        )
        self.close_connection = True
        self.send_error(code)


class _HubServer(RemoteServer):  # type: ignore[misc]
    """A RemoteServer whose connections can be closed, and whose threads are joined on close;
    its handler admits only clients that know its secret."""

    # non-daemon handler threads are tracked by socketserver and joined by server_close()
    daemon_threads = False

    def __init__(self, host: str, port: int, **config: Any) -> None:
        self._connections: set[socket.socket] = set()
        self._connections_lock = threading.Lock()
        super().__init__(host, port, **config)
        self.RequestHandlerClass = _HubRequestHandler
        self.clients = _ClientList()
        self.secret = create_secret(self.server_port)
        self.auth_lock = threading.Lock()
        self.nonces: set[str] = set()
        #: refused requests by reason
        self.refused: Counter[str] = Counter()

    def process_request_thread(self, request: socket.socket, client_address: Any) -> None:
        with self._connections_lock:
            self._connections.add(request)
        try:
            super().process_request_thread(request, client_address)
        finally:
            with self._connections_lock:
                self._connections.discard(request)

    def handle_error(self, request: Any, client_address: Any) -> None:
        """A client that goes away (killed, its connection reset) is an expected end: one log
        line, not socketserver's traceback on stderr; anything else keeps the traceback."""
        error = sys.exc_info()[1]
        if isinstance(error, OSError | WebsocketClosed):
            logger.info("hub: client %s:%s gone: %s", *client_address[:2], error)
            return
        super().handle_error(request, client_address)

    @property
    def connection_count(self) -> int:
        with self._connections_lock:
            return len(self._connections)

    def close_connections(self) -> None:
        """Shut every client connection down, which ends its handler threads."""
        with self._connections_lock:
            connections = list(self._connections)
        for connection in connections:
            with contextlib.suppress(OSError):
                connection.shutdown(socket.SHUT_RDWR)


class Startable:
    """Started and stopped by a ``with`` block (:class:`Hub`, the hub process)."""

    def start(self) -> Self:
        raise NotImplementedError

    def stop(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


class Hub(Startable):
    """The hub in a thread of this process.

    Parameters
    ----------
    port
        TCP port on 127.0.0.1; 0 picks a free one (read :attr:`port` after :meth:`start`).
    host
        Listening address; must be a loopback address.
    ready_timeout_s
        How long :meth:`start` waits for the hub to accept connections, s.

    Examples
    --------
    >>> with Hub() as hub:  # doctest: +SKIP
    ...     bus = can.Bus(interface="remote", channel=hub.url)
    """

    def __init__(
        self, port: int = 0, host: str = HUB_HOST, ready_timeout_s: float = READY_TIMEOUT_S
    ) -> None:
        if not 0 <= port <= 65535:
            raise ValueError(f"port: {port} is outside 0..65535")
        self._host = require_loopback(host)
        self._requested_port = port
        self._ready_timeout_s = ready_timeout_s
        self._server: _HubServer | None = None
        self._thread: threading.Thread | None = None
        #: refused requests by reason, once stopped
        self.refused: dict[str, int] = {}
        #: the hub's private virtual channel (the backend of every client connection)
        self.backend_channel = f"tiva-hil-hub-{uuid.uuid4().hex}"

    @property
    def port(self) -> int:
        """The port the hub listens on (after :meth:`start`)."""
        if self._server is None:
            raise RuntimeError("hub: not started")
        return int(self._server.server_port)

    @property
    def url(self) -> str:
        """The ``remote`` channel to connect to: ``ws://127.0.0.1:PORT/``."""
        return hub_url(self.port, self._host)

    @property
    def running(self) -> bool:
        return self._server is not None

    @property
    def connected_clients(self) -> int:
        """Number of open connections (registered before a client's handshake completes; a
        connection is counted until its handler has shut its backend bus down)."""
        return 0 if self._server is None else self._server.connection_count

    def start(self) -> Self:
        """Listen, serve in a thread, and return once the hub accepts connections."""
        if self._server is not None:
            return self
        try:
            server = _HubServer(
                self._host, self._requested_port, interface="virtual", channel=self.backend_channel
            )
        except OSError as exc:
            raise HubStartError(
                f"hub: cannot listen on {self._host}:{self._requested_port}: {exc}"
            ) from exc
        self._server = server
        self._thread = threading.Thread(
            target=server.serve_forever,
            kwargs={"poll_interval": 0.1},
            name=f"tiva-hil-hub-{server.server_port}",
            daemon=True,
        )
        self._thread.start()
        try:
            wait_until_accepting(self.port, self._host, self._ready_timeout_s)
        except HubStartError:
            self.stop()
            raise
        # the readiness probe was a connection too: let its handler end, so that
        # connected_clients counts only real clients from now on
        deadline = time.monotonic() + self._ready_timeout_s
        while server.connection_count and time.monotonic() < deadline:
            time.sleep(0.002)
        logger.info("hub: serving %s (backend virtual channel %s)", self.url, self.backend_channel)
        return self

    def stop(self) -> None:
        """Stop serving, disconnect every client and join every hub thread. Idempotent."""
        server, thread = self._server, self._thread
        if server is None:
            return
        self._server = self._thread = None
        server.shutdown()  # returns once serve_forever() has left its loop
        server.close_connections()
        server.server_close()  # joins the handler threads
        if thread is not None:
            thread.join()
        remove_secret(server.server_port)
        self.refused = dict(server.refused)
        logger.info("hub: stopped (port %d; refused: %s)", server.server_port, self.refused or 0)
