"""``tiva-hil simulate``: open-loop simulation of one patient under an infusion schedule.

The infusion CSV has the columns ``t_s, propofol_mg_s, remifentanil_ug_s``; each row's rates
apply from its ``t_s`` until the next row's (zero-order hold), the first row is at t = 0, and
the simulation ends at the last row's ``t_s``. The trajectory CSV has one row per step in the
reference simulator's convention: the row at ``t_s`` holds the state after t_s / ts steps (row 0
is the zero state, BIS = E0) and the rates applied over [t_s, t_s + ts) (on the last row, the
schedule's last rates).
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from bridge.processes import args as cli_args
from patient_emulator.models.pk import (
    DEFAULT_PROPOFOL_MODEL,
    DEFAULT_REMIFENTANIL_MODEL,
    PROPOFOL_MODELS,
    REMIFENTANIL_MODELS,
    CovariateError,
    FloatArray,
)
from patient_emulator.models.spec import PatientSpec, nominal_spec
from patient_emulator.patient import Patient
from protocols.errors import TivaHilError

INFUSION_COLUMNS: tuple[str, ...] = ("t_s", "propofol_mg_s", "remifentanil_ug_s")
#: the longest schedule accepted (24 h): beyond it, a unit mistake is more likely than a case
MAX_DURATION_S = 86400.0
#: relative tolerance for a schedule time to count as a whole number of steps
_GRID_RTOL = 1e-9


class InfusionError(TivaHilError, ValueError):
    """A bad infusion schedule: names the row (0-based), the column and the problem."""

    def __init__(self, row: int, column: str, problem: str) -> None:
        super().__init__(f"row {row}, column {column}: {problem}")
        self.row = row
        self.column = column
        self.problem = problem


@dataclass(frozen=True)
class Infusion:
    """A piecewise-constant infusion schedule (zero-order hold).

    ``t_s`` in s, strictly increasing from 0; rates in mg/s and ug/s, finite and >= 0. Rates on
    row i apply over [t_s[i], t_s[i+1]); the schedule ends at t_s[-1].
    """

    t_s: tuple[float, ...]
    propofol_mg_s: tuple[float, ...]
    remifentanil_ug_s: tuple[float, ...]

    def __post_init__(self) -> None:
        n = len(self.t_s)
        if n == 0:
            raise InfusionError(0, "t_s", "the schedule is empty, expected a first row at 0 s")
        for name in ("propofol_mg_s", "remifentanil_ug_s"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"{name}: {len(getattr(self, name))} values, expected {n}")
        for i in range(n):
            for name in INFUSION_COLUMNS:
                value = getattr(self, name)[i]
                if not math.isfinite(value):
                    raise InfusionError(i, name, f"{value!r} is not finite")
                if value < 0.0:
                    raise InfusionError(i, name, f"{value!r} is negative")
        if self.t_s[0] != 0.0:
            raise InfusionError(0, "t_s", f"{self.t_s[0]!r} s: the first row must be at 0 s")
        for i in range(1, n):
            if self.t_s[i] <= self.t_s[i - 1]:
                raise InfusionError(
                    i,
                    "t_s",
                    f"{self.t_s[i]!r} s is not after the previous row's {self.t_s[i - 1]!r} s "
                    f"(t_s must be strictly increasing)",
                )
        if self.t_s[-1] > MAX_DURATION_S:
            raise InfusionError(
                n - 1,
                "t_s",
                f"{self.t_s[-1]!r} s exceeds the maximum duration {MAX_DURATION_S:g} s (24 h)",
            )

    def step_rates(self, ts_s: float) -> tuple[FloatArray, FloatArray]:
        """Per-step rates (mg/s, ug/s) for t_s[-1] / ts_s steps of ``ts_s``.

        Raises :class:`InfusionError` if a row's t_s is not a whole number of steps.
        """
        if not (math.isfinite(ts_s) and ts_s > 0.0):
            raise ValueError(f"ts_s: sampling time must be finite and > 0 s, got {ts_s!r}")
        steps = []
        for i, t in enumerate(self.t_s):
            k = round(t / ts_s)
            if abs(t - k * ts_s) > _GRID_RTOL * max(t, ts_s):
                raise InfusionError(
                    i, "t_s", f"{t!r} s is not a multiple of the sampling time {ts_s:g} s"
                )
            steps.append(k)
        counts = np.diff(steps)
        return (
            np.repeat(np.asarray(self.propofol_mg_s[:-1], dtype=float), counts),
            np.repeat(np.asarray(self.remifentanil_ug_s[:-1], dtype=float), counts),
        )


@dataclass(frozen=True)
class Trajectory:
    """One row per step (row k = state after k steps); the field names are the CSV columns."""

    t_s: FloatArray
    propofol_mg_s: FloatArray
    remifentanil_ug_s: FloatArray
    cp_propofol_ug_ml: FloatArray
    ce_propofol_ug_ml: FloatArray
    cp_remifentanil_ng_ml: FloatArray
    ce_remifentanil_ng_ml: FloatArray
    bis: FloatArray


TRAJECTORY_COLUMNS: tuple[str, ...] = tuple(f.name for f in fields(Trajectory))


def simulate(spec: PatientSpec, infusion: Infusion, ts_s: float = 1.0) -> Trajectory:
    """Run ``spec``'s patient open loop under ``infusion`` with sampling time ``ts_s`` (s)."""
    u_p, u_r = infusion.step_rates(ts_s)
    patient = Patient(spec, ts_s)
    n = len(u_p)
    out = np.empty((n + 1, 5))

    def record(k: int) -> None:
        out[k] = (
            patient.cp_propofol_ug_ml,
            patient.ce_propofol_ug_ml,
            patient.cp_remifentanil_ng_ml,
            patient.ce_remifentanil_ng_ml,
            patient.bis,
        )

    record(0)
    for k in range(n):
        patient.step(float(u_p[k]), float(u_r[k]))
        record(k + 1)
    return Trajectory(
        np.arange(n + 1, dtype=float) * float(ts_s),
        np.append(u_p, infusion.propofol_mg_s[-1]),
        np.append(u_r, infusion.remifentanil_ug_s[-1]),
        *out.T.copy(),
    )


def write_trajectory_csv(path: Path, trajectory: Trajectory) -> None:
    """Write the trajectory with a header; floats round-trip exactly (shortest repr)."""
    columns = np.column_stack([getattr(trajectory, name) for name in TRAJECTORY_COLUMNS])
    with path.open("w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f)
        writer.writerow(TRAJECTORY_COLUMNS)
        writer.writerows(columns.tolist())


def read_infusion_csv(path: Path, ts_s: float = 1.0) -> Infusion:
    """Read and check an infusion schedule, including that its times lie on the ``ts_s`` grid.

    Raises
    ------
    ValueError
        ``<file> line <n>, column <name>: <problem>`` for any malformed or out-of-range input.
    """
    name = path.name
    try:
        with path.open(newline="", encoding="utf-8-sig") as f:
            reader = csv.reader(f)
            rows = [(reader.line_num, row) for row in reader]
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ValueError(f"{name}: cannot read the infusion file: {exc}") from None
    rows = [(i, [cell.strip() for cell in row]) for i, row in rows if any(c.strip() for c in row)]
    expected = ", ".join(INFUSION_COLUMNS)
    if not rows:
        raise ValueError(
            f"{name} line 1, column {INFUSION_COLUMNS[0]}: missing, the file is empty "
            f"(expected the header {expected})"
        )
    header_line, header = rows[0]
    for col in header:
        if col not in INFUSION_COLUMNS:
            raise ValueError(
                f"{name} line {header_line}, column {col!r}: unknown column, expected {expected}"
            )
        if header.count(col) > 1:
            raise ValueError(f"{name} line {header_line}, column {col}: appears twice")
    for col in INFUSION_COLUMNS:
        if col not in header:
            raise ValueError(
                f"{name} line {header_line}, column {col}: missing from the header "
                f"(expected {expected})"
            )
    data = rows[1:]
    if not data:
        raise ValueError(
            f"{name} line {header_line + 1}, column t_s: no data rows, expected a first row at 0 s"
        )
    values: dict[str, list[float]] = {col: [] for col in INFUSION_COLUMNS}
    for line, row in data:
        if len(row) > len(header):
            raise ValueError(
                f"{name} line {line}: {len(row)} cells, expected {len(header)} ({expected})"
            )
        for j, col in enumerate(header):
            if j >= len(row) or row[j] == "":
                raise ValueError(f"{name} line {line}, column {col}: missing value")
            try:
                values[col].append(float(row[j]))
            except ValueError:
                raise ValueError(
                    f"{name} line {line}, column {col}: {row[j]!r} is not a number"
                ) from None
    try:
        infusion = Infusion(
            tuple(values["t_s"]), tuple(values["propofol_mg_s"]), tuple(values["remifentanil_ug_s"])
        )
        infusion.step_rates(ts_s)
    except InfusionError as exc:
        raise ValueError(
            f"{name} line {data[exc.row][0]}, column {exc.column}: {exc.problem}"
        ) from None
    return infusion


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="open-loop simulation of one patient under an infusion schedule (CSV)",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument(
        "--patient",
        required=True,
        type=cli_args.patient,
        metavar="AGE,HEIGHT,WEIGHT,SEX",
        help="years, cm, kg, M or F (e.g. 35,170,70,M)",
    )
    p.add_argument(
        "--pk-propofol",
        choices=sorted(PROPOFOL_MODELS),
        default=DEFAULT_PROPOFOL_MODEL,
        help=f"propofol PK model (default {DEFAULT_PROPOFOL_MODEL})",
    )
    p.add_argument(
        "--pk-remifentanil",
        choices=sorted(REMIFENTANIL_MODELS),
        default=DEFAULT_REMIFENTANIL_MODEL,
        help=f"remifentanil PK model (default {DEFAULT_REMIFENTANIL_MODEL})",
    )
    p.add_argument(
        "--ts",
        type=cli_args.positive_float("ts_s", " s"),
        default=1.0,
        metavar="S",
        help="sampling time in s",
    )
    p.add_argument(
        "--infusion",
        required=True,
        type=Path,
        metavar="FILE.csv",
        help="columns t_s, propofol_mg_s, remifentanil_ug_s (zero-order hold)",
    )
    p.add_argument("--out", required=True, type=Path, metavar="TRAJ.csv", help="trajectory CSV")
    p.set_defaults(func=_main)


def _fail(message: str) -> int:
    print(f"tiva-hil simulate: error: {message}", file=sys.stderr)
    return 2


def _main(args: argparse.Namespace) -> int:
    try:
        spec = nominal_spec(args.patient, args.pk_propofol, args.pk_remifentanil)
    except CovariateError as exc:
        return _fail(f"--patient: {exc}")
    try:
        infusion = read_infusion_csv(args.infusion, args.ts)
    except ValueError as exc:
        return _fail(str(exc))
    trajectory = simulate(spec, infusion, args.ts)
    try:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        write_trajectory_csv(args.out, trajectory)
    except OSError as exc:
        return _fail(f"--out: cannot write {args.out}: {exc}")
    print(f"wrote {len(trajectory.t_s)} rows to {args.out}")
    return 0
