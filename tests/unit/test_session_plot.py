"""``session.png`` from a session folder's records (tiva_hil.session_plot): the PNG written,
and the matplotlib figure read back (labels, colours, axes, legends) from the function that
builds it."""

from __future__ import annotations

import csv
from collections.abc import Iterator
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.image
import matplotlib.pyplot as plt
import pytest
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from bridge.recording import SessionRecorder
from protocols.session import FIGURE_FILE as FIGURE_NAME
from tiva_hil.session_plot import (
    MPC_REFERENCE_LABEL,
    build_session_figure,
    plot_session,
    recorded_theta_true,
)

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
            "y_ref": (50.0 if k < n // 2 else 47.5) if theta else "",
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
        # figsize (12, 11) with the theta panels, (12, 8) without
        assert (width_px, height_px) == (12 * DPI, (11 if theta else 8) * DPI)


def test_a_session_cut_short_still_gets_what_it_has(tmp_path: Path) -> None:
    _write(tmp_path / EMULATOR_CSV, _emulator(5))  # the controller never wrote its record
    path = _plot(tmp_path, "emulator only")
    assert path is not None and path.exists()


def test_no_records_no_figure(tmp_path: Path) -> None:
    assert _plot(tmp_path, "nothing") is None
    assert not (tmp_path / FIGURE_NAME).exists()


THETA_TRUE = (4.25, 11.6, 1.21)


@pytest.fixture
def mpc_figure(tmp_path: Path) -> Iterator[Figure]:
    _write(tmp_path / EMULATOR_CSV, _emulator(20))
    _write(tmp_path / CONTROLLER_CSV, _controller(20, True))
    fig = build_session_figure(
        tmp_path / EMULATOR_CSV, tmp_path / CONTROLLER_CSV, "mpc", theta_true=THETA_TRUE
    )
    assert fig is not None
    fig.canvas.draw()  # the layout, for the legends' places
    yield fig
    plt.close(fig)


def _labelled(ax: object) -> dict[str, Line2D]:
    return {ln.get_label(): ln for ln in ax.get_lines() if not ln.get_label().startswith("_")}


def _flat_at(ax: object, y: float) -> list[Line2D]:
    return [ln for ln in ax.get_lines() if len(set(ln.get_ydata())) == 1 and ln.get_ydata()[0] == y]


def test_the_guide_lines_are_labelled_the_target_and_the_bands(mpc_figure: Figure) -> None:
    bis = mpc_figure.axes[0]
    legend = [t.get_text() for t in bis.get_legend().get_texts()]
    assert {"target 50", "45-55 band", "40-60 band"} <= set(legend)
    for y in (40.0, 45.0, 50.0, 55.0, 60.0):
        assert len(_flat_at(bis, y)) == 1, y
        assert y in bis.get_yticks(), y  # the value on the BIS axis too
    lines = _labelled(bis)
    assert lines["45-55 band"].get_color() != lines["40-60 band"].get_color()
    assert lines["target 50"].get_linestyle() == "-"


def test_the_mpc_reference_is_named_so_the_target_is_the_target(mpc_figure: Figure) -> None:
    lines = _labelled(mpc_figure.axes[0])
    assert "reference" not in lines  # no unqualified "reference" beside the target
    reference = lines[MPC_REFERENCE_LABEL]
    assert "MPC internal" in MPC_REFERENCE_LABEL and "offset-corrected" in MPC_REFERENCE_LABEL
    assert min(reference.get_ydata()) == 47.5  # drawn as recorded: below the target
    assert set(lines["target 50"].get_ydata()) == {50.0}


def test_measured_shows_over_true(mpc_figure: Figure) -> None:
    lines = _labelled(mpc_figure.axes[0])
    true, measured = lines["true (patient)"], lines["measured (monitor)"]
    assert measured.get_zorder() > true.get_zorder()
    assert measured.get_linewidth() < true.get_linewidth()
    assert true.get_alpha() is not None and true.get_alpha() < 1.0
    assert matplotlib.colors.to_rgb(true.get_color()) != matplotlib.colors.to_rgb(
        measured.get_color()
    )
    bis_lines = [ln for ln in lines.values() if not ln.get_label().endswith(("band", "50"))]
    colours = [matplotlib.colors.to_rgb(ln.get_color()) for ln in bis_lines]
    assert len(set(colours)) == len(colours)


def test_theta_in_its_units_on_its_own_axes_beside_the_truth(mpc_figure: Figure) -> None:
    theta_axes = mpc_figure.axes[3:]
    assert [ax.get_ylabel() for ax in theta_axes] == ["C50p (ug/mL)", "C50r (ng/mL)", "gamma"]
    estimates = {"C50p (ug/mL)": {4.47, 3.1}, "C50r (ng/mL)": {19.3}, "gamma": {1.43}}
    for ax, true in zip(theta_axes, THETA_TRUE, strict=True):
        (truth,) = _flat_at(ax, true)
        assert truth.get_label() == "true (patient)"
        (estimate,) = [ln for ln in ax.get_lines() if "estimate" in ln.get_label()]
        assert set(estimate.get_ydata()) == estimates[ax.get_ylabel()]  # absolute, not a ratio
        assert estimate.get_zorder() > truth.get_zorder()
    # ug/mL and ng/mL never share an axis: no axis but the theta ones holds either
    units = [ax.get_ylabel() for ax in mpc_figure.axes]
    assert sum("ug/mL" in u for u in units) == sum("ng/mL" in u for u in units) == 1


def test_every_legend_is_outside_its_data(mpc_figure: Figure) -> None:
    legends = [(ax, ax.get_legend()) for ax in mpc_figure.axes if ax.get_legend() is not None]
    assert len(legends) == 4  # BIS, both drugs, the theta row
    renderer = mpc_figure.canvas.get_renderer()
    for ax, legend in legends:
        box, data = legend.get_window_extent(renderer), ax.get_window_extent(renderer)
        assert box.x0 >= data.x1, ax.get_ylabel()  # right of the data area
    width_px = mpc_figure.get_size_inches()[0] * mpc_figure.dpi
    assert all(lg.get_window_extent(renderer).x1 <= width_px for _, lg in legends)  # not cut


def test_the_true_theta_comes_from_the_emulators_recording(tmp_path: Path) -> None:
    with SessionRecorder(tmp_path, "emulator") as rec:
        rec.log_values(0.0, {"theta/c50p_ug_ml/true": 4.25, "theta/c50r_ng_ml/true": 11.6})
        rec.log_values(0.0, {"theta/gamma/true": 1.21})
        rec.log_values(1.0, {"theta/c50p_ug_ml/true": 9.0})
    assert recorded_theta_true(tmp_path / "emulator.rrd") == THETA_TRUE
    assert recorded_theta_true(tmp_path / "nothing.rrd") is None
    _write(tmp_path / EMULATOR_CSV, _emulator(20))
    _write(tmp_path / CONTROLLER_CSV, _controller(20, True))
    assert _plot(tmp_path, "from the recording") == tmp_path / FIGURE_NAME
