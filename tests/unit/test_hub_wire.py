"""The hub's fast wire path (bridge.hub, bridge.bus since 8d2135c) against python-can-remote
0.3.0 itself as the independent peer: the same bytes as its encoder, the same frames as its
WebSocket reader, the same messages as its decoder, and the hub's behaviour towards its own
clients (binary and can.json.v1), raw WebSocket control frames, order and timestamps."""

from __future__ import annotations

import itertools
import random
import socket
import struct
import threading
import time
from collections.abc import Iterator
from typing import Any

import can
import pytest
from can_remote.client import RemoteClientProtocol
from can_remote.protocol import RemoteProtocolBase
from can_remote.websocket import BINARY, CLOSE, PING, PONG, TEXT, WebSocket, WebsocketClosed
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import bridge.hub as hub_module
from bridge.bus import HubBus, open_bus
from bridge.hub import (
    BufferedSocket,
    Hub,
    binary_payload,
    is_binary_message,
    masked_frame,
    message_from_binary,
    server_frame,
)
from bridge.hub_auth import client_headers

BINARY_PROTOCOL = "can.binary+json.v1"
JSON_PROTOCOL = "can.json.v1"
#: generous bound on every wait for a frame that must come (never reached when all is well), s
WAIT_S = 5.0
#: bound on the wait for a frame that must come before the sender writes again: a hub on the
#: loopback forwards in well under a millisecond; the writer threads' safety-net poll is 0.5 s
PROMPT_S = 1.0
#: CAN FD data lengths (ISO 11898-1)
FD_LENGTHS = (*range(9), 12, 16, 20, 24, 32, 48, 64)


# --------------------------------------------------------------------------- helpers


class Capture:
    """A socket that keeps everything written to it."""

    def __init__(self) -> None:
        self.data = bytearray()

    def sendall(self, data: bytes | bytearray) -> None:
        self.data += data


class Source:
    """A socket that serves fixed bytes to python-can-remote's exact reads (recv_into)."""

    def __init__(self, data: bytes | bytearray) -> None:
        self.data = bytes(data)
        self.pos = 0

    def recv_into(self, buffer: Any, nbytes: int = 0) -> int:
        view = memoryview(buffer).cast("B")
        n = min(nbytes or len(view), len(self.data) - self.pos)
        view[:n] = self.data[self.pos : self.pos + n]
        self.pos += n
        return n


class Kernel:
    """Stands in for the socket under a :class:`BufferedSocket`: each ``recv`` returns the next
    of the given chunks (at most ``n`` bytes of it), as the kernel returns what has arrived."""

    def __init__(self, chunks: list[bytes]) -> None:
        self.chunks = [c for c in chunks if c]
        self.calls = 0

    def recv(self, n: int) -> bytes:
        self.calls += 1
        if not self.chunks:
            return b""
        chunk = self.chunks.pop(0)
        if len(chunk) > n:
            self.chunks.insert(0, chunk[n:])
            chunk = chunk[:n]
        return chunk


def theirs_read_frames(stream: bytes, count: int) -> list[tuple[int, bytearray]]:
    """``count`` frames as python-can-remote's own ``WebSocket.read_frame`` reads ``stream``."""
    websocket = WebSocket(None, BINARY_PROTOCOL, sock=Source(stream))  # type: ignore[arg-type]
    return [websocket.read_frame() for _ in range(count)]


class ObservedSocket:
    """A socket whose ``recv`` calls are counted and signalled (for a sender that must wait
    until the reader has taken what came so far, to split a frame across two reads for sure)."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.recvs = 0
        self.received = threading.Event()

    def recv(self, n: int) -> bytes:
        data = self.sock.recv(n)
        self.recvs += 1
        self.received.set()
        return data

    def __getattr__(self, name: str) -> Any:
        return getattr(self.sock, name)


class PairReader:
    """A socketpair whose reading end is a :class:`BufferedSocket` under python-can-remote's
    ``WebSocket`` (the hub's arrangement); counts the fallback exact reads."""

    def __init__(self) -> None:
        self.writer, reader = socket.socketpair()
        self.observed = ObservedSocket(reader)
        self.buffered = BufferedSocket(self.observed)  # type: ignore[arg-type]
        self.websocket = WebSocket(None, BINARY_PROTOCOL, sock=self.buffered)  # type: ignore[arg-type]
        self.exact_reads = 0
        read_exactly = self.websocket._read_exactly

        def counted(n: int) -> bytearray:
            self.exact_reads += 1
            result: bytearray = read_exactly(n)
            return result

        self.websocket._read_exactly = counted  # type: ignore[method-assign]
        self._threads: list[threading.Thread] = []

    def read_frame(self) -> tuple[int, bytearray]:
        return self.buffered.read_frame(self.websocket.read_frame)

    def feed(self, *chunks: bytes) -> None:
        """Send ``chunks`` from a thread, each but the first only once the reader has taken
        what came before it with a ``recv`` of its own."""

        def run() -> None:
            for index, chunk in enumerate(chunks):
                if index:
                    assert self.observed.received.wait(WAIT_S), "the reader never read"
                self.observed.received.clear()
                self.writer.sendall(chunk)

        thread = threading.Thread(target=run, daemon=True)
        thread.start()
        self._threads.append(thread)

    def close(self) -> None:
        for thread in self._threads:
            thread.join(WAIT_S)
        self.writer.close()
        self.observed.sock.close()


@pytest.fixture
def pair() -> Iterator[PairReader]:
    reader = PairReader()
    yield reader
    reader.close()


def raw_frame(opcode: int, payload: bytes, masked: bool) -> bytes:
    """A final WebSocket frame as python-can-remote's own ``send_frame`` writes it."""
    capture = Capture()
    websocket = WebSocket(None, BINARY_PROTOCOL, sock=capture)  # type: ignore[arg-type]
    websocket.mask = masked
    websocket.send_frame(opcode, payload)
    return bytes(capture.data)


def same_message(ours: can.Message, theirs: can.Message) -> None:
    """Field by field, the timestamp exactly."""
    fields = (
        "timestamp",
        "arbitration_id",
        "is_extended_id",
        "is_remote_frame",
        "is_error_frame",
        "is_fd",
        "bitrate_switch",
        "error_state_indicator",
        "dlc",
        "data",
        "channel",
        "is_rx",
    )
    for name in fields:
        assert getattr(ours, name) == getattr(theirs, name), name
    assert type(ours.data) is type(theirs.data)


@st.composite
def messages(draw: st.DrawFn) -> can.Message:
    """CAN messages as python-can makes them: 11- or 29-bit identifiers, classic data frames of
    0..8 bytes, remote frames with DLC 0..8, error frames, CAN FD frames up to 64 bytes."""
    extended = draw(st.booleans())
    arbitration_id = draw(st.integers(0, (1 << 29) - 1 if extended else (1 << 11) - 1))
    timestamp = draw(st.floats(allow_nan=False, allow_infinity=False))
    error = draw(st.booleans())
    kind = draw(st.sampled_from(("data", "remote", "fd")))
    common: dict[str, Any] = {
        "timestamp": timestamp,
        "arbitration_id": arbitration_id,
        "is_extended_id": extended,
        "is_error_frame": error,
    }
    if kind == "remote":
        return can.Message(is_remote_frame=True, dlc=draw(st.integers(0, 8)), **common)
    if kind == "fd":
        length = draw(st.sampled_from(FD_LENGTHS))
        return can.Message(
            is_fd=True,
            bitrate_switch=draw(st.booleans()),
            error_state_indicator=draw(st.booleans()),
            data=draw(st.binary(min_size=length, max_size=length)),
            **common,
        )
    return can.Message(data=draw(st.binary(max_size=8)), **common)


# --------------------------------------------------------------------------- 1. bytes


@settings(max_examples=300, deadline=None)
@given(messages())
def test_binary_payload_and_server_frame_are_python_can_remotes_bytes(msg: can.Message) -> None:
    sent: list[bytearray] = []
    payload_side = WebSocket(None, BINARY_PROTOCOL, sock=Capture())  # type: ignore[arg-type]
    payload_side.send = sent.append  # type: ignore[method-assign]
    RemoteProtocolBase(payload_side).send_msg(msg)
    assert binary_payload(msg) == sent[0]

    capture = Capture()
    frame_side = WebSocket(None, BINARY_PROTOCOL, sock=capture)  # type: ignore[arg-type]
    assert not frame_side.mask  # the server's side
    RemoteProtocolBase(frame_side).send_msg(msg)
    assert server_frame(binary_payload(msg)) == capture.data


@pytest.mark.parametrize("length", [0, 1, 15, 79, 125, 126, 65535, 65536, 70000])
def test_server_frame_at_every_length_class(length: int) -> None:
    """7-, 16- and 64-bit payload lengths (RFC 6455 section 5.2), as python-can-remote frames."""
    payload = bytes((5 * i + 1) % 256 for i in range(length))
    assert server_frame(payload) == raw_frame(BINARY, payload, masked=False)


@settings(max_examples=200, deadline=None)
@given(
    opcode=st.sampled_from((TEXT, BINARY, PING, PONG, CLOSE)),
    payload=st.one_of(st.binary(max_size=125), st.binary(min_size=126, max_size=400)),
    seed=st.integers(0, 2**32 - 1),
)
def test_masked_frame_reads_back_with_python_can_remotes_reader(
    opcode: int, payload: bytes, seed: int
) -> None:
    random.seed(seed)
    frame = masked_frame(opcode, payload)
    assert frame[1] & 0x80, "a client frame is masked"
    assert theirs_read_frames(frame, 1) == [(opcode, bytearray(payload))]
    # and with the same masking key, python-can-remote's own client writes the same bytes
    random.seed(seed)
    assert frame == raw_frame(opcode, payload, masked=True)


@pytest.mark.parametrize("length", [126, 65535, 65536, 70000])
def test_long_masked_frame_reads_back(length: int) -> None:
    """16- and 64-bit payload lengths of a client frame."""
    payload = bytes((11 * i + 5) % 256 for i in range(length))
    random.seed(length)
    frame = masked_frame(BINARY, payload)
    assert theirs_read_frames(frame, 1) == [(BINARY, bytearray(payload))]
    random.seed(length)
    assert frame == raw_frame(BINARY, payload, masked=True)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(messages())
def test_message_from_binary_is_what_python_can_remote_decodes(msg: can.Message) -> None:
    hub_end, client_end = socket.socketpair()
    try:
        hub_end.sendall(server_frame(binary_payload(msg)))
        theirs = RemoteProtocolBase(WebSocket(None, BINARY_PROTOCOL, sock=client_end)).recv(WAIT_S)
        assert isinstance(theirs, can.Message)
        ours = message_from_binary(bytearray(binary_payload(msg)))
        same_message(ours, theirs)
        assert ours.equals(msg, timestamp_delta=0.0)
        assert ours.timestamp == msg.timestamp
    finally:
        hub_end.close()
        client_end.close()


@pytest.mark.parametrize(
    ("opcode", "payload", "binary"),
    [
        (BINARY, bytes([1]) + bytes(14), True),  # the shortest binary CAN message
        (BINARY, bytes([1]) + bytes(13), False),  # one byte short of the header
        (BINARY, bytes([2]) + bytes(20), False),  # another message type
        (TEXT, bytes([1]) + bytes(20), False),
        (PING, bytes([1]) + bytes(20), False),
    ],
)
def test_is_binary_message(opcode: int, payload: bytes, binary: bool) -> None:
    assert is_binary_message(opcode, bytearray(payload)) is binary


# --------------------------------------------------------------------------- 2. framing


def frames_of(*specs: tuple[int, bytes, bool]) -> tuple[bytes, list[tuple[int, bytearray]]]:
    """The stream of frames ``(opcode, payload, masked)`` and python-can-remote's reading."""
    stream = b"".join(raw_frame(opcode, payload, masked) for opcode, payload, masked in specs)
    return stream, theirs_read_frames(stream, len(specs))


@pytest.mark.parametrize("masked", [True, False], ids=["masked", "unmasked"])
@pytest.mark.parametrize("length", [0, 1, 15, 79, 125])
def test_short_frame_is_cut_from_the_buffer(pair: PairReader, masked: bool, length: int) -> None:
    stream, theirs = frames_of((BINARY, bytes(range(length)), masked))
    pair.feed(stream)
    frame = pair.read_frame()
    assert frame == theirs[0]
    assert isinstance(frame[1], bytearray)  # the hub restamps the payload in place
    assert pair.exact_reads == 0, "a whole short frame in the buffer takes the fast path"


def test_several_frames_in_one_send(pair: PairReader) -> None:
    stream, theirs = frames_of(
        (BINARY, binary_payload(can.Message(arbitration_id=1, data=b"\1")), True),
        (PING, b"are you there", True),
        (TEXT, b'{"type": "message"}', False),
        (BINARY, bytes(126), True),  # 16-bit length amid short frames
        (BINARY, b"", False),
        (PONG, b"", True),
        (BINARY, bytes(range(125)), True),
    )
    pair.feed(stream)
    assert [pair.read_frame() for _ in theirs] == theirs
    assert pair.observed.recvs == 1, "one system call took the whole burst"


@pytest.mark.parametrize("masked", [True, False], ids=["masked", "unmasked"])
@pytest.mark.parametrize("cut", [1, 2, 3, 5, 6, 9, -1])
def test_frame_split_across_two_sends(pair: PairReader, masked: bool, cut: int) -> None:
    """Cut in the header, in the masking key, in the payload and before its last byte: the
    fast path must fall back to exact reads, which wait for the second send."""
    first, theirs_first = frames_of((BINARY, b"whole", masked))
    split, theirs_split = frames_of((BINARY, bytes(range(40, 60)), masked))
    after, theirs_after = frames_of((TEXT, b"after", masked))
    pair.feed(first + split[:cut], split[cut:] + after)
    assert pair.read_frame() == theirs_first[0]
    assert pair.exact_reads == 0
    assert pair.read_frame() == theirs_split[0]
    assert pair.exact_reads > 0, "the split frame was read by exact reads"
    assert pair.observed.recvs == 2
    assert pair.read_frame() == theirs_after[0]


@pytest.mark.parametrize("masked", [True, False], ids=["masked", "unmasked"])
@pytest.mark.parametrize("length", [126, 65535, 65536, 70000])
def test_long_frames_with_16_and_64_bit_lengths(
    pair: PairReader, masked: bool, length: int
) -> None:
    payload = bytes((3 * i + 7) % 256 for i in range(length))
    stream, theirs = frames_of((BINARY, payload, masked), (BINARY, b"next", masked))
    pair.feed(stream)
    assert pair.read_frame() == theirs[0] == (BINARY, bytearray(payload))
    assert pair.read_frame() == theirs[1]


def test_unread_frame_is_the_next_read(pair: PairReader) -> None:
    stream, theirs = frames_of((BINARY, b"first", True), (TEXT, b"second", True))
    pair.feed(stream)
    first = pair.read_frame()
    assert pair.buffered.has_data()  # the bytes of "second" wait in the buffer
    pair.buffered.unread_frame(first)
    assert pair.buffered.has_data()
    assert pair.read_frame() is first
    assert pair.read_frame() == theirs[1]
    # python-can-remote's reader on the same WebSocket (as bridge.bus does it) sees a put-back
    # frame too, once its read_frame is the buffered one
    pair.buffered.unread_frame((TEXT, bytearray(b"put back")))
    pair.websocket.read_frame = pair.read_frame  # type: ignore[method-assign]
    assert pair.websocket.read() == "put back"


@settings(max_examples=150, deadline=None)
@given(
    specs=st.lists(
        st.tuples(
            st.sampled_from((BINARY, TEXT, PING, PONG)),
            st.one_of(st.binary(max_size=140), st.just(bytes(300))),
            st.booleans(),
        ),
        min_size=1,
        max_size=8,
    ),
    cuts=st.lists(st.integers(0, 3000), max_size=6),
)
def test_any_stream_cut_anywhere_reads_as_python_can_remote_reads_it(
    specs: list[tuple[int, bytes, bool]], cuts: list[int]
) -> None:
    """Frames of every length class, masked or not, arriving in arbitrary pieces (the kernel
    returns what has arrived)."""
    stream, theirs = frames_of(*specs)
    bounds = sorted({min(c, len(stream)) for c in cuts} | {0, len(stream)})
    kernel = Kernel([stream[a:b] for a, b in itertools.pairwise(bounds)])
    buffered = BufferedSocket(kernel)  # type: ignore[arg-type]
    websocket = WebSocket(None, BINARY_PROTOCOL, sock=buffered)  # type: ignore[arg-type]
    assert [buffered.read_frame(websocket.read_frame) for _ in theirs] == theirs
    assert not buffered.has_data()


# --------------------------------------------------------------------------- 3. through a hub


@pytest.fixture
def hub() -> Iterator[Hub]:
    """A hub per test: stopping it joins its threads, so no backend bus outlives the test
    (tests/conftest.py checks)."""
    with Hub() as running:
        yield running


class RawClient:
    """python-can-remote's own client side, without RemoteBus: the WebSocket handshake with the
    given protocols and the bus request with ``config`` (what RemoteBus does)."""

    def __init__(self, url: str, protocols: list[str], config: dict[str, Any] | None = None):
        port = int(url.rsplit(":", 1)[1].strip("/"))
        self.websocket = WebSocket(url, protocols, headers=client_headers(port))
        self.protocol = RemoteClientProtocol(config or {}, self.websocket)

    def recv_message(self) -> can.Message:
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            event = self.protocol.recv(WAIT_S)
            if isinstance(event, can.Message):
                return event
        raise AssertionError(f"no CAN message within {WAIT_S} s")

    def read_frame(self, timeout_s: float = WAIT_S) -> tuple[int, bytearray]:
        assert self.websocket.wait(timeout_s), f"no frame within {timeout_s} s"
        frame: tuple[int, bytearray] = self.websocket.read_frame()
        return frame

    def close(self) -> None:
        """The close handshake, as RemoteBus.shutdown does it."""
        self.websocket.close()
        deadline = time.monotonic() + WAIT_S
        try:
            while time.monotonic() < deadline:
                self.protocol.recv(1.0)
        except WebsocketClosed:
            pass
        finally:
            self.websocket.socket.close()


def data_frame(can_id: int, seq: int, extended: bool = False, ts: float = 0.0) -> can.Message:
    return can.Message(
        timestamp=ts, arbitration_id=can_id, data=struct.pack(">H", seq), is_extended_id=extended
    )


def recv(bus: can.BusABC, timeout_s: float = WAIT_S) -> can.Message:
    msg = bus.recv(timeout_s)
    assert msg is not None, f"no frame within {timeout_s} s"
    return msg


def wait_listed(hub: Hub, clients: int) -> None:
    """Wait until the hub forwards to ``clients`` clients directly (a client's bus opens once
    the hub has answered its bus request; the hub lists it a moment later, and frames for it
    wait in its backend queue until then)."""
    server = hub._server
    assert server is not None
    deadline = time.monotonic() + WAIT_S
    while len(server.clients) < clients:
        assert time.monotonic() < deadline, f"the hub did not list {clients} clients"
        time.sleep(0.002)


def key(msg: can.Message) -> tuple[int, bool, bytes]:
    return msg.arbitration_id, msg.is_extended_id, bytes(msg.data)


FILTERS = [
    {"can_id": 0x120, "can_mask": 0x7F0, "extended": False},
    {"can_id": 0x1ABCDE00, "can_mask": 0x1FFFFF00, "extended": True},
]


def test_a_client_with_filters_receives_only_matching_frames(hub: Hub) -> None:
    """Non-matching frames sit between matching ones: order is kept, so had one passed, it
    would show up before the last matching frame."""
    frames = [
        data_frame(0x100, 0),
        data_frame(0x123, 1),  # match (standard)
        data_frame(0x123, 2, extended=True),  # same id, extended: no match
        data_frame(0x1ABCDE42, 3, extended=True),  # match (extended)
        data_frame(0x130, 4),
        data_frame(0x1ABCDF42, 5, extended=True),
        data_frame(0x12F, 6),  # match: the last frame sent
    ]
    wanted = [key(frames[i]) for i in (1, 3, 6)]
    raw = RawClient(hub.url, [BINARY_PROTOCOL, JSON_PROTOCOL], {"can_filters": FILTERS})
    try:
        with (
            open_bus("remote", hub.url, can_filters=FILTERS) as filtered,
            open_bus("remote", hub.url) as everything,
            open_bus("remote", hub.url) as sender,
        ):
            for msg in frames:
                sender.send(msg)
            assert [key(recv(filtered)) for _ in wanted] == wanted
            # python-can-remote's own client does not filter: the hub did
            assert [key(raw.recv_message()) for _ in wanted] == wanted
            assert [key(recv(everything)) for _ in frames] == [key(m) for m in frames]
    finally:
        raw.close()


def test_a_json_only_client_and_a_binary_client_exchange_frames(hub: Hub) -> None:
    text = RawClient(hub.url, [JSON_PROTOCOL])
    try:
        assert text.websocket.protocol == JSON_PROTOCOL
        with open_bus("remote", hub.url) as binary:
            assert isinstance(binary, HubBus) and binary.remote_protocol._use_binary
            to_text = [
                data_frame(0x7FF, 1),
                data_frame(0x1FFFFFFF, 2, extended=True),
                can.Message(arbitration_id=0x55, is_remote_frame=True, dlc=5, is_extended_id=False),
                can.Message(
                    arbitration_id=0x66, is_fd=True, bitrate_switch=True, data=bytes(range(64))
                ),
            ]
            for msg in to_text:
                binary.send(msg)
            for msg in to_text:
                got = text.recv_message()
                assert got.equals(msg, timestamp_delta=None), (got, msg)
            to_binary = [data_frame(0x10, 3), data_frame(0x1234567, 4, extended=True)]
            for msg in to_binary:
                text.protocol.send_msg(msg)
            for msg in to_binary:
                got = recv(binary)
                assert got.equals(msg, timestamp_delta=None), (got, msg)
    finally:
        text.close()


def test_receive_own_messages_gives_the_sender_its_frame(hub: Hub) -> None:
    with (
        open_bus("remote", hub.url, receive_own_messages=True) as echo,
        open_bus("remote", hub.url) as quiet,
    ):
        # one at a time: frames of two senders have no order between them
        echo.send(data_frame(0x40, 1))
        assert key(recv(echo)) == key(data_frame(0x40, 1))
        quiet.send(data_frame(0x41, 2))
        assert key(recv(echo)) == key(data_frame(0x41, 2))
        echo.send(data_frame(0x42, 3))
        assert key(recv(echo)) == key(data_frame(0x42, 3))
        # quiet does not get its own frame back: had the hub returned 0x41 to quiet, it would
        # have done so before echo received 0x41, hence before echo sent 0x42
        assert [key(recv(quiet)) for _ in range(2)] == [
            key(data_frame(0x40, 1)),
            key(data_frame(0x42, 3)),
        ]
        quiet.send(data_frame(0x43, 4))
        assert key(recv(echo)) == key(data_frame(0x43, 4))
        echo.send(data_frame(0x44, 5))
        assert key(recv(quiet)) == key(data_frame(0x44, 5))


def test_hub_bus_sends_python_can_remotes_bytes(hub: Hub) -> None:
    """HubBus.send builds the masked frame itself: the bytes RemoteBus.send writes for the same
    masking key, and the receiver decodes the message that was sent."""
    msgs = [
        data_frame(0x11, 1, ts=12.5),
        can.Message(
            arbitration_id=0x1FFFFFFF, is_fd=True, error_state_indicator=True, data=b"x" * 48
        ),
    ]
    with open_bus("remote", hub.url) as sender, open_bus("remote", hub.url) as receiver:
        assert isinstance(sender, HubBus)
        wire = Capture()
        real = sender._buffered._sock

        class Tee:
            def sendall(self, data: bytes) -> None:
                wire.sendall(data)
                real.sendall(data)

            def __getattr__(self, name: str) -> Any:
                return getattr(real, name)

        sender._buffered._sock = Tee()  # type: ignore[assignment]
        for index, msg in enumerate(msgs):
            wire.data.clear()
            random.seed(index)
            sender.send(msg)
            capture = Capture()
            theirs = WebSocket(None, BINARY_PROTOCOL, sock=capture)  # type: ignore[arg-type]
            theirs.mask = True
            random.seed(index)
            RemoteProtocolBase(theirs).send_msg(msg)
            assert wire.data == capture.data
            assert recv(receiver).equals(msg, timestamp_delta=None)


def test_ping_is_answered_with_pong_and_forwarding_goes_on(hub: Hub) -> None:
    raw = RawClient(hub.url, [BINARY_PROTOCOL])
    try:
        with open_bus("remote", hub.url) as receiver:
            raw.websocket.send_frame(PING, b"ping-1")
            assert raw.read_frame() == (PONG, bytearray(b"ping-1"))
            raw.protocol.send_msg(data_frame(0x21, 1))
            assert key(recv(receiver)) == key(data_frame(0x21, 1))
            # a PING amid CAN frames of one write: answered, and the frames go on in order
            a, b = binary_payload(data_frame(0x22, 2)), binary_payload(data_frame(0x23, 3))
            raw.websocket.socket.sendall(
                masked_frame(BINARY, a) + masked_frame(PING, b"ping-2") + masked_frame(BINARY, b)
            )
            assert raw.read_frame() == (PONG, bytearray(b"ping-2"))
            assert [key(recv(receiver)) for _ in range(2)] == [
                key(data_frame(0x22, 2)),
                key(data_frame(0x23, 3)),
            ]
            receiver.send(data_frame(0x24, 4))
            assert key(raw.recv_message()) == key(data_frame(0x24, 4))
    finally:
        raw.close()


def _wait_writers_idle(hub: Hub) -> None:
    """Wait until every listed connection's writer thread waits on its condition (a writer
    that starts late would find queued bytes and send them, hiding where they were stuck)."""
    server = hub._server
    assert server is not None
    deadline = time.monotonic() + WAIT_S
    for protocol in list(server.clients):
        cond = protocol._ws.socket._cond
        while not cond._waiters:  # CPython's threading.Condition keeps its waiters there
            assert time.monotonic() < deadline, "a writer thread never waited"
            time.sleep(0.002)


def _wake_writers(hub: Hub) -> None:
    server = hub._server
    assert server is not None
    for protocol in list(server.clients):
        sock = protocol._ws.socket
        with sock._cond:
            sock._cond.notify_all()


@pytest.mark.parametrize("tail", ["ping", "split frame"])
def test_frames_read_before_the_reader_blocks_are_forwarded_at_once(
    monkeypatch: pytest.MonkeyPatch, tail: str
) -> None:
    """A CAN frame followed, in the same write, by a PING (or by the first half of a frame):
    the frame read is forwarded, and the PING answered, without waiting for the client's next
    bytes (python-can-remote sends both at once).

    The connections' writer threads are made to poll rarely, so that only the reader's own
    sending can deliver in time (their 0.5 s poll would otherwise send the queued bytes late
    and hide where they were stuck); restored, and the writers woken, before the hub stops."""
    monkeypatch.setattr(hub_module, "_WRITER_POLL_S", 60.0)
    with Hub() as hub:
        raw = RawClient(hub.url, [BINARY_PROTOCOL])
        try:
            with open_bus("remote", hub.url) as receiver:
                wait_listed(hub, 2)
                _wait_writers_idle(hub)
                a = masked_frame(BINARY, binary_payload(data_frame(0x31, 1)))
                b = masked_frame(BINARY, binary_payload(data_frame(0x32, 2)))
                try:
                    if tail == "ping":
                        raw.websocket.socket.sendall(a + masked_frame(PING, b"p"))
                        assert raw.read_frame(PROMPT_S) == (PONG, bytearray(b"p"))
                        assert key(recv(receiver, PROMPT_S)) == key(data_frame(0x31, 1))
                        raw.websocket.socket.sendall(b)
                    else:
                        raw.websocket.socket.sendall(a + b[:5])
                        got = receiver.recv(PROMPT_S)
                        raw.websocket.socket.sendall(b[5:])
                        assert got is not None and key(got) == key(data_frame(0x31, 1))
                    assert key(recv(receiver)) == key(data_frame(0x32, 2))
                finally:
                    monkeypatch.undo()
                    _wake_writers(hub)
        finally:
            raw.close()


def test_order_of_1000_frames_from_one_sender_is_kept(hub: Hub) -> None:
    n = 1000
    text = RawClient(hub.url, [JSON_PROTOCOL])
    try:
        with (
            open_bus("remote", hub.url) as sender,
            open_bus("remote", hub.url) as binary,
            open_bus("remote", hub.url, can_filters=[{"can_id": 0x77, "can_mask": 0x7FF}]) as flt,
        ):
            assert isinstance(sender, HubBus)
            for seq in range(n // 2):
                sender.send(data_frame(0x77, seq))
            with sender.sending_together():  # and a burst in one write
                for seq in range(n // 2, n):
                    sender.send(data_frame(0x77, seq))
            for receiver in (binary, flt):
                got = [recv(receiver) for _ in range(n)]
                assert [struct.unpack(">H", m.data)[0] for m in got] == list(range(n))
            got = [text.recv_message() for _ in range(n)]
            assert [struct.unpack(">H", m.data)[0] for m in got] == list(range(n))
    finally:
        text.close()


def test_received_timestamp_is_the_hubs_not_the_senders(hub: Hub) -> None:
    """The sender stamps 1.0 s (1970); every receiver gets the hub's time.time() at forwarding,
    inside the window this test's own time.time() draws around the send and the reception."""
    text = RawClient(hub.url, [JSON_PROTOCOL])
    raw = RawClient(hub.url, [BINARY_PROTOCOL])
    try:
        with open_bus("remote", hub.url) as binary, open_bus("remote", hub.url) as sender:
            senders = [
                ("HubBus", lambda m: sender.send(m)),
                ("python-can-remote binary", raw.protocol.send_msg),
                ("python-can-remote json", text.protocol.send_msg),
            ]
            for name, send in senders:
                before = time.time()
                send(data_frame(0x90, 1, ts=1.0))
                stamps = [recv(binary).timestamp]
                if name != "python-can-remote binary":
                    stamps.append(raw.recv_message().timestamp)
                if name != "python-can-remote json":
                    stamps.append(text.recv_message().timestamp)
                after = time.time()
                for stamp in stamps:
                    assert before <= stamp <= after, (name, before, stamps, after)
                assert len(set(stamps)) == 1, f"one stamp for all receivers of {name}'s frame"
    finally:
        text.close()
        raw.close()
