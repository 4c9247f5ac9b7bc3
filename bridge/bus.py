"""Open the session's CAN bus from standard python-can configuration.

Resolution (first that sets the interface wins; python-can's own :func:`can.util.load_config`
merges the sources key by key in this order):

1. explicit arguments (``--interface``, ``--channel``, ``--bitrate`` of every tool);
2. ``can.rc``, then the environment: ``CAN_INTERFACE``, ``CAN_CHANNEL``, ``CAN_BITRATE`` and
   ``CAN_CONFIG`` (a JSON object of any bus arguments);
3. the configuration files ``~/can.conf``, ``/etc/can.conf``, ``~/.can``, ``~/.canrc``
   (section ``[default]``);
4. the default: ``socketcan`` on ``vcan0`` when that interface exists, is up and the kernel
   has ``AF_CAN`` sockets; otherwise the embedded hub, python-can's ``remote`` interface on
   ``ws://127.0.0.1:54701/`` (:data:`bridge.hub.DEFAULT_HUB_PORT`). If no hub listens there,
   :func:`open_bus` starts one in a thread of this process and the returned bus owns it: the hub
   stops when that bus shuts down, so the process that opened the bus first must close it last.
   A session that runs several processes should rather start a
   :class:`bridge.processes.hub.HubProcess` itself and give every process its ``--interface remote
   --channel ws://127.0.0.1:PORT/``.

Bus traffic stays on this machine: a ``remote`` or ``socketcand`` host that is not a loopback
address, and ``udp_multicast``, are refused before anything is sent.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import errno
import hmac
import http.client
import logging
import secrets
import socket
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import can
from can.util import load_config, load_environment_config, load_file_config
from can_remote.client import RemoteBus, RemoteClientProtocol
from can_remote.websocket import BINARY as _WS_BINARY
from can_remote.websocket import WebSocket, WebsocketClosed, get_accept_key

from bridge.hub import (
    DEFAULT_HUB_PORT,
    HUB_HOST,
    Hub,
    HubStartError,
    NonLoopbackHostError,
    binary_payload,
    buffer_websocket,
    hub_url,
    is_accepting,
    is_binary_message,
    masked_frame,
    message_from_binary,
    require_loopback,
    sending_together,
)
from bridge.hub_auth import (
    HUB_PROOF_HEADER,
    NONCE_HEADER,
    HubAuthError,
    client_headers,
    hub_proof,
    read_secret,
)

logger = logging.getLogger(__name__)

#: python-can-remote's binary sub-protocol (frames as they are, no JSON)
_WS_BINARY_PROTOCOL = "can.binary+json.v1"

#: SocketCAN channel of the default bus
DEFAULT_SOCKETCAN_CHANNEL = "vcan0"
#: where Linux lists network interfaces
SYS_CLASS_NET = Path("/sys/class/net")
#: classic CAN (PROTOCOL.md section 1: nominal 500 kbit/s)
NOMINAL_BITRATE_BIT_S = 500_000
MAX_BITRATE_BIT_S = 1_000_000

_IFF_UP = 0x1

# interface names as python-can spells them
_REMOTE = "remote"
_SOCKETCAN = "socketcan"
_SOCKETCAND = "socketcand"
_UDP_MULTICAST = "udp_multicast"


@dataclass(frozen=True)
class BusChoice:
    """A resolved bus configuration and why it was chosen.

    Attributes
    ----------
    interface
        python-can interface name (``socketcan``, ``virtual``, ``remote``, ...).
    channel
        Channel for that interface; ``None`` with ``remote`` means the embedded default hub.
    kwargs
        Further bus arguments (e.g. ``bitrate`` in bit/s).
    reason
        Human-readable origin of the choice, for the log.
    """

    interface: str
    channel: str | None
    kwargs: Mapping[str, Any] = field(default_factory=dict)
    reason: str = ""

    @property
    def embedded_hub(self) -> bool:
        """Whether this is the embedded default hub (joined or started by :func:`open_bus`)."""
        return self.interface == _REMOTE and self.channel is None


def socketcan_status(
    channel: str = DEFAULT_SOCKETCAN_CHANNEL, sys_class_net: Path | None = None
) -> tuple[bool, str]:
    """Whether SocketCAN ``channel`` is usable here, and why (or why not).

    Usable means: ``sys_class_net/channel`` (default :data:`SYS_CLASS_NET`) exists, is
    administratively up (``IFF_UP`` in its ``flags``; a vcan device that is up reports
    ``operstate`` ``unknown``, never ``up``, and ``down`` when it is down), and the kernel
    creates ``AF_CAN`` raw sockets. Never raises.
    """
    device = (SYS_CLASS_NET if sys_class_net is None else sys_class_net) / channel
    if not device.is_dir():
        return False, f"{device} does not exist"
    try:
        operstate = (device / "operstate").read_text().strip()
        flags = int((device / "flags").read_text().strip(), 16)
    except (OSError, ValueError) as exc:
        return False, f"cannot read the state of {device}: {exc}"
    if operstate == "down" or not flags & _IFF_UP:
        return False, f"{channel} is down (operstate {operstate}, flags {flags:#x})"
    af_can = getattr(socket, "AF_CAN", None)
    if af_can is None:
        return False, "this Python has no socket.AF_CAN"
    try:
        socket.socket(af_can, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as exc:
        return False, f"the kernel refuses AF_CAN sockets ({exc})"
    return True, f"{channel} is up (operstate {operstate}) and AF_CAN works"


def _origin(key: str, given: Mapping[str, Any]) -> str | None:
    """The first configuration source, in load_config's order, that sets ``key``; else None."""
    aliases = ("interface", "bustype") if key == "interface" else (key,)
    sources: tuple[tuple[str, Any], ...] = (
        ("arguments", lambda: given),
        ("can.rc", lambda: can.rc),
        (
            "environment (CAN_INTERFACE, CAN_CHANNEL, CAN_BITRATE, CAN_CONFIG)",
            load_environment_config,
        ),
        (f"configuration file ({', '.join(can.util.CONFIG_FILES)})", load_file_config),
    )
    for name, load in sources:
        values = load()
        if any(values.get(alias) for alias in aliases):
            return name
    return None


def _remote_host(channel: str) -> str:
    url = urlparse(channel if "://" in channel else f"ws://{channel}")
    return url.hostname or ""


def check_loopback_only(choice: BusChoice) -> None:
    """Refuse a configuration that would send bus traffic off this machine.

    Raises
    ------
    bridge.hub.NonLoopbackHostError
        For a ``remote`` channel or ``socketcand`` host that is not a loopback address, and
        for ``udp_multicast``.
    """
    if choice.interface == _REMOTE and choice.channel is not None:
        require_loopback(_remote_host(choice.channel), f"channel (remote host of {choice.channel})")
    elif choice.interface == _SOCKETCAND:
        require_loopback(str(choice.kwargs.get("host", "")), "host (socketcand)")
    elif choice.interface == _UDP_MULTICAST:
        raise NonLoopbackHostError(
            f"interface: {_UDP_MULTICAST!r} sends to a multicast group off the loopback "
            "interface; use the embedded hub (interface 'remote' on 127.0.0.1) instead"
        )


def resolve_bus(
    interface: str | None = None, channel: str | None = None, **kwargs: Any
) -> BusChoice:
    """Resolve the bus configuration without opening anything (see the module docstring).

    ``None`` arguments count as not given. Raises ``can.CanInterfaceNotImplementedError`` for
    an unknown interface name and :class:`bridge.hub.NonLoopbackHostError` for off-machine
    traffic.
    """
    given: dict[str, Any] = {key: value for key, value in kwargs.items() if value is not None}
    if interface is not None:
        given["interface"] = interface
    if channel is not None:
        given["channel"] = channel
    origin = _origin("interface", given)
    if origin is None:
        # nothing names an interface: the default, with any other configured keys merged
        channel_origin = _origin("channel", given)
        configured = dict(load_config(config={**given, "interface": _SOCKETCAN}))
        vcan = str(configured.pop("channel") or DEFAULT_SOCKETCAN_CHANNEL)
        configured.pop("interface")
        usable, why = socketcan_status(vcan)
        if usable:
            return BusChoice(_SOCKETCAN, vcan, configured, f"no interface configured; {why}")
        ignored = f" (channel {vcan!r} from {channel_origin} ignored)" if channel_origin else ""
        choice = BusChoice(
            _REMOTE,
            None,
            configured,
            f"no interface configured and no SocketCAN: {why}; embedded hub on "
            f"{hub_url(DEFAULT_HUB_PORT)}{ignored}",
        )
        check_loopback_only(choice)
        return choice
    config = dict(load_config(config=given))
    chosen_interface = str(config.pop("interface"))
    chosen_channel = config.pop("channel")
    channel_origin = _origin("channel", given)
    if chosen_interface == _REMOTE and chosen_channel is None:
        choice = BusChoice(
            _REMOTE,
            None,
            config,
            f"interface 'remote' from {origin} without a channel; "
            f"embedded hub on {hub_url(DEFAULT_HUB_PORT)}",
        )
    else:
        choice = BusChoice(
            chosen_interface,
            None if chosen_channel is None else str(chosen_channel),
            config,
            f"interface from {origin}, channel from {channel_origin or 'nowhere'}",
        )
    check_loopback_only(choice)
    return choice


class _ProvenWebSocket(WebSocket):  # type: ignore[misc]
    """python-can-remote's client WebSocket, whose handshake also checks the hub's proof of the
    secret (:func:`bridge.hub_auth.hub_proof`): a process that took the hub's port first gets
    no frame of ours."""

    def connect(
        self, protocols: list[str], headers: dict[str, str] | None = None, ssl_context: Any = None
    ) -> None:
        url = urlparse(self.url)
        port = url.port or DEFAULT_HUB_PORT
        headers = {**(headers or {}), **client_headers(port)}
        key = base64.b64encode(secrets.token_bytes(16)).decode()
        headers.update(
            {
                "Upgrade": "WebSocket",
                "Connection": "Upgrade",
                "Sec-WebSocket-Key": key,
                "Sec-WebSocket-Version": "13",
                "Sec-WebSocket-Protocol": ",".join(protocols),
            }
        )
        conn = http.client.HTTPConnection(url.netloc)
        conn.request("GET", url.path or "/", headers=headers)
        response = conn.getresponse()
        if response.status != 101:
            conn.close()
            raise can.CanInitializationError(
                f"channel: the hub at {self.url} refused the handshake ({response.status} "
                f"{response.reason})"
            )
        expected = hub_proof(read_secret(port), headers[NONCE_HEADER])
        given = response.getheader(HUB_PROOF_HEADER) or ""
        if not hmac.compare_digest(given, expected):
            conn.close()
            raise HubAuthError(
                f"hub: the server at {self.url} did not prove the hub's secret: another process "
                "holds that port (an impostor, or a hub of another user)"
            )
        if response.getheader("Sec-WebSocket-Accept") != get_accept_key(key):
            conn.close()
            raise can.CanInitializationError(f"channel: {self.url} is no WebSocket server")
        self.protocol = response.getheader("Sec-WebSocket-Protocol")
        if self.protocol not in protocols:
            conn.close()
            raise can.CanInitializationError(
                f"channel: {self.url} speaks {self.protocol!r}, not one of {protocols}"
            )
        self.socket = conn.sock


class HubBus(RemoteBus):  # type: ignore[misc]
    """python-can's ``remote`` client, made to behave like the other python-can buses.

    Differences from ``can_remote.RemoteBus``: :meth:`recv` applies :meth:`set_filters`
    (``RemoteBus`` overrides ``recv`` and skips filtering); a lost hub connection is a
    ``can.CanOperationError`` on ``recv``/``send`` and does not make :meth:`shutdown` raise; the
    bus may own the embedded hub it was opened on and stops it in :meth:`shutdown`.

    Speed (same frames on the wire): a read takes every frame the kernel holds at once
    (:class:`bridge.hub.BufferedSocket`), and :meth:`sending_together` sends a burst of frames
    with one system call.
    """

    def __init__(self, channel: str, owned_hub: Hub | None = None, **config: Any) -> None:
        require_loopback(_remote_host(channel), f"channel (remote host of {channel})")
        self._owned_hub = owned_hub
        url = channel if "://" in channel else "ws://" + channel
        try:
            # RemoteBus's connection, both sides proving the hub's secret (bridge.hub_auth)
            websocket = _ProvenWebSocket(url, [_WS_BINARY_PROTOCOL, "can.json.v1"])
            self.remote_protocol = RemoteClientProtocol(config, websocket)
        except HubAuthError as exc:
            self._is_shutdown = True  # nothing to shut down; keeps BusABC.__del__ quiet
            raise can.CanInitializationError(
                f"channel: no hub accepts connections at {channel} for this user ({exc})"
            ) from exc
        except (OSError, AssertionError, can.CanError) as exc:
            self._is_shutdown = True
            raise can.CanInitializationError(
                f"channel: no hub accepts connections at {channel} ({exc!r}); start one with "
                "`python -m bridge.processes.hub --port PORT`"
            ) from exc
        self.socket = websocket.socket
        self.channel_info = self.remote_protocol.channel_info
        self.channel = channel
        can.BusABC.__init__(self, channel)
        self._buffered = buffer_websocket(self.remote_protocol._ws)

    recv = can.BusABC.recv

    def sending_together(self) -> contextlib.AbstractContextManager[None]:
        """A block whose frames (of this thread) go to the hub together when it ends: one
        system call and one wake-up of the hub for a burst, instead of one per frame. The
        frames and their order on the bus are the same; a lost connection is a
        ``can.CanOperationError`` at the end of the block."""
        return self._together()

    @contextlib.contextmanager
    def _together(self) -> Iterator[None]:
        try:
            with sending_together():
                yield
        except OSError as exc:
            raise can.CanOperationError(f"hub {self.channel}: connection lost ({exc})") from exc

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        websocket = self.remote_protocol._ws
        try:
            if not websocket.wait(timeout):
                return None, False
            frame = websocket.read_frame()
            if is_binary_message(*frame):  # a CAN message: decoded here, in one step
                return message_from_binary(frame[1]), False
            self._buffered.unread_frame(frame)  # anything else: python-can-remote's way
            event = self.remote_protocol.recv(0.0)
        except (WebsocketClosed, OSError) as exc:
            raise can.CanOperationError(f"hub {self.channel}: connection lost ({exc})") from exc
        return (event if isinstance(event, can.Message) else None), False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send ``msg`` (the bytes python-can-remote's ``send`` writes, made in one step)."""
        if not self.remote_protocol._use_binary:  # a hub that offered only can.json.v1
            try:
                super().send(msg, timeout)
            except OSError as exc:
                raise can.CanOperationError(f"hub {self.channel}: connection lost ({exc})") from exc
            return
        websocket = self.remote_protocol._ws
        frame = masked_frame(_WS_BINARY, binary_payload(msg))
        try:
            with websocket._send_lock:
                if websocket.closed:
                    raise OSError(errno.ENOTCONN, "the WebSocket is closed")
                self._buffered.sendall(frame)
        except OSError as exc:
            raise can.CanOperationError(f"hub {self.channel}: connection lost ({exc})") from exc

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        try:
            super().shutdown()
        except (OSError, WebsocketClosed) as exc:
            logger.debug("hub %s: connection already gone at shutdown (%s)", self.channel, exc)
            self.socket.close()
            can.BusABC.shutdown(self)
        finally:
            if self._owned_hub is not None:
                self._owned_hub.stop()


def _open_embedded_hub(kwargs: Mapping[str, Any]) -> HubBus:
    """Join the default hub, or start it in this process when none listens."""
    url = hub_url(DEFAULT_HUB_PORT)
    if is_accepting(DEFAULT_HUB_PORT):
        logger.info("CAN bus: joining the embedded hub already serving %s", url)
        return HubBus(url, **kwargs)
    hub = Hub(port=DEFAULT_HUB_PORT)
    try:
        hub.start()
    except HubStartError as exc:
        if isinstance(exc.__cause__, OSError) and exc.__cause__.errno == errno.EADDRINUSE:
            logger.info("CAN bus: another process started the hub first; joining %s", url)
            return HubBus(url, **kwargs)
        raise
    logger.info("CAN bus: started the embedded hub %s, owned by this bus", url)
    try:
        return HubBus(url, owned_hub=hub, **kwargs)
    except BaseException:
        hub.stop()
        raise


def open_bus(interface: str | None = None, channel: str | None = None, **kwargs: Any) -> can.BusABC:
    """Open the CAN bus resolved by :func:`resolve_bus`; shut it down (or use ``with``) after.

    Parameters
    ----------
    interface, channel
        python-can interface and channel; ``None`` = from the environment, files or default.
    **kwargs
        Further bus arguments, e.g. ``bitrate`` (bit/s), ``receive_own_messages``,
        ``can_filters``; ``None`` values count as not given. ``fd=True`` (the secure profile,
        :mod:`bridge.secure_bus`) opens a hardware interface (SocketCAN) for CAN FD frames.

    Raises
    ------
    can.CanInitializationError
        If the bus cannot be opened (e.g. no hub accepts connections on a ``remote`` channel).
    bridge.hub.NonLoopbackHostError
        For a configuration that would send traffic off this machine.
    """
    fd = bool(kwargs.pop("fd", False))
    choice = resolve_bus(interface, channel, **kwargs)
    logger.info(
        "CAN bus: interface %s, channel %s (%s)",
        choice.interface,
        choice.channel or hub_url(DEFAULT_HUB_PORT),
        choice.reason,
    )
    if choice.embedded_hub:
        return _open_embedded_hub(choice.kwargs)
    if choice.interface == _REMOTE:
        assert choice.channel is not None
        return HubBus(choice.channel, **choice.kwargs)
    if fd:  # the hub carries CAN FD frames as they are; a hardware interface must be told
        return can.Bus(interface=choice.interface, channel=choice.channel, fd=True, **choice.kwargs)
    return can.Bus(interface=choice.interface, channel=choice.channel, **choice.kwargs)


def _bitrate(text: str) -> int:
    try:
        bitrate = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"bitrate: {text!r} is not an integer bit/s") from None
    if not 0 < bitrate <= MAX_BITRATE_BIT_S:
        raise argparse.ArgumentTypeError(
            f"bitrate: {bitrate} bit/s is outside 1..{MAX_BITRATE_BIT_S} bit/s (classic CAN)"
        )
    return bitrate


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--interface``, ``--channel`` and ``--bitrate`` (python-can's names) to a tool."""
    group = parser.add_argument_group(
        "CAN bus",
        "Unset options come from CAN_INTERFACE, CAN_CHANNEL, CAN_BITRATE, CAN_CONFIG, then "
        f"~/can.conf, then the default: socketcan on {DEFAULT_SOCKETCAN_CHANNEL} if it is up, "
        f"else the embedded hub on {HUB_HOST}:{DEFAULT_HUB_PORT}.",
    )
    group.add_argument(
        "--interface",
        choices=sorted(can.VALID_INTERFACES),
        default=None,
        metavar="NAME",
        help="python-can interface (e.g. socketcan, virtual, remote)",
    )
    group.add_argument(
        "--channel",
        default=None,
        help="channel of that interface (e.g. vcan0, or ws://127.0.0.1:PORT/ for remote)",
    )
    group.add_argument(
        "--bitrate",
        type=_bitrate,
        default=None,
        metavar="BIT_S",
        help=f"bit rate in bit/s (nominal {NOMINAL_BITRATE_BIT_S})",
    )


def open_bus_from_args(args: argparse.Namespace, **kwargs: Any) -> can.BusABC:
    """:func:`open_bus` with the options added by :func:`add_bus_arguments` (CAN FD under the
    secure profile of :func:`bridge.secure_bus.add_secure_arguments`)."""
    fd = getattr(args, "can_profile", None) == "secure"
    return open_bus(args.interface, args.channel, bitrate=args.bitrate, fd=fd, **kwargs)
