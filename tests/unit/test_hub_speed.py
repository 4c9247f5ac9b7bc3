"""The hub's fast paths (bridge.hub.BufferedSocket, direct forwarding, sending_together):
the same frames in the same order as one frame per write, fewer writes, and no client stalled
by one that does not read."""

from __future__ import annotations

import random
import socket
import struct
from typing import Any

import can
from can_remote.client import RemoteClientProtocol
from can_remote.websocket import WebSocket

from bridge.bus import HubBus, open_bus
from bridge.hub import Hub
from bridge.hub_auth import client_headers
from bridge.node import Endpoint
from protocols.frames import ClockMode, ClockState, Heartbeat, NmtState, SimClock, decode


def frame(can_id: int, seq: int) -> can.Message:
    return can.Message(arbitration_id=can_id, data=struct.pack(">H", seq), is_extended_id=False)


class CountingSocket:
    """Stands in for a socket: counts sendall calls, passes everything through."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.sendalls = 0

    def sendall(self, data: bytes) -> None:
        self.sendalls += 1
        self.sock.sendall(data)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.sock, name)


def received(bus: can.BusABC, n: int) -> list[can.Message]:
    got = [bus.recv(5.0) for _ in range(n)]
    return [m for m in got if m is not None]


def test_frames_sent_together_leave_in_one_write_in_order() -> None:
    with Hub() as hub, open_bus("remote", hub.url) as a, open_bus("remote", hub.url) as b:
        assert isinstance(a, HubBus)
        counting = CountingSocket(a._buffered._sock)
        a._buffered._sock = counting  # type: ignore[assignment]
        with a.sending_together():
            for seq in range(11):
                a.send(frame(0x100 + seq, seq))
        assert counting.sendalls == 1
        for seq in range(3):
            a.send(frame(0x200, seq))  # outside a block: one write per frame
        assert counting.sendalls == 4
        got = received(b, 14)
        assert [(m.arbitration_id, struct.unpack(">H", m.data)[0]) for m in got] == [
            *((0x100 + s, s) for s in range(11)),
            *((0x200, s) for s in range(3)),
        ]


def test_endpoint_sends_together_on_a_hub_and_one_by_one_elsewhere() -> None:
    frames: list[SimClock | Heartbeat] = [
        SimClock(7000, ClockMode.LOCKSTEP, ClockState.RUNNING),
        Heartbeat(0x21, NmtState.OPERATIONAL),
        Heartbeat(0x30, NmtState.OPERATIONAL),
    ]
    channel = "test-hub-speed-virtual"
    with (
        Hub() as hub,
        open_bus("remote", hub.url) as a,
        open_bus("remote", hub.url) as b,
        can.Bus(interface="virtual", channel=channel) as v1,
        can.Bus(interface="virtual", channel=channel) as v2,
    ):
        for sender, receiver in ((a, b), (v1, v2)):
            endpoint = Endpoint(sender)
            with endpoint.sending_together():
                sent = [endpoint.send(f) for f in frames]
            got = received(receiver, len(frames))
            assert [decode(m.arbitration_id, bytes(m.data)) for m in got] == sent
            first = sent[0]
            assert isinstance(first, SimClock) and first.counter == 1  # E2E-stamped as usual


def test_a_client_that_does_not_read_stalls_nobody() -> None:
    """The hub's socket to the stuck client is made small, so its kernel buffers fill at once:
    the sender and the other receiver go on, and the stuck client gets everything, in order,
    when it reads at last (the connection's writer thread sends what did not fit)."""
    n = 3000
    with (
        Hub() as hub,
        open_bus("remote", hub.url) as sender,
        open_bus("remote", hub.url) as reader,
        open_bus("remote", hub.url) as stuck,
    ):
        assert isinstance(stuck, HubBus)
        stuck.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        server = hub._server
        assert server is not None
        for protocol in list(server.clients):
            protocol._ws.socket._sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
        for seq in range(n):
            sender.send(frame(0x50, seq))
        assert [struct.unpack(">H", m.data)[0] for m in received(reader, n)] == list(range(n))
        reader.send(frame(0x51, 1))
        back = sender.recv(5.0)
        assert back is not None and back.arbitration_id == 0x51
        got = received(stuck, n + 1)
        assert [struct.unpack(">H", m.data)[0] for m in got] == [*range(n), 1]


def test_a_json_protocol_client_is_served_too() -> None:
    """python-can-remote's text protocol (can.json.v1), for a client that offers only that."""
    with Hub() as hub, open_bus("remote", hub.url) as binary:
        websocket = WebSocket(hub.url, ["can.json.v1"], headers=client_headers(hub.port))
        text = RemoteClientProtocol({}, websocket)
        try:
            assert websocket.protocol == "can.json.v1"
            text.send_msg(frame(0x61, 2))  # sent after the hub has listed this client
            got = binary.recv(5.0)
            assert got is not None and (got.arbitration_id, bytes(got.data)) == (0x61, b"\0\2")
            binary.send(frame(0x60, 1))
            event = text.recv(5.0)
            assert isinstance(event, can.Message)
            assert (event.arbitration_id, bytes(event.data)) == (0x60, b"\0\1")
        finally:
            text.close()


def test_client_frames_are_masked_as_python_can_remote_masks_them() -> None:
    """The faster masking gives the bytes python-can-remote's own send_frame gives, for the
    same masking key (random's state), at every length class of RFC 6455."""
    from bridge.hub import _masked_sender

    class Capture:
        data = b""

        def sendall(self, data: bytes) -> None:
            self.data = bytes(data)

    for length in (0, 1, 3, 4, 23, 125, 126, 1000, 70000):
        payload = bytes((7 * i + 3) % 256 for i in range(length))
        ours, theirs = Capture(), Capture()
        ws_ours = WebSocket(None, "can.binary+json.v1", sock=ours)  # type: ignore[arg-type]
        ws_theirs = WebSocket(None, "can.binary+json.v1", sock=theirs)  # type: ignore[arg-type]
        ws_ours.mask = ws_theirs.mask = True
        random.seed(length)
        _masked_sender(ws_ours)(0x2, payload)
        random.seed(length)
        ws_theirs.send_frame(0x2, payload)
        assert ours.data == theirs.data, f"payload of {length} bytes"
