"""Round-trip latency and frame throughput through the embedded hub, against python-can's
``virtual`` bus in one process (the baseline), both measured in this run.

Set-up of each case: this process sends frames and an echo peer sends each one back with the
identifier plus one.

- baseline: two ``virtual`` buses in this process, the echo in a thread;
- stock: python-can-remote's own server (its web page switched off, on 127.0.0.1) and python-can's
  stock ``remote`` clients, the echo in a child process: what our hub replaces;
- hub: a hub child process (``python -m bridge.processes.hub``), the echo in another child process,
  both clients on python-can's ``remote`` interface through :func:`bridge.bus.open_bus`
  (the shape of a bench session: controller and emulator in separate processes).

Latency: one frame out, wait for its echo, ROUND_TRIPS times (after WARM_UP round trips). The
floor beside it: the bytes of one such frame through a bare relay process (two TCP connections
on 127.0.0.1, no WebSocket, no python-can), what any hub of separate processes costs here.
Throughput: FRAME_COUNT frames sent back to back, then their echoes collected; the figure is
echoed frames per second (each frame crosses the bus twice). Clock: time.perf_counter_ns
(monotonic). Run: ``.venv/bin/python bench/bench_hub.py``.
"""

from __future__ import annotations

import socket
import statistics
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass

import can

from bridge.bus import open_bus
from bridge.processes.hub import HubProcess

WARM_UP = 50
ROUND_TRIPS = 1000
FRAME_COUNT = 5000
REQUEST_ID = 0x100
STOP_ID = 0x7FF
RECV_TIMEOUT_S = 10.0

ECHO = r"""
import sys
import can
if sys.argv[2] == "stock":  # python-can's remote interface, as it is
    bus = can.Bus(interface="remote", channel=sys.argv[1])
else:
    from bridge.bus import open_bus
    bus = open_bus("remote", sys.argv[1])
with bus:
    print("CONNECTED", flush=True)
    while True:
        msg = bus.recv(10.0)
        if msg is None or msg.arbitration_id == 0x7FF:
            break
        bus.send(can.Message(arbitration_id=msg.arbitration_id + 1, data=msg.data,
                             is_extended_id=False))
"""


@dataclass(frozen=True)
class Result:
    rtt_median_us: float
    rtt_p99_us: float
    throughput_frames_s: float


def echo_loop(bus: can.BusABC) -> None:
    while (msg := bus.recv(RECV_TIMEOUT_S)) is not None and msg.arbitration_id != STOP_ID:
        bus.send(
            can.Message(arbitration_id=msg.arbitration_id + 1, data=msg.data, is_extended_id=False)
        )


def request(seq: int) -> can.Message:
    return can.Message(arbitration_id=REQUEST_ID, data=seq.to_bytes(4, "big"), is_extended_id=False)


def expect_echo(bus: can.BusABC, seq: int) -> None:
    msg = bus.recv(RECV_TIMEOUT_S)
    if (
        msg is None
        or msg.arbitration_id != REQUEST_ID + 1
        or int.from_bytes(msg.data, "big") != seq
    ):
        raise RuntimeError(f"echo of frame {seq}: expected id {REQUEST_ID + 1:#x}, got {msg}")


def measure(bus: can.BusABC) -> Result:
    for seq in range(WARM_UP):
        bus.send(request(seq))
        expect_echo(bus, seq)
    rtt_ns = []
    for seq in range(ROUND_TRIPS):
        start = time.perf_counter_ns()
        bus.send(request(seq))
        expect_echo(bus, seq)
        rtt_ns.append(time.perf_counter_ns() - start)
    start = time.perf_counter_ns()
    for seq in range(FRAME_COUNT):
        bus.send(request(seq))
    for seq in range(FRAME_COUNT):
        expect_echo(bus, seq)
    elapsed_s = (time.perf_counter_ns() - start) / 1e9
    bus.send(can.Message(arbitration_id=STOP_ID, is_extended_id=False))
    quantiles = statistics.quantiles(rtt_ns, n=100)
    return Result(
        rtt_median_us=statistics.median(rtt_ns) / 1e3,
        rtt_p99_us=quantiles[98] / 1e3,
        throughput_frames_s=FRAME_COUNT / elapsed_s,
    )


def measure_virtual() -> Result:
    channel = f"bench-{uuid.uuid4().hex}"
    with (
        can.Bus(interface="virtual", channel=channel) as bus,
        can.Bus(interface="virtual", channel=channel) as echo_bus,
    ):
        echo = threading.Thread(target=echo_loop, args=(echo_bus,), name="bench-echo")
        echo.start()
        try:
            return measure(bus)
        finally:
            echo.join()


def measure_hub() -> Result:
    with HubProcess() as hub:
        echo = subprocess.Popen(
            [sys.executable, "-c", ECHO, hub.url, "ours"], stdout=subprocess.PIPE, text=True
        )
        try:
            assert echo.stdout is not None
            if echo.stdout.readline().strip() != "CONNECTED":
                raise RuntimeError(f"echo peer did not connect (exit code {echo.poll()})")
            with open_bus("remote", hub.url) as bus:
                result = measure(bus)
            echo.wait(RECV_TIMEOUT_S)
            return result
        finally:
            if echo.poll() is None:
                echo.kill()
            echo.wait()
            if echo.stdout is not None:
                echo.stdout.close()


#: the stock python-can-remote server, its web page switched off (it would serve files), bound to
#: 127.0.0.1, on python-can's virtual interface as our hub is; prints its port
STOCK_SERVER = r"""
import can_remote.server as server
def no_files(self):
    self.send_error(404)
server.ClientRequestHandler.send_trace_webpage = no_files
stock = server.RemoteServer("127.0.0.1", 0, channel="bench-stock", interface="virtual")
print(stock.server_address[1], flush=True)
stock.serve_forever()
"""


def measure_stock() -> Result:
    """The stock server and stock clients (python-can's ``remote`` interface): what the hub would
    be without our server, client and door."""
    server = subprocess.Popen(
        [sys.executable, "-c", STOCK_SERVER], stdout=subprocess.PIPE, text=True
    )
    echo: subprocess.Popen[str] | None = None
    try:
        assert server.stdout is not None
        url = f"ws://127.0.0.1:{server.stdout.readline().strip()}/"
        echo = subprocess.Popen(
            [sys.executable, "-c", ECHO, url, "stock"], stdout=subprocess.PIPE, text=True
        )
        assert echo.stdout is not None
        if echo.stdout.readline().strip() != "CONNECTED":
            raise RuntimeError(f"stock echo peer did not connect (exit code {echo.poll()})")
        with can.Bus(interface="remote", channel=url) as bus:
            result = measure(bus)
        echo.wait(RECV_TIMEOUT_S)
        return result
    finally:
        for process in (echo, server):
            if process is not None:
                if process.poll() is None:
                    process.kill()
                process.wait()
                if process.stdout is not None:
                    process.stdout.close()


#: the floor: a relay process that copies bytes between two TCP connections on 127.0.0.1 (one
#: thread per direction, as the hub has one per connection), no WebSocket, no python-can
RELAY = r"""
import socket, sys, threading
server = socket.create_server(("127.0.0.1", 0))
print(server.getsockname()[1], flush=True)
a, _ = server.accept()
b, _ = server.accept()
for s in (a, b):
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
def copy(src, dst):
    while data := src.recv(65536):
        dst.sendall(data)
    dst.shutdown(socket.SHUT_WR)
threading.Thread(target=copy, args=(b, a), daemon=True).start()
copy(a, b)
"""

#: the floor's echo peer: each read goes straight back (the bytes of one frame per round trip)
RELAY_ECHO = r"""
import socket, sys
peer = socket.create_connection(("127.0.0.1", int(sys.argv[1])))
peer.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
while data := peer.recv(65536):
    peer.sendall(data)
"""

#: bytes of one classic CAN frame as python-can-remote's client sends it (masked WebSocket frame)
FRAME_BYTES = 2 + 4 + 15 + 8


def measure_floor() -> float:
    """Median round trip of FRAME_BYTES through the bare relay, us."""
    relay = subprocess.Popen([sys.executable, "-c", RELAY], stdout=subprocess.PIPE, text=True)
    echo: subprocess.Popen[bytes] | None = None
    try:
        assert relay.stdout is not None
        port = relay.stdout.readline().strip()
        with socket.create_connection(("127.0.0.1", int(port))) as sock:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            echo = subprocess.Popen([sys.executable, "-c", RELAY_ECHO, port])
            payload = bytes(FRAME_BYTES)
            rtt_ns = []
            for k in range(WARM_UP + ROUND_TRIPS):
                start = time.perf_counter_ns()
                sock.sendall(payload)
                got = 0
                while got < FRAME_BYTES:
                    got += len(sock.recv(65536))
                if k >= WARM_UP:
                    rtt_ns.append(time.perf_counter_ns() - start)
        return statistics.median(rtt_ns) / 1e3
    finally:
        for process in (relay, echo):
            if process is not None:
                process.kill()
                process.wait()
        if relay.stdout is not None:
            relay.stdout.close()


def main() -> int:
    baseline = measure_virtual()
    hub = measure_hub()
    stock = measure_stock()
    floor_us = measure_floor()
    print(
        f"bench_hub: {ROUND_TRIPS} round trips, {FRAME_COUNT} frames back to back; "
        f"baseline = python-can virtual bus in one process, same run"
    )
    print(
        f"round-trip latency median: hub {hub.rtt_median_us:.0f} us, "
        f"virtual {baseline.rtt_median_us:.0f} us "
        f"(hub/virtual {hub.rtt_median_us / baseline.rtt_median_us:.1f}x)"
    )
    print(
        f"round-trip latency floor:  bare TCP relay process {floor_us:.0f} us (same process "
        f"layout, no WebSocket, no python-can; hub/floor {hub.rtt_median_us / floor_us:.1f}x)"
    )
    print(
        f"round-trip latency p99:    hub {hub.rtt_p99_us:.0f} us, "
        f"virtual {baseline.rtt_p99_us:.0f} us "
        f"(hub/virtual {hub.rtt_p99_us / baseline.rtt_p99_us:.1f}x)"
    )
    print(
        f"throughput (echoed frames/s): hub {hub.throughput_frames_s:.0f}, "
        f"virtual {baseline.throughput_frames_s:.0f} "
        f"(hub/virtual {hub.throughput_frames_s / baseline.throughput_frames_s:.2f}x)"
    )
    print(
        f"stock python-can-remote server and clients (web page off): latency median "
        f"{stock.rtt_median_us:.0f} us, p99 {stock.rtt_p99_us:.0f} us, throughput "
        f"{stock.throughput_frames_s:.0f} frames/s; ours against stock: latency "
        f"{hub.rtt_median_us / stock.rtt_median_us:.2f}x, throughput "
        f"{hub.throughput_frames_s / stock.throughput_frames_s:.2f}x"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
