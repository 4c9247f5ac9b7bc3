"""bridge.secure_bus on python-can virtual buses: what goes on the wire, what is handed up, what
is refused (counted, logged, reported by a rate-limited security EMCY), and the key files."""

from __future__ import annotations

import argparse
import itertools
import logging
import os
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from bridge.node import Endpoint
from bridge.secure_bus import (
    KeyFileError,
    SecureBus,
    add_secure_arguments,
    create_key_file,
    read_key_file,
    security_report,
    wrap_secure,
)
from protocols.frames import Emcy, EmcyCode, PumpCmd
from protocols.secoc import REASONS, SECURITY_EMCY

KEY = bytes(range(16))
_channels = itertools.count()


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def channel() -> str:
    return f"test-secure-{next(_channels)}"


@pytest.fixture
def raw(channel: str) -> Iterator[can.BusABC]:
    """A plain bus on the channel: the wire, and a rogue's place on it."""
    bus = can.Bus(interface="virtual", channel=channel)
    yield bus
    bus.shutdown()


def secure(channel: str, **kwargs: object) -> SecureBus:
    return SecureBus(can.Bus(interface="virtual", channel=channel), KEY, **kwargs)  # type: ignore[arg-type]


def test_frames_go_out_secured_and_come_in_classic(channel: str, raw: can.BusABC) -> None:
    sender, receiver = secure(channel, name="a"), secure(channel, name="b")
    try:
        frame = PumpCmd.set_rate(0x21, 7, 12_500)
        Endpoint(sender).send(frame)
        on_wire = raw.recv(1.0)
        assert on_wire is not None and on_wire.is_fd and len(on_wire.data) == 20
        got = receiver.recv(1.0)
        assert got is not None and not got.is_fd
        assert PumpCmd.decode(0x221, bytes(got.data)).rate_ul_h == 12_500
        assert receiver.accepted == 1 and not receiver.refused
    finally:
        sender.shutdown()
        receiver.shutdown()


def test_a_refused_frame_never_reaches_the_node_and_leaves_e2e_alone(
    channel: str, raw: can.BusABC, caplog: pytest.LogCaptureFixture
) -> None:
    sender, receiver = secure(channel), secure(channel, name="pump")
    controller, pump = Endpoint(sender), Endpoint(receiver)
    got: list[int] = []
    pump.on(0x221, lambda r: got.append(r.frame.rate_ul_h))  # type: ignore[attr-defined]
    try:
        first = controller.send(PumpCmd.set_rate(0x21, 1, 1000))
        pump.poll(0.5)
        # a classic frame with a valid CRC and the next counter (the E2E takeover), then the
        # same as a secured frame with a made-up MAC
        rogue = PumpCmd.set_rate(0x21, 2, 1_200_000, counter=(first.counter + 1) % 15).encode()
        forged = rogue + bytes([8, 2, 0, 0]) + bytes(8)
        with caplog.at_level(logging.WARNING):
            raw.send(can.Message(arbitration_id=0x221, data=rogue, is_extended_id=False))
            raw.send(
                can.Message(arbitration_id=0x221, data=forged, is_extended_id=False, is_fd=True)
            )
            pump.poll(0.3)
        controller.send(PumpCmd.set_rate(0x21, 3, 2000))
        pump.poll(0.5)
        assert got == [1000, 2000]  # the true sender's next frame is in sequence
        assert pump.counts.bad_count() == 0 and pump.counts.repeated == 0
        assert receiver.refused == {"not-secured": 1, "bad-mac": 1}
        assert "refused a frame on 0x221: not-secured" in caplog.text
        report = receiver.report()
        assert report["refused_by_cob_id"] == {"0x221 bad-mac": 1, "0x221 not-secured": 1}
        assert report["first_refusal"]["reason"] == "not-secured"
    finally:
        sender.shutdown()
        receiver.shutdown()


def test_security_emcy_is_rate_limited_per_node(channel: str, raw: can.BusABC) -> None:
    clock = FakeClock()
    pump = SecureBus(
        can.Bus(interface="virtual", channel=channel),
        KEY,
        "emulator",
        emcy_nodes=(0x21, 0x22, 0x30),
        wall_clock=clock,
    )
    listener = secure(channel, name="controller")
    try:
        for _ in range(50):
            raw.send(can.Message(arbitration_id=0x222, data=bytes(8), is_extended_id=False))
        for _ in range(50):
            assert pump.recv(0.05) is None
        clock.t += 1.5
        raw.send(can.Message(arbitration_id=0x222, data=bytes(8), is_extended_id=False))
        assert pump.recv(0.05) is None
        emcys = []
        while (msg := listener.recv(0.2)) is not None:
            if msg.arbitration_id & 0x780 == 0x080:
                emcys.append(Emcy.decode(msg.arbitration_id, bytes(msg.data)))
        assert [e.node_id for e in emcys] == [0x22, 0x22]  # the addressed pump, twice in 1.5 s
        assert all(e.error_code == EmcyCode.SECURITY_REFUSED for e in emcys)
        cob_id, reason, since = SECURITY_EMCY.unpack_from(emcys[1].manufacturer)
        assert (cob_id, REASONS[reason], since) == (0x222, "not-secured", 50)
        assert pump.report()["refused"] == 51 and pump.report()["security_emcy_sent"] == 2
        assert listener.refused == {"not-secured": 51}  # the listener saw the rogue too
    finally:
        pump.shutdown()
        listener.shutdown()


def test_error_and_extended_frames_pass_as_they_are(channel: str, raw: can.BusABC) -> None:
    bus = secure(channel)
    try:
        raw.send(can.Message(arbitration_id=0x1234, data=b"\x01", is_extended_id=True))
        got = bus.recv(1.0)
        assert got is not None and got.is_extended_id and not bus.refused
    finally:
        bus.shutdown()


def test_key_files(tmp_path: Path) -> None:
    path = tmp_path / "state" / "k.key"
    key = create_key_file(path)
    assert len(key) == 16 and read_key_file(path) == key
    assert path.stat().st_mode & 0o777 == 0o600
    assert path.parent.stat().st_mode & 0o777 == 0o700
    os.chmod(path, 0o644)
    with pytest.raises(KeyFileError, match=r"has mode 0644, must be 0600"):
        read_key_file(path)
    with pytest.raises(KeyFileError, match=r"does not exist .*tiva-hil keygen"):
        read_key_file(tmp_path / "missing.key")
    short = tmp_path / "short.key"
    short.write_text("00" * 8)
    short.chmod(0o600)
    with pytest.raises(KeyFileError, match=r"holds 8 bytes, must be 16"):
        read_key_file(short)


def test_profile_arguments(tmp_path: Path, channel: str) -> None:
    parser = argparse.ArgumentParser()
    add_secure_arguments(parser)
    classic = parser.parse_args(["--can-profile", "classic"])
    bus = can.Bus(interface="virtual", channel=channel)
    assert wrap_secure(bus, classic, "x") is bus and security_report(bus) == {"profile": "classic"}
    bus.shutdown()
    key_file = tmp_path / "k.key"
    create_key_file(key_file)
    args = parser.parse_args(["--key-file", str(key_file)])
    wrapped = wrap_secure(can.Bus(interface="virtual", channel=channel), args, "x")
    assert isinstance(wrapped, SecureBus) and security_report(wrapped)["profile"] == "secure"
    wrapped.shutdown()
    missing = parser.parse_args(["--key-file", str(tmp_path / "none.key")])
    inner = can.Bus(interface="virtual", channel=channel)
    with pytest.raises(KeyFileError):
        wrap_secure(inner, missing, "x")
    assert inner._is_shutdown  # not leaked


def test_the_hub_carries_secured_can_fd_frames(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """python-can-remote's binary protocol keeps the FD and BRS flags and the 20 bytes."""
    from bridge.bus import open_bus
    from bridge.hub import Hub

    monkeypatch.setenv("TIVA_HIL_STATE_DIR", str(tmp_path / "state"))
    with Hub() as hub:
        a = SecureBus(open_bus("remote", hub.url), KEY, "a")
        b = open_bus("remote", hub.url)
        c = SecureBus(open_bus("remote", hub.url), KEY, "c")
        try:
            Endpoint(a).send(PumpCmd.set_rate(0x21, 7, 12_500))
            wire = b.recv(2.0)
            assert wire is not None and wire.is_fd and wire.bitrate_switch
            assert len(wire.data) == 20
            got = c.recv(2.0)
            assert got is not None and PumpCmd.decode(0x221, bytes(got.data)).cmd_seq == 7
        finally:
            for bus in (a, b, c):
                bus.shutdown()
