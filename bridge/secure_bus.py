"""The secure profile on any python-can bus (PROTOCOL.md section 9): a wrapper that secures
every frame a process sends and lets through only the authentic frames it receives.

``--can-profile secure`` (the default of every tool) wraps the process's bus in a
:class:`SecureBus` keyed from ``--key-file`` (a 0600 file of this user, 128 bits in hex; the
session makes one per session, ``tiva-hil keygen`` one for a bench); ``--can-profile classic``
leaves the bus as it is (classic CAN 2.0 hardware: any node on the bus can then command the
pumps, see the README).

Sending: every 11-bit data frame becomes a secured CAN FD frame
(:func:`protocols.secoc.secure_frame`, the next freshness value of its COB-ID). Receiving: a
secured frame that verifies is handed up as the classic frame it carries, so everything above
(E2E, the codec, canopen) sees TIVA-CAN v1 unchanged; any other 11-bit data frame (a classic
frame, a bad MAC, a replay) is dropped before E2E, counted by reason and COB-ID
(:meth:`SecureBus.report`), logged (the first of each COB-ID and reason, then a count at most
once a second), and, in a process that hosts devices (``emcy_nodes``), reported on the bus by a
security EMCY 0xFF20 of the addressed node, at most one per node per second of wall time.
Error, remote and 29-bit frames pass as they are (the node counts them as unsupported)."""

from __future__ import annotations

import argparse
import contextlib
import logging
import secrets
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Final

import can

from bridge.hub_auth import HubAuthError, read_secret_file, state_folder, write_secret_file
from protocols.errors import TivaHilError
from protocols.frames import Emcy, EmcyCode, ErrorRegister, SimClock
from protocols.ids import COB_NMT, COB_SIM_CLOCK, RPDO1_BASE, SDO_RX_BASE, emcy_cob_id
from protocols.secoc import (
    KEY_BYTES,
    REASON_CODES,
    SECURITY_EMCY,
    SecOcKey,
    SecOcReceiver,
    SecOcSender,
    SecOcStatus,
)

__all__ = [
    "CLASSIC",
    "SECURE",
    "SecureBus",
    "add_secure_arguments",
    "create_key_file",
    "default_key_path",
    "read_key_file",
    "security_report",
    "wrap_secure",
]

CLASSIC: Final = "classic"
SECURE: Final = "secure"
#: at most one security EMCY per node, and one count line in the log, per this many s of wall time
EMCY_INTERVAL_S: Final = 1.0

logger = logging.getLogger(__name__)


class KeyFileError(TivaHilError, PermissionError):
    """A key file that is missing, readable by others, or not a 128-bit key (names the file)."""


def default_key_path() -> Path:
    """The bench's key file when ``--key-file`` is not given: ``tiva-can.key`` beside the hub
    secrets (:func:`bridge.hub_auth.state_folder`)."""
    return state_folder() / "tiva-can.key"


def create_key_file(path: Path) -> bytes:
    """A new random 128-bit key, written to ``path`` (mode 0600; replaces a file there)."""
    key = secrets.token_bytes(KEY_BYTES)
    write_secret_file(path, key)
    return key


def read_key_file(path: Path) -> bytes:
    """The key in ``path``; :class:`KeyFileError` names the file and what is wrong."""
    try:
        key = read_secret_file(
            path, "key-file", " (make one with `tiva-hil keygen --key-file PATH`)"
        )
    except HubAuthError as exc:
        raise KeyFileError(str(exc)) from None
    if len(key) != KEY_BYTES:
        raise KeyFileError(f"key-file: {path} holds {len(key)} bytes, must be {KEY_BYTES}")
    return key


def _pump_or_sdo_target(cob_id: int, data: bytes) -> int | None:
    """The node a refused frame was addressed to, if its identifier says so."""
    if cob_id == COB_NMT:
        return data[1] if len(data) >= 2 and data[1] else None
    for base in (RPDO1_BASE, SDO_RX_BASE):
        if base < cob_id <= base + 0x7F:
            return cob_id - base
    return None


class SecureBus(can.BusABC):  # type: ignore[misc]
    """``bus`` under the secure profile (see the module docstring). Shutting it down shuts
    ``bus`` down.

    Parameters
    ----------
    bus
        The bus to wrap.
    key
        The session's 128-bit key.
    name
        For the log.
    emcy_nodes
        The device nodes this process hosts, that report refused frames by security EMCY; the
        first reports what is addressed to no one of them. Empty: no EMCY (the controller).
    on_wire
        Called with every message as the wire carries it, sent or received (a recorder).
    wall_clock
        Monotonic seconds, for the rate limits.
    """

    def __init__(
        self,
        bus: can.BusABC,
        key: bytes,
        name: str = "bus",
        emcy_nodes: Sequence[int] = (),
        on_wire: Callable[[can.Message], None] | None = None,
        wall_clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._bus = bus
        self.name = name
        secoc_key = SecOcKey(key)
        self._sender = SecOcSender(secoc_key)
        self._receiver = SecOcReceiver(secoc_key)
        self._lock = threading.Lock()
        self._emcy_nodes = tuple(emcy_nodes)
        self._on_wire = on_wire
        self._wall = wall_clock
        self.sim_t_s = 0.0
        #: refused frames by reason, and by (COB-ID, reason)
        self.refused: Counter[str] = Counter()
        self.refused_by_cob: Counter[tuple[int, str]] = Counter()
        self.first_refusal: dict[str, Any] | None = None
        self.accepted = 0
        self.emcy_sent = 0
        self._emcy_due: dict[int, tuple[float, int]] = {}  # node -> (last sent, refusals since)
        self._logged_at = -EMCY_INTERVAL_S
        self._unlogged = 0
        self.channel_info = f"secure {getattr(bus, 'channel_info', bus)}"
        super().__init__(channel=self.channel_info)

    # ---------------------------------------------------------------- python-can interface

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            self._bus.send(msg, timeout)
            return
        cob_id = msg.arbitration_id
        if cob_id == COB_SIM_CLOCK:
            self._clock(bytes(msg.data))
        with self._lock:
            data = self._sender.secure(cob_id, bytes(msg.data))
        secured = can.Message(
            arbitration_id=cob_id,
            is_extended_id=False,
            is_fd=True,
            bitrate_switch=True,
            data=data,
            timestamp=msg.timestamp,
        )
        self._bus.send(secured, timeout)
        if self._on_wire is not None:
            self._on_wire(secured)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        # the inner bus's own receive step and filters, without a second BusABC.recv loop
        msg, filtered = self._bus._recv_internal(timeout)
        if msg is None or not (filtered or self._bus._matches_filters(msg)):
            return None, False
        if self._on_wire is not None:
            self._on_wire(msg)
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return msg, False
        cob_id = msg.arbitration_id
        with self._lock:
            verified = self._receiver.verify(cob_id, bytes(msg.data), msg.is_fd)
        if verified.data is None:
            self._refuse(cob_id, verified.status, bytes(msg.data))
            return None, False  # BusABC.recv waits on for the rest of its timeout
        self.accepted += 1
        if cob_id == COB_SIM_CLOCK:
            self._clock(verified.data)
        # the classic frame, in the message the inner bus made for us (the wire tap is done)
        msg.data = bytearray(verified.data)
        msg.dlc = len(verified.data)
        msg.is_fd = msg.bitrate_switch = False
        return msg, False

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        if self.refused:
            logger.warning(
                "%s: secure profile refused %d frames: %s",
                self.name,
                sum(self.refused.values()),
                dict(self.refused),
            )
        self._bus.shutdown()
        super().shutdown()

    def __getattr__(self, name: str) -> Any:  # e.g. HubBus.sending_together
        return getattr(self._bus, name)

    # ---------------------------------------------------------------- refusals

    def _clock(self, data: bytes) -> None:
        if len(data) == 8:
            with contextlib.suppress(ValueError):
                self.sim_t_s = SimClock.decode(COB_SIM_CLOCK, data).t_s

    def _refuse(self, cob_id: int, status: SecOcStatus, data: bytes) -> None:
        reason = status.value
        self.refused[reason] += 1
        self.refused_by_cob[(cob_id, reason)] += 1
        now = self._wall()
        if self.first_refusal is None:
            self.first_refusal = {
                "t_s": self.sim_t_s,
                "cob_id": f"0x{cob_id:03X}",
                "reason": reason,
            }
        if self.refused_by_cob[(cob_id, reason)] == 1:
            logger.warning(
                "%s: t = %g s: refused a frame on 0x%03X: %s (secure profile; counted, E2E "
                "state untouched)",
                self.name,
                self.sim_t_s,
                cob_id,
                reason,
            )
        else:
            self._unlogged += 1
            if now - self._logged_at >= EMCY_INTERVAL_S:
                logger.warning(
                    "%s: t = %g s: %d more refused frames (%d in all)",
                    self.name,
                    self.sim_t_s,
                    self._unlogged,
                    sum(self.refused.values()),
                )
                self._unlogged = 0
        if now - self._logged_at >= EMCY_INTERVAL_S:
            self._logged_at = now
        if self._emcy_nodes:
            target = _pump_or_sdo_target(cob_id, data)
            node = target if target in self._emcy_nodes else self._emcy_nodes[0]
            self._emcy(node, cob_id, status, now)

    def _emcy(self, node: int, cob_id: int, status: SecOcStatus, now: float) -> None:
        last, since = self._emcy_due.get(node, (-EMCY_INTERVAL_S, 0))
        since += 1
        if now - last < EMCY_INTERVAL_S:
            self._emcy_due[node] = (last, since)
            return
        self._emcy_due[node] = (now, 0)
        manufacturer = SECURITY_EMCY.pack(cob_id, REASON_CODES[status], min(since, 0xFFFF))
        frame = Emcy(
            node,
            EmcyCode.SECURITY_REFUSED,
            ErrorRegister.COMMUNICATION | ErrorRegister.MANUFACTURER,
            manufacturer.ljust(5, b"\0"),
        )
        try:
            self.send(
                can.Message(
                    arbitration_id=emcy_cob_id(node), data=frame.encode(), is_extended_id=False
                )
            )
            self.emcy_sent += 1
        except can.CanError as exc:
            logger.warning("%s: security EMCY of 0x%02X not sent: %s", self.name, node, exc)

    def report(self) -> dict[str, Any]:
        """What the profile did, for the process's summary."""
        return {
            "profile": SECURE,
            "accepted": self.accepted,
            "refused": sum(self.refused.values()),
            "refused_by_reason": dict(self.refused),
            "refused_by_cob_id": {
                f"0x{cob:03X} {reason}": n
                for (cob, reason), n in sorted(self.refused_by_cob.items())
            },
            "first_refusal": self.first_refusal,
            "security_emcy_sent": self.emcy_sent,
        }


def security_report(bus: can.BusABC) -> dict[str, Any]:
    """The secure profile's report of ``bus`` (or of the bus it wraps), or the classic one."""
    report = getattr(bus, "report", None)
    if callable(report):
        return dict(report())
    return {"profile": CLASSIC}


def add_secure_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group(
        "secure profile",
        "TIVA-CAN's secure profile (PROTOCOL.md section 9): every frame authenticated on CAN FD",
    )
    group.add_argument(
        "--can-profile",
        choices=(SECURE, CLASSIC),
        default=SECURE,
        help="secure (default: CAN FD, every frame authenticated with the key of --key-file) "
        "or classic (CAN 2.0, no authentication: any node on the bus can command the pumps)",
    )
    group.add_argument(
        "--key-file",
        type=Path,
        default=None,
        metavar="PATH",
        help=f"the 128-bit key, hex, in a file of mode 0600 (default {default_key_path()}; "
        "`tiva-hil keygen` makes one)",
    )


def wrap_secure(
    bus: can.BusABC,
    args: argparse.Namespace,
    name: str,
    emcy_nodes: Sequence[int] = (),
    on_wire: Callable[[can.Message], None] | None = None,
) -> can.BusABC:
    """``bus`` under the profile of ``args`` (:func:`add_secure_arguments`). Raises
    :class:`KeyFileError` for the secure profile without a usable key (``bus`` is then shut
    down)."""
    if args.can_profile == CLASSIC:
        logger.warning("%s: classic profile: frames are not authenticated", name)
        return bus
    try:
        key = read_key_file(args.key_file or default_key_path())
    except KeyFileError:
        bus.shutdown()
        raise
    return SecureBus(bus, key, name, emcy_nodes, on_wire)
