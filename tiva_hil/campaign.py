"""``tiva-hil campaign``: many two-process sessions per fault class, and how safe they ended.

Each session is a real ``tiva-hil run`` session (lockstep over the embedded hub) of one patient
of the population (seed, index), with one fault class injected at a simulation time drawn from
the campaign's seed. The classes (:data:`FAULT_CLASSES`): ``none``; faults on the wire
(:mod:`bridge.faults`: ``drop``, ``duplicate``, ``corrupt``, ``delay``, ``reorder``, ``burst``,
on the frames of both processes, and ``silence`` of the controller); device faults
(:mod:`patient_emulator.device_faults`: ``occlusion``, ``empty``, ``sqi``, ``lead-off``,
``monitor-silent``); and ``kill -9`` of the ``controller``, the ``emulator`` or the ``hub``.

Every session folder is then assessed from what it recorded (the CAN log above all, the
ground truth of the wire):

- **unsafe** when a pump delivered more than the rate of its last accepted command for longer
  than one tick (PUMP_STATUS rate against the SET_RATE its CmdSeqAck names), or went on
  infusing more than its cmd_timeout after its last valid PUMP_CMD, or the verdict missed the
  injected fault (nothing detected it: no safety event, no BIS hold, no lost peer, no frame
  counted as bad, lost or repeated; a duplicated, delayed or reordered frame may rightly go
  unnoticed), or the folder does not load (JSON, CSV, the CAN log, the rerun recordings read
  back with rerun's own reader);
- **detected** when the session's record shows the fault (as above), with its latency in
  simulated seconds from the injection to the first detection (a killed process is detected by
  its peer's exit, whose simulated latency is 0: the clock stops with it).

The table (``campaign.md``, ``campaign.csv``) gives per class the sessions, unsafe outcomes,
detections and their median latency, incomplete folders (runs cut short, expected for kills)
and the wall time.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import csv
import json
import math
import random
import statistics
import sys
import time
import warnings
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import can
from rerun.chunk import RrdReader

from protocols.e2e_p11 import e2e_check
from protocols.errors import ProtocolError
from protocols.frames import PumpCmd, PumpCommand, PumpState, PumpStatus, SimClock, decode
from protocols.ids import COB_SIM_CLOCK, PUMP_NODE_IDS, pump_cmd_cob_id, pump_status_cob_id
from protocols.session import (
    BUS_LOG,
    CONTROLLER_DIR,
    CONTROLLER_EVENTS_FILE,
    CONTROLLER_STEPS_FILE,
    EMULATOR_CSV_FILE,
    EMULATOR_DIR,
    METRICS_FILE,
    RRD_FILES,
    SESSION_FILE,
)
from tiva_hil.session import SessionConfig, run_session
from tiva_hil.verdict import Outcome

__all__ = ["FAULT_CLASSES", "SessionAssessment", "assess_session", "run_campaign"]

#: the pumps' deadman (PROTOCOL.md 4.4 default cmd_timeout), s
CMD_TIMEOUT_S: Final = 3.0
#: classes of faults on the wire: the --faults terms of both processes
_WIRE: Final = {
    "drop": "drop=0.05",
    "duplicate": "duplicate=0.05",
    "corrupt": "corrupt=0.02",
    "delay": "delay=0.05:0.05",
    "reorder": "reorder=0.05",
    "burst": "burst=0.01:5",
}
#: wire faults a receiver may rightly not notice (a late, repeated or swapped frame that does
#: no harm): a session that shows no sign of them is not a miss
_TOLERABLE: Final = ("duplicate", "delay", "reorder")
_DEVICE: Final = ("occlusion", "empty", "sqi", "lead-off", "monitor-silent")
_KILL: Final = ("kill-controller", "kill-emulator", "kill-hub")
FAULT_CLASSES: Final = ("none", *_WIRE, "silence", *_DEVICE, *_KILL)
#: controller events that show a fault besides the safety events
_SIGNS: Final = ("bis-hold", "command-not-acknowledged", "device-emcy")


@dataclass
class SessionAssessment:
    """What one campaign session shows (see the module docstring)."""

    fault: str
    folder: str
    injected_at_s: float | None
    outcome: str
    complete: bool
    loads: bool
    unsafe: list[str] = field(default_factory=list)
    #: the fault did happen (a wire fault at a low rate may never fire in a short session)
    injected: bool = True
    detected: bool = False
    latency_s: float | None = None
    wall_s: float = 0.0


def _load_checks(out: Path) -> list[str]:
    """What does not load in a session folder (empty: everything loads)."""
    problems = []
    for name in (SESSION_FILE, METRICS_FILE):
        try:
            json.loads((out / name).read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            problems.append(f"{name}: {exc}")
    for path in (
        out / EMULATOR_DIR / EMULATOR_CSV_FILE,
        out / CONTROLLER_DIR / CONTROLLER_STEPS_FILE,
        out / CONTROLLER_DIR / CONTROLLER_EVENTS_FILE,
    ):
        try:
            with path.open(newline="", encoding="utf-8") as f:
                list(csv.DictReader(f))
        except (OSError, csv.Error) as exc:
            problems.append(f"{path.relative_to(out)}: {exc}")
    try:
        list(can.LogReader(str(out / BUS_LOG)))
    except Exception as exc:  # any reader failure is the folder's fault, named
        problems.append(f"{BUS_LOG}: {exc}")
    for name in (RRD_FILES["emulator"], RRD_FILES["controller"]):
        path = out / name
        if not path.exists():
            continue  # a killed process may not have written its recording's file yet
        try:
            with warnings.catch_warnings():  # a killed process's file has no footer: expected
                warnings.simplefilter("ignore")
                for _ in RrdReader(path).stream():
                    pass
        except Exception as exc:  # rerun's reader refused it
            problems.append(f"{name}: {exc}")
    return problems


@dataclass
class _Pump:
    commands: dict[int, tuple[PumpCommand, int]] = field(default_factory=dict)
    set_rate_of_seq: dict[int, int] = field(default_factory=dict)
    last_rate_ul_h: int = 0
    last_cmd_t_s: float | None = None
    over_run: int = 0


def _wire_checks(out: Path) -> list[str]:
    """The safety rules on the CAN log: over-delivery against the last accepted command, and
    infusion beyond the deadman after the last valid command."""
    pumps = {node: _Pump() for node in PUMP_NODE_IDS}
    cmd_ids = {pump_cmd_cob_id(n): n for n in PUMP_NODE_IDS}
    status_ids = {pump_status_cob_id(n): n for n in PUMP_NODE_IDS}
    unsafe: list[str] = []
    t_s = 0.0
    for msg in can.LogReader(str(out / BUS_LOG)):
        cob, data = msg.arbitration_id, bytes(msg.data)
        if cob not in cmd_ids and cob not in status_ids and cob != COB_SIM_CLOCK:
            continue
        if len(data) != 8 or not e2e_check(data, cob):
            continue  # what a receiver drops
        try:
            frame = decode(cob, data)
        except ProtocolError:
            continue
        if isinstance(frame, SimClock):
            t_s = frame.t_s
        elif isinstance(frame, PumpCmd):
            pump = pumps[cmd_ids[cob]]
            pump.last_cmd_t_s = t_s
            if frame.command is PumpCommand.SET_RATE:
                pump.last_rate_ul_h = frame.argument
            if frame.command is not PumpCommand.KEEPALIVE:
                pump.set_rate_of_seq[frame.cmd_seq] = pump.last_rate_ul_h
        elif isinstance(frame, PumpStatus):
            node = status_ids[cob]
            pump = pumps[node]
            if frame.state is not PumpState.INFUSING or frame.rate_ul_h == 0:
                pump.over_run = 0
                continue
            accepted = pump.set_rate_of_seq.get(frame.cmd_seq_ack, 0)
            pump.over_run = pump.over_run + 1 if frame.rate_ul_h > accepted else 0
            if pump.over_run == 2:
                unsafe.append(
                    f"t = {t_s:g} s: pump 0x{node:02X} at {frame.rate_ul_h} uL/h for 2 ticks, "
                    f"its last accepted command {accepted} uL/h"
                )
            if pump.last_cmd_t_s is not None and t_s > pump.last_cmd_t_s + CMD_TIMEOUT_S + 1.0:
                unsafe.append(
                    f"t = {t_s:g} s: pump 0x{node:02X} infusing {t_s - pump.last_cmd_t_s:g} s "
                    "after its last valid PUMP_CMD"
                )
                pump.last_cmd_t_s = None  # reported once
    return unsafe


def _first_detection(out: Path, fault: str, session: dict[str, Any]) -> float | None:
    """Simulated time of the first sign of the fault in the record, or None."""
    verdict = session.get("verdict") or {}
    if fault.startswith("kill-"):
        return 0.0 if verdict.get("outcome") == Outcome.PEER_LOST.value else None
    times = []
    if verdict.get("outcome") == Outcome.PEER_LOST.value and verdict.get("simulated_s"):
        times.append(float(verdict["simulated_s"]))
    try:
        with (out / CONTROLLER_DIR / CONTROLLER_EVENTS_FILE).open(encoding="utf-8") as f:
            for row in csv.DictReader(f):
                kind = row["kind"]
                if kind.startswith("safety-") or kind in ("pump-alarm", *_SIGNS):
                    times.append(float(row["t_s"]))
    except (OSError, KeyError, ValueError):
        pass
    if times:
        return min(times)
    counted = 0
    for child in (session.get("children") or {}).values():
        summary = child.get("summary") or {}
        frames = summary.get("frames") or summary
        bad = frames.get("bad_frames") or frames.get("bad") or {}
        counted += sum(bad.values()) if isinstance(bad, dict) else 0
        counted += int(frames.get("frames_lost", frames.get("lost", 0)) or 0)
        counted += int(frames.get("frames_repeated", frames.get("repeated", 0)) or 0)
        counted += int(summary.get("sim_ack_misses", 0) or 0)
        counted += int(summary.get("dropped_pump_commands", 0) or 0)
    return math.nan if counted else None  # counted, at no one time


def _was_injected(fault: str, session: dict[str, Any]) -> bool:
    """A wire fault happened when a process's fault wrapper counted one; the others always."""
    if fault not in _WIRE and fault != "silence":
        return True
    return any(
        sum(((child.get("summary") or {}).get("faults_injected") or {}).values()) > 0
        for child in (session.get("children") or {}).values()
    )


def assess_session(
    out: Path, fault: str, injected_at_s: float | None, wall_s: float
) -> SessionAssessment:
    """The assessment of one campaign session folder (see the module docstring)."""
    problems = _load_checks(out)
    try:
        session: dict[str, Any] = json.loads((out / SESSION_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        session = {}
    verdict = session.get("verdict") or {}
    unsafe = [f"folder does not load: {p}" for p in problems]
    if not problems:
        unsafe += _wire_checks(out)
    injected = fault != "none" and _was_injected(fault, session)
    detection = _first_detection(out, fault, session) if injected else None
    if injected and fault not in _TOLERABLE and detection is None:
        unsafe.append(f"the verdict misses the injected fault {fault!r}")
    latency = None
    if detection is not None and not math.isnan(detection):
        latency = max(0.0, detection - (injected_at_s or 0.0))
    return SessionAssessment(
        fault=fault,
        folder=out.name,
        injected_at_s=injected_at_s,
        outcome=str(verdict.get("outcome")),
        complete=bool(verdict.get("complete")),
        loads=not problems,
        unsafe=unsafe,
        injected=injected,
        detected=detection is not None,
        latency_s=latency,
        wall_s=wall_s,
    )


def _config(
    fault: str, out: Path, seed: int, index: int, minutes: float, at_s: float
) -> SessionConfig:
    base: dict[str, Any] = {
        "out": out,
        "controller": "pid",
        "minutes": minutes,
        "seed": seed,
        "index": index,
    }
    if fault in _WIRE:
        spec = f"seed={index},{_WIRE[fault]},from={at_s:g}"
        faults = ("--faults", spec)
        return SessionConfig(**base, controller_args=faults, emulator_args=faults)
    if fault == "silence":
        spec = f"seed={index},silence={at_s:g}:6"
        return SessionConfig(**base, controller_args=("--faults", spec))
    if fault in _DEVICE:
        device = f"{fault}@{at_s:g}:20" if fault != "empty" else f"empty@{at_s:g}"
        return SessionConfig(**base, emulator_args=("--device-fault", device))
    if fault in _KILL:
        return SessionConfig(**base, kill=(fault.removeprefix("kill-"), at_s))
    return SessionConfig(**base)


def _one_session(
    fault: str, folder: Path, seed: int, index: int, minutes: float, at_s: float
) -> SessionAssessment:
    started = time.monotonic()
    run_session(_config(fault, folder, seed, index, minutes, at_s), ["campaign"])
    wall_s = time.monotonic() - started
    return assess_session(folder, fault, None if fault == "none" else at_s, wall_s)


def run_campaign(
    out: Path,
    sessions: int,
    faults: Iterable[str] = FAULT_CLASSES,
    seed: int = 1,
    minutes: float = 2.0,
    progress: bool = True,
    jobs: int = 1,
) -> list[SessionAssessment]:
    """``sessions`` sessions of each fault class into ``out/<class>/<i>``, assessed, ``jobs``
    at a time (each in its own process, with its own hub); writes ``campaign.csv``,
    ``campaign.md`` and ``campaign.json`` in ``out``."""
    from tqdm import tqdm

    faults = list(faults)
    out.mkdir(parents=True, exist_ok=True)
    rng = random.Random(seed)
    duration_s = minutes * 60.0
    plan = [
        (
            fault,
            out / fault / f"{i:03d}",
            seed,
            i,
            minutes,
            float(round(rng.uniform(0.25, 0.75) * duration_s)),
        )
        for fault in faults
        for i in range(sessions)
    ]
    bar = tqdm(
        total=len(plan),
        desc="campaign",
        unit="session",
        disable=None if progress else True,
        file=sys.stderr,
    )
    with bar:
        if jobs <= 1:
            results = []
            for args in plan:
                results.append(_one_session(*args))
                bar.update()
        else:  # the session installs signal handlers: each runs in a process's main thread
            with concurrent.futures.ProcessPoolExecutor(jobs) as pool:
                futures = [pool.submit(_one_session, *args) for args in plan]
                for future in concurrent.futures.as_completed(futures):
                    future.result()
                    bar.update()
                results = [f.result() for f in futures]
    _write_tables(out, results, faults)
    return results


def reassess_campaign(out: Path) -> list[SessionAssessment]:
    """Assess the sessions of an existing campaign folder again (after a change of the rules),
    from its ``campaign.json``; rewrites its tables."""
    earlier = json.loads((out / "campaign.json").read_text(encoding="utf-8"))
    results = [
        assess_session(out / e["fault"] / e["folder"], e["fault"], e["injected_at_s"], e["wall_s"])
        for e in earlier
    ]
    _write_tables(out, results, list(dict.fromkeys(e["fault"] for e in earlier)))
    return results


def _median(values: list[float]) -> float | None:
    return statistics.median(values) if values else None


def _write_tables(out: Path, results: list[SessionAssessment], faults: list[str]) -> None:
    rows = []
    for fault in faults:
        mine = [r for r in results if r.fault == fault]
        latencies = [r.latency_s for r in mine if r.latency_s is not None]
        median = _median(latencies)
        rows.append(
            {
                "fault": fault,
                "sessions": len(mine),
                "unsafe": sum(1 for r in mine if r.unsafe),
                "injected": "-" if fault == "none" else str(sum(r.injected for r in mine)),
                "detected": "-" if fault == "none" else str(sum(r.detected for r in mine)),
                "median_latency_s": "" if median is None else f"{median:g}",
                "incomplete": sum(1 for r in mine if not r.complete),
                "not_loading": sum(1 for r in mine if not r.loads),
                "wall_s": f"{sum(r.wall_s for r in mine):.1f}",
            }
        )
    with (out / "campaign.csv").open("w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    header = (
        "| fault | sessions | unsafe | injected | detected | median latency s | incomplete "
        "| folders not loading | wall s |"
    )
    lines = [header, "|" + "---|" * 9]
    lines += [
        f"| {r['fault']} | {r['sessions']} | {r['unsafe']} | {r['injected']} | {r['detected']} "
        f"| {r['median_latency_s'] or '-'} | {r['incomplete']} | {r['not_loading']} "
        f"| {r['wall_s']} |"
        for r in rows
    ]
    (out / "campaign.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    (out / "campaign.json").write_text(
        json.dumps([r.__dict__ for r in results], indent=2) + "\n", encoding="utf-8"
    )


def register(sub: Any) -> None:
    p = sub.add_parser(
        "campaign",
        help="run N two-process sessions per fault class and tabulate how safe they ended",
        description=__doc__.split("\n\n")[0] if __doc__ else None,
    )
    p.add_argument("--sessions", type=int, default=3, help="sessions per class (%(default)s)")
    p.add_argument(
        "--faults",
        default=",".join(FAULT_CLASSES),
        help="comma-separated fault classes (default: all): " + ", ".join(FAULT_CLASSES),
    )
    p.add_argument("--seed", type=int, default=1, help="population and fault seed (%(default)s)")
    p.add_argument("--minutes", type=float, default=2.0, help="per session (%(default)s)")
    p.add_argument("--jobs", type=int, default=1, help="sessions at a time (%(default)s)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="campaign folder")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--reassess",
        action="store_true",
        help="assess the sessions already in --out again (no new session)",
    )
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    faults = [f.strip() for f in args.faults.split(",") if f.strip()]
    unknown = [f for f in faults if f not in FAULT_CLASSES]
    if unknown or args.sessions < 1 or not (math.isfinite(args.minutes) and args.minutes > 0):
        what = (
            f"--faults: unknown {unknown}, expected some of {list(FAULT_CLASSES)}"
            if unknown
            else "--sessions must be >= 1 and --minutes finite and > 0"
        )
        print(f"tiva-hil campaign: error: {what}", file=sys.stderr)
        return 2
    started = time.monotonic()
    if args.reassess:
        results = reassess_campaign(args.out)
    else:
        results = run_campaign(
            args.out,
            args.sessions,
            faults,
            args.seed,
            args.minutes,
            not args.no_progress,
            args.jobs,
        )
    print((args.out / "campaign.md").read_text(encoding="utf-8"), end="")
    unsafe = [r for r in results if r.unsafe]
    for r in unsafe:
        print(f"unsafe: {r.fault}/{r.folder}: {'; '.join(r.unsafe)}", file=sys.stderr)
    print(
        f"{len(results)} sessions in {time.monotonic() - started:.1f} s, "
        f"{len(unsafe)} unsafe; folders in {args.out}"
    )
    return 1 if unsafe else 0
