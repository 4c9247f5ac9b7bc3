"""``session.png`` from a session folder's records (tiva_hil.session_plot)."""

from __future__ import annotations

import csv
from pathlib import Path

import matplotlib.image

from protocols.session import FIGURE_FILE as FIGURE_NAME
from tiva_hil.session_plot import plot_session

DPI = 110  # as session_plot saves
EMULATOR_CSV = Path("emulator") / "emulator.csv"
CONTROLLER_CSV = Path("controller") / "controller_steps.csv"


def _plot(out: Path, title: str) -> Path | None:
    return plot_session(out / FIGURE_NAME, out / EMULATOR_CSV, out / CONTROLLER_CSV, title)


def _write(path: Path, rows: list[dict[str, object]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def _emulator(n: int) -> list[dict[str, object]]:
    return [
        {
            "t_s": float(k),
            "bis_true": 97.4 - k,
            "bis_measured": 97.0 - k,
            "delivered_propofol_mg_s": 0.5,
            "delivered_remifentanil_ug_s": 1.0,
        }
        for k in range(n)
    ]


def _controller(n: int, theta: bool) -> list[dict[str, object]]:
    return [
        {
            "t_s": float(k),
            "propofol_mg_s": 0.5,
            "remifentanil_ug_s": 1.0,
            "y_ref": 50.0 if theta else "",
            "theta_c50p_ug_ml": (4.47 if k < n // 2 else 3.1) if theta else "",
            "theta_c50r_ng_ml": 19.3 if theta else "",
            "theta_gamma": 1.43 if theta else "",
        }
        for k in range(n)
    ]


def test_an_mpc_session_gets_four_panels_a_pid_session_three(tmp_path: Path) -> None:
    for name, theta in (("mpc", True), ("pid", False)):
        out = tmp_path / name
        _write(out / EMULATOR_CSV, _emulator(20))
        _write(out / CONTROLLER_CSV, _controller(20, theta))
        path = _plot(out, f"{name} session")
        assert path == out / FIGURE_NAME
        height_px, width_px, _ = matplotlib.image.imread(path).shape
        # figsize (9, 10) with the theta panel, (9, 8) without
        assert (width_px, height_px) == (9 * DPI, (10 if theta else 8) * DPI)


def test_a_session_cut_short_still_gets_what_it_has(tmp_path: Path) -> None:
    _write(tmp_path / EMULATOR_CSV, _emulator(5))  # the controller never wrote its record
    path = _plot(tmp_path, "emulator only")
    assert path is not None and path.exists()


def test_no_records_no_figure(tmp_path: Path) -> None:
    assert _plot(tmp_path, "nothing") is None
    assert not (tmp_path / FIGURE_NAME).exists()
