"""``session.png``: one look at a session, drawn from its records at the end of ``tiva-hil run``.

Panels, against simulated time in minutes:

1. BIS: the patient's true BIS and the monitor's measured BIS (the emulator's record), the
   controller's reference when it has one (the controller's record), the target 50
   and the 45..55 and 40..60 bands;
2. propofol: the controller's command and the pump's delivered mean rate, mg/s;
3. remifentanil: the same, ug/s;
4. MPCs only: the internal model's theta (C50p, C50r, gamma) relative to its first value, so
   the model matching of the MMPC shows as steps.

A record that is missing (a session cut short) leaves its lines out; a session without either
record gets no figure.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

#: BIS guide lines of every figure: the target 50 (solid), 45..55 (dotted), 40..60 (dashed)
BIS_GUIDES: tuple[tuple[float, str], ...] = (
    (50.0, "-"),
    (45.0, ":"),
    (55.0, ":"),
    (40.0, "--"),
    (60.0, "--"),
)
_THETA = (
    ("theta_c50p_ug_ml", "C50p"),
    ("theta_c50r_ng_ml", "C50r"),
    ("theta_gamma", "gamma"),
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


def plot_session(path: Path, emulator_csv: Path, controller_csv: Path, title: str) -> Path | None:
    """Draw the figure of the module docstring from the emulator's and the controller's
    per-tick records into ``path``; ``path``, or None (nothing drawn) without either record."""
    emulator = _columns(emulator_csv)
    controller = _columns(controller_csv)
    if not emulator and not controller:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    theta = any(not math.isnan(v) for v in controller.get(_THETA[0][0], []))
    fig, axes = plt.subplots(
        4 if theta else 3, 1, figsize=(9, 10 if theta else 8), sharex=True, squeeze=False
    )
    bis, propofol, remifentanil = axes[0, 0], axes[1, 0], axes[2, 0]
    t_emu = [t / 60.0 for t in emulator.get("t_s", [])]
    t_ctl = [t / 60.0 for t in controller.get("t_s", [])]
    if t_emu:
        bis.plot(t_emu, emulator["bis_measured"], lw=0.8, color="tab:grey", label="measured")
        bis.plot(t_emu, emulator["bis_true"], lw=1.4, color="tab:blue", label="patient (true)")
    if t_ctl and any(not math.isnan(v) for v in controller.get("y_ref", [])):
        bis.plot(t_ctl, controller["y_ref"], lw=1.0, ls="--", color="tab:green", label="reference")
    for y, style in BIS_GUIDES:
        bis.axhline(y, color="black", lw=0.6, ls=style, alpha=0.5)
    bis.set(ylabel="BIS", ylim=(0, 100), title=title)
    bis.legend(loc="upper right", fontsize="small")
    for ax, name, unit, color in (
        (propofol, "propofol", "mg_s", "tab:orange"),
        (remifentanil, "remifentanil", "ug_s", "tab:red"),
    ):
        if t_ctl:
            ax.step(t_ctl, controller[f"{name}_{unit}"], where="post", color=color, label="command")
        if t_emu:
            ax.step(
                t_emu,
                emulator[f"delivered_{name}_{unit}"],
                where="post",
                lw=0.8,
                ls="--",
                color="black",
                label="delivered (pump)",
            )
        ax.set(ylabel=f"{name} ({unit.replace('_', '/')})")
        ax.legend(loc="upper right", fontsize="small")
    if theta:
        ax = axes[3, 0]
        for column, label in _THETA:
            values = controller[column]
            first = next((v for v in values if not math.isnan(v)), math.nan)
            ax.step(t_ctl, [v / first for v in values], where="post", label=label)
        ax.set(ylabel="theta / first value")
        ax.legend(loc="upper right", fontsize="small")
    axes[-1, 0].set(xlabel="time (min)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
