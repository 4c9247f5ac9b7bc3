"""The embedded hub serves the bus and nothing else, and only to clients that know its secret
(bridge.hub, bridge.hub_auth): real HTTP requests and WebSocket handshakes on a real hub."""

from __future__ import annotations

import base64
import http.client
import os
import secrets
import stat
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from bridge.bus import open_bus
from bridge.hub import Hub
from bridge.hub_auth import (
    NONCE_HEADER,
    PROOF_HEADER,
    HubAuthError,
    client_headers,
    proof,
    read_secret,
    secret_path,
)


@pytest.fixture
def hub(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Hub]:
    monkeypatch.setenv("TIVA_HIL_STATE_DIR", str(tmp_path / "state"))
    with Hub() as running:
        yield running


def _get(hub: Hub, path: str, headers: dict[str, str] | None = None) -> tuple[int, bytes]:
    conn = http.client.HTTPConnection("127.0.0.1", hub.port, timeout=5)
    try:
        conn.request("GET", path, headers=headers or {})  # the path goes as it is
        response = conn.getresponse()
        return response.status, response.read()
    finally:
        conn.close()


def _handshake(extra: dict[str, str]) -> dict[str, str]:
    key = base64.b64encode(secrets.token_bytes(16)).decode()
    return {
        "Upgrade": "websocket",
        "Connection": "Upgrade",
        "Sec-WebSocket-Key": key,
        "Sec-WebSocket-Version": "13",
        "Sec-WebSocket-Protocol": "can.binary+json.v1",
        **extra,
    }


@pytest.mark.parametrize(
    "path",
    [
        "/../../../../../../../../../../../../../../etc/hostname",
        "/../../../../../../../../etc/passwd",
        "/",
        "/index.html",
        "/%2e%2e/%2e%2e/etc/hostname",
    ],
)
def test_no_file_is_served(hub: Hub, path: str) -> None:
    status, body = _get(hub, path)
    assert status == 404
    hostname = Path("/etc/hostname").read_bytes().strip()
    assert not hostname or hostname not in body
    assert b"root:" not in body


@pytest.mark.parametrize(
    ("headers", "why"),
    [
        ({}, "no valid proof"),
        ({NONCE_HEADER: "abc", PROOF_HEADER: "0" * 64}, "no valid proof"),
        ({NONCE_HEADER: "abc"}, "no valid proof"),
        ({"Origin": "http://evil.example.com"}, "a browser origin"),
    ],
)
def test_a_handshake_without_the_secret_or_from_a_browser_is_refused(
    hub: Hub, headers: dict[str, str], why: str
) -> None:
    if "Origin" in headers:  # even with a valid proof
        headers = {**client_headers(hub.port), **headers}
    status, _ = _get(hub, "/", _handshake(headers))
    assert status == 403
    hub.stop()
    assert hub.refused == {why: 1}


def test_a_replayed_handshake_is_refused(hub: Hub) -> None:
    recorded = _handshake(client_headers(hub.port))
    conn = http.client.HTTPConnection("127.0.0.1", hub.port, timeout=5)
    conn.request("GET", "/", headers=recorded)
    assert conn.getresponse().status == 101  # the genuine one
    conn.close()
    status, _ = _get(hub, "/", recorded)  # the same nonce and proof again
    assert status == 403
    hub.stop()
    assert hub.refused == {"a replayed handshake": 1}


def test_the_stock_remote_client_without_the_secret_is_refused(hub: Hub) -> None:
    with pytest.raises(Exception):  # noqa: B017 (python-can-remote asserts on the status)
        can.Bus(interface="remote", channel=hub.url)
    with open_bus("remote", hub.url) as ours:  # the project's client proves the secret
        ours.send(can.Message(arbitration_id=0x123, data=b"\1", is_extended_id=False))


def test_the_secret_file_is_the_users_alone_and_goes_with_the_hub(hub: Hub) -> None:
    path = secret_path(hub.port)
    mode = stat.S_IMODE(path.stat().st_mode)
    assert mode == 0o600
    assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    assert len(read_secret(hub.port)) * 8 >= 128
    assert path.stat().st_uid == os.getuid()
    hub.stop()
    assert not path.exists()


def test_a_secret_file_others_can_read_is_refused(hub: Hub) -> None:
    path = secret_path(hub.port)
    os.chmod(path, 0o644)
    with pytest.raises(HubAuthError, match=r"has mode 0644, must be 0600"):
        read_secret(hub.port)
    with pytest.raises(can.CanInitializationError, match="must be 0600"):
        open_bus("remote", hub.url)


def test_the_proof_is_bound_to_its_nonce() -> None:
    secret = secrets.token_bytes(32)
    assert proof(secret, "a") != proof(secret, "b")
    assert proof(secret, "a") != proof(secrets.token_bytes(32), "a")


def test_the_hub_proves_itself_and_an_impostor_on_its_port_is_refused(
    hub: Hub, tmp_path: Path
) -> None:
    """A stock python-can-remote server that took a port first (the impostor) answers the
    handshake, but cannot prove the hub's secret: our client refuses it before sending a frame.
    The real hub's 101 carries the proof."""
    import threading

    from can_remote.server import RemoteServer

    from bridge.hub_auth import HUB_PROOF_HEADER, hub_proof, write_secret_file

    conn = http.client.HTTPConnection("127.0.0.1", hub.port, timeout=5)
    headers = _handshake(client_headers(hub.port))
    conn.request("GET", "/", headers=headers)
    response = conn.getresponse()
    assert response.status == 101
    expected = hub_proof(read_secret(hub.port), headers[NONCE_HEADER])
    assert response.getheader(HUB_PROOF_HEADER) == expected
    conn.close()

    impostor = RemoteServer("127.0.0.1", 0, channel="impostor", interface="virtual")
    port = impostor.server_address[1]
    thread = threading.Thread(target=impostor.serve_forever, daemon=True)
    thread.start()
    try:
        # the client finds a secret file for that port (left by a killed hub, or planted)
        write_secret_file(secret_path(port), secrets.token_bytes(32))
        with pytest.raises(can.CanInitializationError, match="did not prove the hub's secret"):
            open_bus("remote", f"ws://127.0.0.1:{port}/")
    finally:
        impostor.shutdown()
        impostor.server_close()
        thread.join(5)
