"""The hub as a child process, with clients in separate processes.

Each peer process opens the bus with bridge.bus.open_bus("remote", url), sends FRAME_COUNT
frames carrying a sequence number and its CLOCK_MONOTONIC send time (shared by all processes on
Linux), then collects the other peer's frames and writes them to a JSON file, which this test
checks: nothing lost, nothing duplicated, order kept per sender, no own frame, and each frame
received after it was sent on the monotonic clock.
"""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from bridge.bus import open_bus
from bridge.hub import Hub, HubStartError, bus_environment, is_accepting
from bridge.processes.hub import HubProcess

FRAME_COUNT = 1000
#: generous bound on how long a peer may take (liveness, not speed)
PEER_TIMEOUT_S = 120.0

PEER = r"""
import json, struct, sys, time
import can
from bridge.bus import open_bus

url, my_id, count, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
# url "-": configured by the environment (CAN_INTERFACE, CAN_CHANNEL) alone
with (open_bus() if url == "-" else open_bus("remote", url)) as bus:
    print("CONNECTED", flush=True)
    sys.stdin.readline()  # GO: every peer is connected
    for seq in range(count):
        sent_us = time.monotonic_ns() // 1000
        data = struct.pack(">H", seq) + sent_us.to_bytes(6, "big")
        bus.send(can.Message(arbitration_id=my_id, data=data, is_extended_id=False))
    received = []
    deadline = time.monotonic() + 60.0
    while len(received) < count and time.monotonic() < deadline:
        msg = bus.recv(1.0)
        if msg is not None:
            recv_us = time.monotonic_ns() // 1000
            seq, = struct.unpack(">H", msg.data[:2])
            sent_us = int.from_bytes(msg.data[2:8], "big")
            received.append([msg.arbitration_id, seq, sent_us, recv_us])
with open(out, "w") as f:
    json.dump(received, f)
"""

IDLE = r"""
import sys, time
from bridge.bus import open_bus
bus = open_bus("remote", sys.argv[1])
print("CONNECTED", flush=True)
time.sleep(600)
"""


def start_python(
    program: str, *args: str, env: dict[str, str] | None = None
) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-c", program, *args],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=None if env is None else {**os.environ, **env},
    )


def finish(process: subprocess.Popen[str]) -> None:
    """Kill ``process`` if it still runs, reap it and close its pipes."""
    if process.poll() is None:
        process.kill()
    process.wait()
    for pipe in (process.stdin, process.stdout):
        if pipe is not None:
            pipe.close()


def wait_connected(process: subprocess.Popen[str]) -> None:
    assert process.stdout is not None
    line = process.stdout.readline()
    assert line.strip() == "CONNECTED", f"peer did not connect (exit code {process.poll()})"


@pytest.fixture
def hub_process(tmp_path: Path) -> Iterator[HubProcess]:
    """A hub child process; after the test it must stop cleanly with nothing in its log."""
    log = tmp_path / "hub.log"
    hub = HubProcess(log_path=log).start()
    try:
        yield hub
        assert hub.returncode is None, "the hub died during the test"
    finally:
        hub.stop()
    assert hub.returncode == 0
    assert "Traceback" not in log.read_text()


def frame(can_id: int, seq: int) -> can.Message:
    return can.Message(arbitration_id=can_id, data=struct.pack(">H", seq), is_extended_id=False)


def test_two_processes_exchange_frames_both_ways(hub_process: HubProcess, tmp_path: Path) -> None:
    ids = (0x120, 0x121)
    outputs = [tmp_path / f"peer-{can_id:x}.json" for can_id in ids]
    peers = [  # one told the hub by argument, one by the environment
        start_python(PEER, hub_process.url, str(ids[0]), str(FRAME_COUNT), str(outputs[0])),
        start_python(
            PEER,
            "-",
            str(ids[1]),
            str(FRAME_COUNT),
            str(outputs[1]),
            env=bus_environment(hub_process.url),
        ),
    ]
    try:
        for peer in peers:
            wait_connected(peer)
        for peer in peers:
            assert peer.stdin is not None
            peer.stdin.write("GO\n")
            peer.stdin.flush()
        for peer in peers:
            assert peer.wait(PEER_TIMEOUT_S) == 0
    finally:
        for peer in peers:
            finish(peer)
    for my_id, other_id, out in ((ids[0], ids[1], outputs[0]), (ids[1], ids[0], outputs[1])):
        received = json.loads(out.read_text())
        assert [row[0] for row in received] == [other_id] * FRAME_COUNT, f"peer {my_id:#x}"
        assert [row[1] for row in received] == list(range(FRAME_COUNT)), f"peer {my_id:#x}"
        late = [(seq, sent, got) for _, seq, sent, got in received if got < sent]
        assert late == [], "a frame was received before it was sent (monotonic clock)"


def test_killed_client_does_not_take_the_hub_down(hub_process: HubProcess) -> None:
    victim = start_python(IDLE, hub_process.url)
    try:
        wait_connected(victim)
        with (
            open_bus("remote", hub_process.url) as sender,
            open_bus("remote", hub_process.url) as receiver,
        ):
            victim.kill()
            victim.wait()
            # the hub forwards these to the dead connection too, and must survive it
            for seq in range(200):
                sender.send(frame(0x50, seq))
            got = [receiver.recv(5.0) for _ in range(200)]
            assert [struct.unpack(">H", m.data)[0] for m in got if m] == list(range(200))
            receiver.send(frame(0x51, 7))
            back = sender.recv(5.0)
            assert back is not None and back.arbitration_id == 0x51
        with open_bus("remote", hub_process.url) as late, open_bus("remote", hub_process.url) as b:
            late.send(frame(0x52, 1))
            seen = b.recv(5.0)
            assert seen is not None and seen.arbitration_id == 0x52
    finally:
        finish(victim)


def test_killed_client_leaves_no_backend_bus_in_the_hub() -> None:
    """In-process hub, so its connections and its virtual channel can be inspected."""
    with Hub() as hub, open_bus("remote", hub.url) as a, open_bus("remote", hub.url) as b:
        victim = start_python(IDLE, hub.url)
        try:
            wait_connected(victim)
            assert len(can.interfaces.virtual.channels[hub.backend_channel]) == 3
            victim.kill()
            victim.wait()
            for seq in range(100):
                a.send(frame(0x60, seq))
            assert len([m for m in (b.recv(5.0) for _ in range(100)) if m]) == 100
            deadline = time.monotonic() + 10.0
            while hub.connected_clients > 2 and time.monotonic() < deadline:
                time.sleep(0.05)
            assert hub.connected_clients == 2
            assert len(can.interfaces.virtual.channels[hub.backend_channel]) == 2
        finally:
            finish(victim)
    assert hub.backend_channel not in can.interfaces.virtual.channels


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_hub_process_exits_cleanly_on_signal(tmp_path: Path, signum: signal.Signals) -> None:
    hub = HubProcess(log_path=tmp_path / "hub.log").start()
    try:
        client = open_bus("remote", hub.url)  # a connected client must not hold the hub up
        os.kill(hub.pid, signum)
        assert hub._process is not None
        assert hub._process.wait(PEER_TIMEOUT_S) == 0
        assert not is_accepting(hub.port)
        with pytest.raises(can.CanOperationError, match="connection lost"):
            client.recv(5.0)
        client.shutdown()
    finally:
        hub.stop()
    assert "Traceback" not in (tmp_path / "hub.log").read_text()


def test_hub_process_exits_when_its_parent_dies() -> None:
    parent = subprocess.run(
        [
            sys.executable,
            "-c",
            "import os\n"
            "from bridge.processes.hub import HubProcess\n"
            "hub = HubProcess().start()\n"
            "print(hub.pid, hub.port, flush=True)\n"
            "os._exit(0)  # dies without stopping its hub\n",
        ],
        capture_output=True,
        text=True,
        timeout=PEER_TIMEOUT_S,
        check=True,
    )
    pid, port = (int(field) for field in parent.stdout.split())
    deadline = time.monotonic() + PEER_TIMEOUT_S
    while _alive(pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _alive(pid), f"orphaned hub process {pid} still runs"
    assert not is_accepting(port)


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie waiting for its reaper counts as gone)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def test_hub_process_port_in_use_is_a_clear_error(hub_process: HubProcess) -> None:
    with pytest.raises(HubStartError, match="exited with code 1 before it was ready"):
        HubProcess(port=hub_process.port).start()
