"""``tiva-hil replay SESSION/bus.log --out session.rrd``: rebuild a rerun recording from a CAN log.

What a user does with a log captured on a real bench: every frame is read with python-can
(``can.LogReader``: candump ``.log`` and the other formats python-can reads), checked by an E2E
receiver per stream (``protocols.E2EReceiver``, one per COB-ID) and decoded with
``protocols.decode``. The simulation time is the latest SIM_CLOCK (0 before the first one), the
wall time the log's timestamps. Logged (entity paths of :mod:`bridge.recording`): the monitor's
BIS, SQI and validity, each pump's reported rate (PUMP_STATUS), state, alarm bits, volume
infused and syringe remaining (PUMP_VOLUME), and the commanded rate (PUMP_CMD: SET_RATE, and the
rate in force on KEEPALIVE). EMCY, NMT, boot-ups, pump commands other than SET_RATE/KEEPALIVE and
alarm changes become events. So that the viewer's Clinician tab (the blueprint of live
sessions, :func:`bridge.recording.default_blueprint`) shows the replay too, the monitor's BIS is
also logged as the measured BIS (``bis/measured``, on the ticks the monitor marks it valid),
with the BIS guide lines, and the commanded rates in mg/s and ug/s (``rates/<drug>/commanded_*``)
through each pump's concentration: the one the controller read from the pump over SDO (object
0x2001, in the log), else the protocol's default. (No CAN frame carries the patient's
concentrations: that view stays empty.) A frame that does not pass (E2E drop, decode error, unknown
COB-ID, error or remote frame, unreadable log line) becomes a WARN event on ``events/replay``
naming the COB-ID and the error, and the replay goes on; E2E repeats are ignored as receivers
ignore them, SDO frames (the canopen package's) are counted only.

The output has its own recording id (derived from the output path) and the session's
application id and blueprint, so the viewer shows it beside the live recording.
"""

from __future__ import annotations

import argparse
import io
import sys
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import can
from tqdm import tqdm

from bridge.recording import (
    BIS_GUIDE_LINES,
    Paths,
    RecordingOptions,
    SessionRecorder,
    pump_paths,
)
from controllers.supervisor import ControllerStep
from patient_emulator.emulator_core import EmulatorRecord
from protocols import (
    BisFlags,
    BisProc1,
    BisProc2,
    BisProc3,
    ClockState,
    DecodeError,
    E2EReceiver,
    Emcy,
    EmcyCode,
    Heartbeat,
    Nmt,
    NmtState,
    PumpAlarm,
    PumpCmd,
    PumpCommand,
    PumpStatus,
    PumpVolume,
    SimAck,
    SimClock,
    UnknownCobIdError,
    decode,
)
from protocols.descriptions import OD_CONCENTRATION_UG_ML, PUMP_DRUGS
from protocols.ids import E2E_COB_IDS, NODE_PROPOFOL_PUMP, NODE_REMIFENTANIL_PUMP, is_sdo
from protocols.units import mg_s_from_ul_h, ug_s_from_ul_h

__all__ = ["ReplaySummary", "register", "replay_log"]

_DRUG_OF_PUMP = {NODE_PROPOFOL_PUMP: "propofol", NODE_REMIFENTANIL_PUMP: "remifentanil"}
_SOURCE = "replay"
#: the entity path of each recorded field of the emulator's and the controller's records
_EMULATOR = {name: path for name, _, path, _ in EmulatorRecord.ENTITIES}
_CONTROLLER = {name: path for name, _, path, _ in ControllerStep.ENTITIES}
#: SDO server -> client (upload responses) of each pump: COB-ID 0x580 + node id
_SDO_RESPONSE = {0x580 + node: drug for node, drug in _DRUG_OF_PUMP.items()}
#: the drug rate of a volume rate (uL/h, concentration ug/mL), and its entity
_DRUG_RATE = {
    "propofol": (mg_s_from_ul_h, _CONTROLLER["propofol_mg_s"]),
    "remifentanil": (ug_s_from_ul_h, _CONTROLLER["remifentanil_ug_s"]),
}


@dataclass
class ReplaySummary:
    """What a replay read and did.

    Attributes
    ----------
    frames
        Frames read from the log.
    decoded
        Frames decoded (E2E passed where it applies).
    repeated
        E2E repeats (counter delta 0), ignored.
    sdo
        SDO frames, counted only.
    bad
        Frames (or log lines) that became events, by kind: E2E status names, "decode",
        "unknown-cob-id", "error-frame", "remote-frame", "extended-id", "unreadable-line".
    events
        Events logged (bad frames included).
    """

    frames: int = 0
    decoded: int = 0
    repeated: int = 0
    sdo: int = 0
    bad: Counter[str] = field(default_factory=Counter)
    events: int = 0

    @property
    def n_bad(self) -> int:
        return sum(self.bad.values())


def _count_lines(path: Path) -> int:
    with path.open("rb") as f:
        return sum(chunk.count(b"\n") for chunk in iter(lambda: f.read(1 << 20), b""))


def _read_candump(path: Path) -> Iterator[tuple[int, can.Message | Exception]]:
    """Line by line through python-can's candump reader, so that one unreadable line is one
    event and not the end of the replay."""
    with path.open("r", encoding="utf-8", errors="replace") as f:
        for line_no, line in enumerate(f, start=1):
            if not line.strip():
                continue
            try:
                yield line_no, next(iter(can.CanutilsLogReader(io.StringIO(line))))
            except (ValueError, IndexError, StopIteration) as error:
                yield line_no, ValueError(f"line {line_no}: {line.strip()!r}: {error}")


def _read_any(path: Path) -> Iterator[tuple[int, can.Message | Exception]]:
    n = 0
    try:
        with can.LogReader(path) as reader:
            for n, message in enumerate(reader, start=1):
                yield n, message
    except (ValueError, OSError, EOFError) as error:  # a damaged file ends the read
        yield n + 1, ValueError(f"after message {n}: {error}")


class _Replayer:
    def __init__(self, recorder: SessionRecorder) -> None:
        self.rec = recorder
        self.summary = ReplaySummary()
        self.t_s = 0.0
        self.receivers: dict[int, E2EReceiver] = {}
        self.commanded_ml_h: dict[str, float] = {}
        self.alarms: dict[str, PumpAlarm] = {}
        self.concentration_ug_ml = {
            _DRUG_OF_PUMP[node]: float(c) for node, (_, c) in PUMP_DRUGS.items()
        }
        self.last_bis: float | None = None

    def sdo(self, cob_id: int, data: bytes) -> None:
        """A pump's expedited SDO upload response of its concentration (0x2001): the rates in
        mg/s and ug/s use it from then on."""
        drug = _SDO_RESPONSE.get(cob_id)
        if drug is None or len(data) != 8 or data[0] & 0xE3 != 0x43:  # expedited, size given
            return
        index, subindex = int.from_bytes(data[1:3], "little"), data[3]
        if (index, subindex) != tuple(OD_CONCENTRATION_UG_ML):
            return
        value = int.from_bytes(data[4 : 8 - ((data[0] >> 2) & 0x3)], "little")
        if value > 0:
            self.concentration_ug_ml[drug] = float(value)

    def event(self, text: str, level: str, wall_time_s: float | None) -> None:
        self.summary.events += 1
        self.rec.log_event(self.t_s, text, level=level, source=_SOURCE, wall_time_s=wall_time_s)

    def bad(self, kind: str, text: str, wall_time_s: float | None) -> None:
        self.summary.bad[kind] += 1
        self.event(text, "WARN", wall_time_s)

    def feed(self, message: can.Message) -> None:
        s = self.summary
        s.frames += 1
        wall = message.timestamp if message.timestamp and message.timestamp > 0 else None
        if message.is_error_frame:
            self.bad("error-frame", "CAN error frame", wall)
            return
        cob_id = message.arbitration_id
        if message.is_extended_id:
            self.bad("extended-id", f"ID 0x{cob_id:08X}: extended identifier, not TIVA-CAN", wall)
            return
        if message.is_remote_frame:
            self.bad("remote-frame", f"COB-ID 0x{cob_id:03X}: remote frame, not TIVA-CAN", wall)
            return
        data = bytes(message.data)
        if is_sdo(cob_id):
            s.sdo += 1
            self.sdo(cob_id, data)
            return
        if cob_id in E2E_COB_IDS:
            receiver = self.receivers.get(cob_id)
            if receiver is None:
                receiver = self.receivers[cob_id] = E2EReceiver(cob_id)
            status = receiver.check(data)
            if status.name == "REPEATED":
                s.repeated += 1
                return
            if not status.accepted:
                self.bad(
                    status.name,
                    f"COB-ID 0x{cob_id:03X}: E2E {status.name}, data {data.hex(' ')}",
                    wall,
                )
                return
        try:
            frame = decode(cob_id, data)
        except UnknownCobIdError as error:
            self.bad(
                "unknown-cob-id", f"COB-ID 0x{cob_id:03X}: {error}, data {data.hex(' ')}", wall
            )
            return
        except DecodeError as error:
            self.bad("decode", f"{error}, data {data.hex(' ')}", wall)
            return
        s.decoded += 1
        self.log_frame(frame, wall)

    def log_frame(self, frame: object, wall: float | None) -> None:
        rec = self.rec
        if isinstance(frame, SimClock):
            self.t_s = frame.t_s
            if frame.state is ClockState.FINISHED:
                self.event(f"SIM_CLOCK: session finished at {frame.t_s:g} s", "INFO", wall)
        elif isinstance(frame, BisProc1):
            self.last_bis = frame.bis
            rec.log_values(
                self.t_s,
                {
                    _EMULATOR["bis_measured"]: frame.bis,
                    _EMULATOR["sqi_pct"]: frame.sqi_pct,
                    Paths.BIS_TARGET_BAND: BIS_GUIDE_LINES,
                },
                wall_time_s=wall,
            )
        elif isinstance(frame, BisProc3):
            valid = BisFlags.BIS_VALID in frame.flags
            values = {_EMULATOR["bis_valid"]: 1.0 if valid else 0.0}
            if valid and self.last_bis is not None:  # the BIS of this tick, marked valid
                values[_CONTROLLER["bis"]] = self.last_bis
            self.last_bis = None
            rec.log_values(self.t_s, values, wall_time_s=wall)
        elif isinstance(frame, PumpStatus):
            drug = _DRUG_OF_PUMP[frame.node_id]
            p, alarms = pump_paths(drug), _EMULATOR[f"{drug}_alarms"]
            rec.log_values(
                self.t_s,
                {p.reported_ml_h: frame.rate_ml_h, alarms: float(int(frame.alarms))},
                states={_EMULATOR[f"{drug}_state"]: frame.state},
                wall_time_s=wall,
            )
            if self.alarms.get(drug, PumpAlarm(0)) != frame.alarms:
                self.alarms[drug] = frame.alarms
                names = "|".join(a.name or "" for a in frame.alarms) or "none"
                self.event(
                    f"pump 0x{frame.node_id:02X} ({drug}) alarms: {names}",
                    "WARN" if frame.alarms & ~PumpAlarm.NOT_OPERATIONAL else "INFO",
                    wall,
                )
        elif isinstance(frame, PumpVolume):
            drug = _DRUG_OF_PUMP[frame.node_id]
            rec.log_values(
                self.t_s,
                {
                    _EMULATOR[f"{drug}_infused_ul"]: frame.volume_infused_ml,
                    pump_paths(drug).syringe_remaining_ml: frame.syringe_remaining_ml,
                },
                wall_time_s=wall,
            )
        elif isinstance(frame, PumpCmd):
            drug = _DRUG_OF_PUMP[frame.node_id]
            if frame.command is PumpCommand.SET_RATE and frame.rate_ml_h is not None:
                self.commanded_ml_h[drug] = frame.rate_ml_h
            elif frame.command is not PumpCommand.KEEPALIVE:
                self.event(
                    f"PUMP_CMD 0x{frame.node_id:02X} ({drug}): {frame.command.name}, "
                    f"CmdSeq {frame.cmd_seq}",
                    "INFO",
                    wall,
                )
            if frame.command in (PumpCommand.SET_RATE, PumpCommand.KEEPALIVE):
                ml_h = self.commanded_ml_h.get(drug)
                to_drug_rate, drug_rate_path = _DRUG_RATE[drug]
                commanded = {
                    _CONTROLLER[f"{drug}_rate_ul_h"]: ml_h,
                    drug_rate_path: None
                    if ml_h is None
                    else to_drug_rate(ml_h * 1000.0, self.concentration_ug_ml[drug]),
                }
                rec.log_values(self.t_s, commanded, wall_time_s=wall)
        elif isinstance(frame, Emcy):
            try:
                code = EmcyCode(frame.error_code).name
            except ValueError:
                code = "manufacturer/other"
            self.event(
                f"EMCY node 0x{frame.node_id:02X}: 0x{frame.error_code:04X} ({code}), "
                f"error register 0x{frame.error_register:02X}",
                "INFO" if frame.error_code == EmcyCode.NO_ERROR else "WARN",
                wall,
            )
        elif isinstance(frame, Nmt):
            target = "all nodes" if frame.node_id == 0 else f"node 0x{frame.node_id:02X}"
            self.event(f"NMT {frame.command.name} to {target}", "INFO", wall)
        elif isinstance(frame, Heartbeat):
            if frame.state is NmtState.BOOTUP:
                self.event(f"node 0x{frame.node_id:02X} boot-up", "INFO", wall)
        elif isinstance(frame, SimAck | BisProc2):
            pass  # decoded and checked; nothing of the session's streams


def replay_log(log_path: Path, out_path: Path, *, progress: bool = False) -> ReplaySummary:
    """Rebuild a recording from a CAN log (see the module docstring).

    Parameters
    ----------
    log_path
        The CAN log (candump ``.log``, or any format python-can's ``LogReader`` reads).
    out_path
        The ``.rrd`` to write (overwritten).
    progress
        Show a progress bar on stderr.

    Raises
    ------
    FileNotFoundError
        ``log_path`` does not exist.
    """
    log_path = Path(log_path)
    if not log_path.is_file():
        raise FileNotFoundError(f"log_path: {str(log_path)!r} is not a file")
    candump = log_path.suffix.lower() == ".log"
    total = _count_lines(log_path) if candump and progress else None
    reader = _read_candump(log_path) if candump else _read_any(log_path)
    with SessionRecorder(
        out_path.parent, "replay", RecordingOptions(flush_every_steps=500), path=out_path
    ) as recorder:
        replayer = _Replayer(recorder)
        bar = tqdm(
            total=total,
            unit="line" if candump else "frame",
            disable=not progress,
            desc=log_path.name,
            file=sys.stderr,
        )
        with bar:
            for _, item in reader:
                bar.update()
                if isinstance(item, Exception):
                    replayer.bad("unreadable-line", f"unreadable log entry: {item}", None)
                else:
                    replayer.feed(item)
    return replayer.summary


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "replay",
        help="rebuild a rerun recording from a session's CAN log (bus.log)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("log", type=Path, metavar="SESSION/bus.log", help="the CAN log to replay")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="FILE.rrd",
        help="the recording to write (default: replay.rrd beside the log)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    out = args.out if args.out is not None else args.log.parent / "replay.rrd"
    try:
        summary = replay_log(args.log, out, progress=not args.no_progress and sys.stderr.isatty())
    except FileNotFoundError as error:
        print(f"tiva-hil replay: {error}", file=sys.stderr)
        return 2
    bad = ", ".join(f"{k} {v}" for k, v in sorted(summary.bad.items())) or "none"
    print(
        f"{out}: {summary.frames} frames, {summary.decoded} decoded, {summary.repeated} E2E "
        f"repeats ignored, {summary.sdo} SDO, {summary.n_bad} bad ({bad}), "
        f"{summary.events} events"
    )
    return 0
