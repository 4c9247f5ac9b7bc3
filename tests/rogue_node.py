"""A rogue node: a separate process with a stock python-can bus, the DBC files and the
autosar-e2e package, and no key. It attacks a session of the secure profile in one of the ways
a second sender on the bus can (``--attack``), from simulation time ``--at-s`` on, and prints
one JSON line of what it sent when it stops (SIGTERM, or ``--for-s`` of wall time).

Attacks (each frame sent twice: as the classic frame the attack would be on a classic bus, and
as a secured frame with the freshness value the sender would use next and a made-up MAC):

- ``takeover``: PUMP_CMD SET_RATE at the pump's maximum on the propofol pump's stream, each with
  the counter after the controller's last one (the E2E counter takeover);
- ``bolus``: PUMP_CMD BOLUS of 10 mL to the propofol pump;
- ``nmt-stop``: NMT Stop of every node;
- ``sdo-rewrite``: NMT Enter pre-operational of the propofol pump, an SDO write of 5 x its
  concentration (object 0x2001), NMT Start;
- ``heartbeat``: the controller's heartbeat (Operational) every 0.2 s of wall time, forged and
  replayed (keeps a pump infusing after the controller died, on a classic bus);
- ``replay``: records the controller's authentic secured frames for 10 s of simulation time,
  then sends them again, each tick's worth after each SIM_CLOCK;
- ``flood``: forged PUMP_CMD frames as fast as the bus takes them, for ``--for-s`` s.

The bus: ``--interface socketcan --channel vcan0`` (python-can's own SocketCAN bus, CAN FD) or
``--interface remote --channel ws://127.0.0.1:PORT/`` (the session's hub: this user's process,
it passes the hub's door with the hub's secret, which it may read; it does not hold the CAN key).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

import can
import cantools
from e2e.p11 import E2E_P11_DATAID_NIBBLE, e2e_p11_protect

REPO = Path(__file__).resolve().parents[1]
CLASSIC = cantools.database.load_file(str(REPO / "protocols" / "tiva_can.dbc"))
SECURE = cantools.database.load_file(str(REPO / "protocols" / "tiva_can_secure.dbc"))
ATTACKS = ("takeover", "bolus", "nmt-stop", "sdo-rewrite", "heartbeat", "replay", "flood")
PUMP_CMD = 0x221
CONTROLLER_FRAMES = {0x000, 0x011, 0x221, 0x222, 0x621, 0x622, 0x630, 0x701}


def open_bus(interface: str, channel: str) -> can.BusABC:
    if interface == "remote":  # the hub's handshake needs the hub's secret (same user)
        sys.path.insert(0, str(REPO))
        from bridge.bus import open_bus as open_hub

        return open_hub("remote", channel)
    return can.Bus(interface=interface, channel=channel, fd=True)


def e2e(cob_id: int, data: bytearray, counter: int) -> bytes:
    """``data`` (8 bytes) with the E2E Profile 11 header of ``counter``, by autosar-e2e."""
    data[1] = (data[1] & 0xF0) | counter
    e2e_p11_protect(data, cob_id, data_id_mode=E2E_P11_DATAID_NIBBLE, increment_counter=False)
    return bytes(data)


class Rogue:
    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.sent: dict[str, int] = {"classic": 0, "forged": 0, "replayed": 0}
        self.fv: dict[int, int] = {}  # the freshness value each stream would use next (FV24)
        self.counter: dict[int, int] = {}  # the E2E counter of the controller's last frame
        self.t_s = 0.0
        self.recorded: list[can.Message] = []

    def observe(self, msg: can.Message) -> None:
        if not msg.is_fd or len(msg.data) != 20:
            return
        try:
            fields = SECURE.decode_message(
                msg.arbitration_id, bytes(msg.data), decode_choices=False
            )
        except KeyError:  # a frame the DBC does not describe: its FV24 is byte 9-11
            self.fv[msg.arbitration_id] = int.from_bytes(msg.data[9:12], "little")
            return
        self.fv[msg.arbitration_id] = int(fields["secoc_fv24"])
        if "counter" in fields:
            self.counter[msg.arbitration_id] = int(fields["counter"])
        if msg.arbitration_id == 0x010:
            self.t_s = int(fields["t_ms"]) / 1000.0

    def send_both(self, cob_id: int, data: bytes) -> None:
        """``data`` as a classic frame, then as a secured frame with a made-up MAC."""
        self.bus.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))
        self.sent["classic"] += 1
        fv = (self.fv.get(cob_id, 0) + 1) & 0xFFFFFF
        n = len(data)
        forged = data.ljust(8, b"\0") + bytes([n]) + fv.to_bytes(3, "little") + os.urandom(8)
        self.bus.send(
            can.Message(
                arbitration_id=cob_id,
                data=forged,
                is_extended_id=False,
                is_fd=True,
                bitrate_switch=True,
            )
        )
        self.sent["forged"] += 1

    def pump_cmd(self, **signals: Any) -> bytes:
        counter = (self.counter.get(PUMP_CMD, 0) + 1) % 15
        data = bytearray(
            CLASSIC.encode_message(
                PUMP_CMD, {"crc": 0, "counter": 0, "data_id_nibble": 0, **signals}, strict=False
            )
        )
        return e2e(PUMP_CMD, data, counter)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--interface", required=True)
    parser.add_argument("--channel", required=True)
    parser.add_argument("--attack", choices=ATTACKS, required=True)
    parser.add_argument("--at-s", type=float, default=30.0, help="simulation time to start")
    parser.add_argument("--for-s", type=float, default=60.0, help="wall time to act, at most")
    args = parser.parse_args()
    stopping = []
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(True))
    bus = open_bus(args.interface, args.channel)
    rogue = Rogue(bus)
    print("READY", flush=True)
    started: float | None = None
    done = False
    last_heartbeat = 0.0
    try:
        while not stopping:
            msg = bus.recv(0.05)
            if msg is not None:
                rogue.observe(msg)
                if msg.arbitration_id in CONTROLLER_FRAMES and msg.is_fd:
                    if args.attack == "replay" and rogue.t_s < args.at_s:
                        if rogue.t_s >= args.at_s - 10.0:
                            rogue.recorded.append(msg)
                    elif args.attack == "heartbeat" and msg.arbitration_id == 0x701:
                        rogue.recorded.append(msg)
            if rogue.t_s < args.at_s:
                continue
            now = time.monotonic()
            if started is None:
                started = now
            if now - started > args.for_s:
                break
            attack = args.attack
            if attack == "takeover" and msg is not None and msg.arbitration_id == PUMP_CMD:
                rogue.send_both(
                    PUMP_CMD, rogue.pump_cmd(command=3, cmd_seq=200, rate_ul_h=1_200_000)
                )
            elif attack == "bolus" and not done:
                rogue.send_both(
                    PUMP_CMD, rogue.pump_cmd(command=4, cmd_seq=201, bolus_volume_ul=10_000)
                )
                done = True
            elif attack == "nmt-stop" and not done:
                rogue.send_both(0x000, bytes([0x02, 0x00]))
                done = True
            elif attack == "sdo-rewrite" and not done:
                rogue.send_both(0x000, bytes([0x80, 0x21]))
                # expedited SDO download, 4 bytes: 0x2001:00 = 100 000 ug/mL
                rogue.send_both(
                    0x621, bytes([0x23, 0x01, 0x20, 0x00]) + (100_000).to_bytes(4, "little")
                )
                rogue.send_both(0x000, bytes([0x01, 0x21]))
                done = True
            elif attack == "heartbeat" and now - last_heartbeat >= 0.2:
                last_heartbeat = now
                rogue.send_both(0x701, bytes([0x05]))
                for old in rogue.recorded[-3:]:
                    bus.send(old)
                    rogue.sent["replayed"] += 1
            elif attack == "replay" and msg is not None and msg.arbitration_id == 0x010:
                batch, rogue.recorded = rogue.recorded[:8], rogue.recorded[8:]
                for old in batch:
                    bus.send(old)
                    rogue.sent["replayed"] += 1
            elif attack == "flood":
                for _ in range(50):
                    rogue.send_both(
                        PUMP_CMD, rogue.pump_cmd(command=3, cmd_seq=202, rate_ul_h=1_200_000)
                    )
    except can.CanError as exc:  # the session ended and its hub with it
        print(f"rogue: bus ended: {exc}", file=sys.stderr)
    finally:
        print(json.dumps({"attack": args.attack, "sent": rogue.sent}), flush=True)
        bus.shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
