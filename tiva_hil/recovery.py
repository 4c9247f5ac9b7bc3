"""Nothing lost when a process is killed: its rerun recording completed from its CSV record.

A process killed with SIGKILL cannot flush: its ``.rrd`` ends where rerun's writer had got to
(up to the last hundred ticks in lockstep), while its CSV record is flushed every tick. After
the session, :func:`recover_recordings` reads what the killed process's ``.rrd`` holds, and
writes the CSV rows beyond it to ``<side>-recovered.rrd``: the same recording (same id), so the
viewer (``tiva-hil view``) shows both files as one. The recording then loses only what the CSV
lost: at most the last two ticks in lockstep.
"""

from __future__ import annotations

import csv
import dataclasses
import logging
import math
import warnings
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from rerun.chunk import RrdReader

from bridge.recording import RecordingOptions, SessionRecorder, session_recording_id
from controllers.supervisor import ControllerStep
from patient_emulator.emulator_core import EmulatorRecord
from protocols.session import (
    CONTROLLER_DIR,
    CONTROLLER_STEPS_FILE,
    EMULATOR_CSV_FILE,
    EMULATOR_DIR,
    RRD_FILES,
)

__all__ = ["recover_recordings", "recovered_path"]

logger = logging.getLogger(__name__)

_SOURCES: dict[str, tuple[str, str, type[Any]]] = {
    "emulator": (EMULATOR_DIR, EMULATOR_CSV_FILE, EmulatorRecord),
    "controller": (CONTROLLER_DIR, CONTROLLER_STEPS_FILE, ControllerStep),
}


def recovered_path(out: Path, side: str) -> Path:
    return out / RRD_FILES[side].replace(".rrd", "-recovered.rrd")


def _last_sim_s(path: Path) -> float:
    """The latest simulation time the file holds, s (-inf if none or no file)."""
    last = -math.inf
    if not path.exists():
        return last
    try:
        with warnings.catch_warnings():  # a killed process's file has no footer: expected
            warnings.simplefilter("ignore")
            chunks = list(RrdReader(path).stream())
        for chunk in chunks:
            if chunk.is_static:
                continue
            batch = chunk.to_record_batch()
            if "sim_time" in batch.schema.names:
                values = batch.column("sim_time").cast("int64").to_pylist()
                last = max([last, *(v / 1e9 for v in values if v is not None)])
    except Exception as exc:  # a file rerun cannot read at all: recover everything
        logger.warning("recovery: %s does not read (%s): every CSV row is recovered", path, exc)
        return -math.inf
    return last


def _typed(record_type: type[Any], row: dict[str, str]) -> SimpleNamespace:
    """A CSV row as an object with the record's fields, typed as the record types them."""
    values: dict[str, Any] = {}
    for f in dataclasses.fields(record_type):
        text = row.get(f.name, "")
        kind = str(f.type)
        if text == "":
            values[f.name] = None
        elif "bool" in kind:
            values[f.name] = text in ("1", "True", "true")
        elif "int" in kind and "float" not in kind:
            values[f.name] = int(float(text))
        elif "float" in kind:
            values[f.name] = float(text)
        else:
            values[f.name] = text
    return SimpleNamespace(ENTITIES=record_type.ENTITIES, **values)


def recover_recordings(out: Path, sides: list[str]) -> dict[str, int]:
    """For each killed side, the CSV rows beyond its ``.rrd`` written to its recovered file;
    returns the number of rows recovered per side."""
    recovered: dict[str, int] = {}
    for side in sides:
        folder, csv_name, record_type = _SOURCES[side]
        source = out / folder / csv_name
        if not source.exists():
            continue
        last = _last_sim_s(out / RRD_FILES[side])
        with source.open(newline="", encoding="utf-8") as f:
            rows = [r for r in csv.DictReader(f) if r.get("t_s") and float(r["t_s"]) > last]
        if not rows:
            recovered[side] = 0
            continue
        recorder = SessionRecorder(
            out,
            side,  # type: ignore[arg-type]
            RecordingOptions(),
            recording_id=session_recording_id(out),
            path=recovered_path(out, side),
        )
        with recorder:
            for row in rows:
                recorder.log_record(_typed(record_type, row))
        recovered[side] = len(rows)
        logger.warning(
            "recovery: %d rows of the killed %s (after t = %g s) in %s",
            len(rows),
            side,
            last,
            recovered_path(out, side).name,
        )
    return recovered
