"""``session.png``: one look at a session, drawn from its records at the end of ``tiva-hil run``.

Panels, against simulated time in minutes:

1. BIS: the patient's true BIS (wide, translucent) and the monitor's measured BIS (thin, drawn
   over it: it shows where the two are equal, as without noise), from the emulator's record;
   the target 50, the 45-55 band and the 40-60 band, each in the legend and on the BIS axis;
   for the MPCs, their internal, offset-corrected reference (the controller's record), named
   as such: it is not the target and may lie below it;
2. propofol: the controller's command and the pump's delivered mean rate, mg/s;
3. remifentanil: the same, ug/s;
4. MPCs only: the internal model's C50p (ug/mL), C50r (ng/mL) and gamma, each on its own axis,
   beside the true patient's values (from the emulator's recording ``emulator.rrd`` beside the
   figure, or given): the model matching of the MMPC shows as steps towards them.

Every legend sits outside its panel, right of the data. A record that is missing (a session
cut short) leaves its lines out; a session without either record gets no figure.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from protocols.session import RRD_FILES

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "BIS_GUIDES",
    "build_session_figure",
    "draw_bis_guides",
    "legend_outside",
    "plot_session",
    "recorded_theta_true",
]

#: BIS guide lines of every figure: the target 50 (solid), 45..55 (dotted), 40..60 (dashed)
BIS_GUIDES: tuple[tuple[float, str], ...] = (
    (50.0, "-"),
    (45.0, ":"),
    (55.0, ":"),
    (40.0, "--"),
    (60.0, "--"),
)
#: the legend label of each guide line (one per band: its two edges are one entry)
_GUIDE_LABELS = {
    50.0: "target 50",
    45.0: "45-55 band",
    55.0: "_45-55 band",
    40.0: "40-60 band",
    60.0: "_40-60 band",
}
_GUIDE_COLORS = {50.0: "darkgreen", 45.0: "tab:green", 55.0: "tab:green"}
_GUIDE_COLOR_OUTER = "goldenrod"
#: the BIS axis ticks: the guide lines' values are labelled on it
BIS_TICKS = (0.0, 20.0, 40.0, 45.0, 50.0, 55.0, 60.0, 80.0, 100.0)
#: the label of the MPCs' internal reference
MPC_REFERENCE_LABEL = "MPC internal reference (offset-corrected)"
_THETA = (
    ("theta_c50p_ug_ml", "C50p (ug/mL)", "tab:blue"),
    ("theta_c50r_ng_ml", "C50r (ng/mL)", "tab:red"),
    ("theta_gamma", "gamma", "tab:green"),
)
#: the true theta's entities of the emulator's recording, in the order of _THETA
_THETA_TRUE_ENTITIES = (
    "/theta/c50p_ug_ml/true",
    "/theta/c50r_ng_ml/true",
    "/theta/gamma/true",
)


def draw_bis_guides(ax: Axes) -> None:
    """The target 50 and the 45-55 and 40-60 bands on ``ax``, labelled (legend and ticks)."""
    for y, style in BIS_GUIDES:
        ax.axhline(
            y,
            color=_GUIDE_COLORS.get(y, _GUIDE_COLOR_OUTER),
            lw=1.2 if y == 50.0 else 0.9,
            ls=style,
            label=_GUIDE_LABELS[y],
            zorder=1,
        )
    ax.set_yticks(BIS_TICKS)


def legend_outside(ax: Axes, **kwargs: Any) -> None:
    """The legend of ``ax`` right of its data area, not over it."""
    ax.legend(
        loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, fontsize="small", **kwargs
    )


def _columns(path: Path) -> dict[str, list[float]]:
    """The CSV's columns as floats (empty or non-numeric cells as NaN); {} if missing."""
    if not path.exists():
        return {}
    with path.open(newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    columns: dict[str, list[float]] = {}
    for row in rows:
        for key, text in row.items():
            try:
                value = float(text)
            except (TypeError, ValueError):
                value = math.nan
            columns.setdefault(key, []).append(value)
    return columns


def recorded_theta_true(emulator_rrd: Path) -> tuple[float, float, float] | None:
    """The patient's true (C50p ug/mL, C50r ng/mL, gamma) as the emulator recorded it (its
    first row), read with rerun's reader; None without the file or the three entities."""
    if not Path(emulator_rrd).is_file():
        return None
    from rerun.chunk import RrdReader

    found: dict[str, float] = {}
    try:
        for chunk in RrdReader(emulator_rrd).stream():
            path = chunk.entity_path
            if path not in _THETA_TRUE_ENTITIES or path in found or chunk.is_static:
                continue
            batch = chunk.to_record_batch()
            if "Scalars:scalars" in batch.schema.names:
                rows = batch.column("Scalars:scalars").to_pylist()
                if rows and rows[0]:
                    found[path] = float(rows[0][0])
            if len(found) == len(_THETA_TRUE_ENTITIES):
                break
    except (OSError, ValueError):
        return None
    if len(found) != len(_THETA_TRUE_ENTITIES):
        return None
    c50p, c50r, gamma = (found[p] for p in _THETA_TRUE_ENTITIES)
    return c50p, c50r, gamma


def build_session_figure(
    emulator_csv: Path,
    controller_csv: Path,
    title: str,
    *,
    theta_true: tuple[float, float, float] | None = None,
) -> Figure | None:
    """The figure of the module docstring from the emulator's and the controller's per-tick
    records (and the patient's true theta, if known); None without either record."""
    emulator = _columns(emulator_csv)
    controller = _columns(controller_csv)
    if not emulator and not controller:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    theta = any(not math.isnan(v) for v in controller.get(_THETA[0][0], []))
    rows = 4 if theta else 3
    fig = plt.figure(figsize=(12, 11 if theta else 8), layout="constrained")
    grid = fig.add_gridspec(rows, 3, height_ratios=[3.0, 1.6, 1.6, 1.6][:rows])
    bis = fig.add_subplot(grid[0, :])
    propofol = fig.add_subplot(grid[1, :], sharex=bis)
    remifentanil = fig.add_subplot(grid[2, :], sharex=bis)
    t_emu = [t / 60.0 for t in emulator.get("t_s", [])]
    t_ctl = [t / 60.0 for t in controller.get("t_s", [])]
    draw_bis_guides(bis)
    if t_emu:
        bis.plot(
            t_emu,
            emulator["bis_true"],
            lw=3.2,
            color="tab:blue",
            alpha=0.45,
            label="true (patient)",
            zorder=2,
        )
        bis.plot(
            t_emu,
            emulator["bis_measured"],
            lw=0.9,
            color="tab:orange",
            label="measured (monitor)",
            zorder=4,
        )
    if t_ctl and any(not math.isnan(v) for v in controller.get("y_ref", [])):
        bis.plot(
            t_ctl,
            controller["y_ref"],
            lw=1.0,
            ls="-.",
            color="tab:purple",
            label=MPC_REFERENCE_LABEL,
            zorder=3,
        )
    bis.set(ylabel="BIS", ylim=(0, 100), title=title)
    legend_outside(bis)
    for ax, name, unit, color in (
        (propofol, "propofol", "mg_s", "tab:blue"),
        (remifentanil, "remifentanil", "ug_s", "tab:red"),
    ):
        if t_ctl:
            ax.step(
                t_ctl,
                controller[f"{name}_{unit}"],
                where="post",
                lw=1.6,
                color=color,
                label="command",
            )
        if t_emu:
            ax.step(
                t_emu,
                emulator[f"delivered_{name}_{unit}"],
                where="post",
                lw=0.8,
                ls="--",
                color="black",
                label="delivered (pump)",
                zorder=3,
            )
        ax.set(ylabel=f"{name} ({unit.replace('_', '/')})")
        legend_outside(ax)
    if theta:
        handles: list[Any] = []
        for col, (column, label, color) in enumerate(_THETA):
            ax = fig.add_subplot(grid[3, col], sharex=bis)
            if theta_true is not None:  # wide and pale under the estimate, which shows on it
                handles.append(
                    ax.axhline(
                        theta_true[col],
                        color="grey",
                        lw=4.0,
                        alpha=0.5,
                        label="true (patient)",
                        zorder=2,
                    )
                )
            (estimate,) = ax.step(
                t_ctl,
                controller[column],
                where="post",
                lw=1.3,
                color=color,
                label=f"{label.split(' ')[0]} estimate (MPC)",
                zorder=3,
            )
            handles.append(estimate)
            ax.set(ylabel=label, xlabel="time (min)")
        # one legend for the row: each parameter's estimate and the true values
        unique = {h.get_label(): h for h in handles}
        ax.legend(
            list(unique.values()),
            list(unique),
            loc="upper left",
            bbox_to_anchor=(1.01, 1.0),
            borderaxespad=0.0,
            fontsize="small",
        )
        if theta_true is None:
            ax.text(1.02, 0.0, "true values\nnot recorded", transform=ax.transAxes, va="bottom")
    else:
        remifentanil.set(xlabel="time (min)")
    return fig


def plot_session(
    path: Path,
    emulator_csv: Path,
    controller_csv: Path,
    title: str,
    *,
    theta_true: tuple[float, float, float] | None = None,
) -> Path | None:
    """Draw :func:`build_session_figure` into ``path``; ``path``, or None (nothing drawn)
    without either record. The true theta defaults to the one recorded in the emulator's
    ``.rrd`` beside ``path`` (the session folder's)."""
    if theta_true is None:
        theta_true = recorded_theta_true(Path(path).parent / RRD_FILES["emulator"])
    fig = build_session_figure(emulator_csv, controller_csv, title, theta_true=theta_true)
    if fig is None:
        return None
    import matplotlib.pyplot as plt

    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
