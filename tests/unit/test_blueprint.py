"""The rerun blueprint and series styles (bridge.recording): read back from the Python blueprint
and from a recording's static data (rerun's own reader), what a user sees in each view: the
target 50 and the 45-55 and 40-60 bands labelled as such, the MPC's internal reference named so
and out of the clinician's BIS, theta in its units beside the truth, the selected model,
distinct colours in every view (none near white: the viewer has a light and a dark theme), the
measured BIS visible over the true one, ug/mL and ng/mL never on one axis, INFUSING green and
ALARM red, legends in the corner the induction leaves free."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import pytest
import rerun.blueprint as rrb
from rerun.chunk import RrdReader

from bridge.recording import (
    BIS_GUIDE_LINES,
    Paths,
    SessionRecorder,
    default_blueprint,
    pump_paths,
)
from tests.unit import _blueprint
from tests.unit._rrd_read import read_recording, scalars

Style = dict[str, dict[str, list[Any]]]


def _rgba(packed: int) -> tuple[int, int, int, int]:
    return ((packed >> 24) & 255, (packed >> 16) & 255, (packed >> 8) & 255, packed & 255)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Style]:
    """Three ticks of both sides through the recorder, and every entity's static style:
    {entity: {component: values}}."""
    folder = tmp_path_factory.mktemp("styles")
    with SessionRecorder(folder, "emulator") as emu:
        for t in range(3):
            emu.log_emulator_step(
                float(t),
                bis_true=90.0 - t,
                ce_propofol_ug_ml=0.1 * t,
                cp_propofol_ug_ml=0.3 * t,
                ce_remifentanil_ng_ml=0.2 * t,
                cp_remifentanil_ng_ml=0.5 * t,
                theta_true=(4.47, 19.3, 1.43),
                delivered_propofol_mg_s=1.0,
                delivered_remifentanil_ug_s=2.0,
                delivered_propofol_ml_h=180.0,
                delivered_remifentanil_ml_h=144.0,
                propofol_state="INFUSING" if t < 2 else "ALARM",
                remifentanil_state="INFUSING",
                propofol_alarms=0,
                remifentanil_alarms=0,
                monitor_bis=90.0 - t,
                sqi_pct=95.0,
                bis_valid=True,
                propofol_volume_infused_ml=0.05 * t,
                remifentanil_volume_infused_ml=0.04 * t,
            )
    with SessionRecorder(folder, "controller") as ctrl:
        for t in range(3):
            ctrl.log_controller_step(
                float(t),
                bis_measured=90.0 - t,
                propofol_mg_s=1.0,
                remifentanil_ug_s=2.0,
                propofol_ml_h=180.0,
                remifentanil_ml_h=144.0,
                bis_filtered=89.0 - t,
                y_ref=47.0,
                model_index=22,
                theta=(4.0, 18.0, 1.5),
                criterion=[1.0] * 45,
                predicted_bis=[50.0] * 3,
                solver_status="Solve_Succeeded",
                step_time_s=0.01,
            )
    style: Style = {}
    for name in ("emulator.rrd", "controller.rrd"):
        for chunk in RrdReader(folder / name).stream():
            if not chunk.is_static:
                continue
            batch = chunk.to_record_batch()
            for column in batch.schema.names:
                if column.startswith(("SeriesLines:", "StateConfiguration:")):
                    (row,) = batch.column(column).to_pylist()
                    style.setdefault(chunk.entity_path.strip("/"), {})[column] = row
    return folder, style


def _entities(folder: Path) -> set[str]:
    return {
        chunk.entity_path.strip("/")
        for name in ("emulator.rrd", "controller.rrd")
        for chunk in RrdReader(folder / name).stream()
        if not chunk.is_static or chunk.entity_path.endswith("/state")
    }


def test_the_guide_lines_are_labelled_as_the_target_and_the_bands(recorded: tuple) -> None:
    folder, style = recorded
    _, rows = scalars(read_recording(folder / "controller.rrd"), Paths.BIS_TARGET_BAND)
    assert {tuple(r) for r in rows} == {BIS_GUIDE_LINES} == {(40.0, 45.0, 50.0, 55.0, 60.0)}
    names = style[Paths.BIS_TARGET_BAND]["SeriesLines:names"]
    assert len(names) == 5
    labels = dict(zip(BIS_GUIDE_LINES, names, strict=True))
    assert labels[50.0] == "target 50"
    for value, band in ((40.0, "40-60"), (60.0, "40-60"), (45.0, "45-55"), (55.0, "45-55")):
        assert f"band {band}" in labels[value] and labels[value].endswith(f"{value:g}"), value
    colors = style[Paths.BIS_TARGET_BAND]["SeriesLines:colors"]
    assert colors[0] == colors[4] and colors[1] == colors[3]  # a band's two edges alike
    assert len({colors[0], colors[1], colors[2]}) == 3  # the target and the two bands differ


def test_the_mpc_reference_is_named_so_and_not_in_the_clinicians_bis(recorded: tuple) -> None:
    _, style = recorded
    (name,) = style[Paths.BIS_REFERENCE]["SeriesLines:names"]
    assert name.startswith("MPC internal reference") and "target" in name  # "not the target"
    (bis,) = [v for v in _blueprint.views(_blueprint.tab("Clinician")) if v.origin == "/bis"]
    every_bis = [Paths.BIS_TRUE, Paths.BIS_MEASURED, Paths.BIS_FILTERED, Paths.BIS_REFERENCE]
    assert _blueprint.shown(bis, [*every_bis, Paths.BIS_TARGET_BAND]) == sorted(
        [Paths.BIS_TRUE, Paths.BIS_MEASURED, Paths.BIS_TARGET_BAND]
    )
    engineer = [v for v in _blueprint.views(_blueprint.tab("Control engineer"))]
    (engineer_bis,) = [v for v in engineer if v.origin == "/bis"]
    assert _blueprint.shown(engineer_bis, every_bis) == sorted(every_bis)


def test_theta_in_its_units_beside_the_truth_and_the_selected_model(recorded: tuple) -> None:
    folder, style = recorded
    entities = _entities(folder)
    engineer = list(_blueprint.views(_blueprint.tab("Control engineer")))
    for quantity, unit in (("c50p_ug_ml", "ug/mL"), ("c50r_ng_ml", "ng/mL"), ("gamma", "")):
        (view,) = [v for v in engineer if v.origin == f"/theta/{quantity}"]
        true, estimate = f"theta/{quantity}/true", f"theta/{quantity}/estimate"
        assert _blueprint.shown(view, entities) == sorted([true, estimate])
        assert unit in view.name
        (true_name,) = style[true]["SeriesLines:names"]
        (estimate_name,) = style[estimate]["SeriesLines:names"]
        assert "true" in true_name and "estimate" in estimate_name
        assert unit in true_name and unit in estimate_name
    (model,) = [v for v in engineer if _blueprint.shown(v, [Paths.MODEL_INDEX])]
    assert "Selected model" in model.name
    assert "selected model" in style[Paths.MODEL_INDEX]["SeriesLines:names"][0]


def test_every_view_has_distinct_colours_none_near_white(recorded: tuple) -> None:
    folder, style = recorded
    entities = _entities(folder)
    blueprint = default_blueprint()
    checked = 0
    for tab in blueprint.root_container.contents:
        for view in _blueprint.views(tab):
            colours: dict[tuple[int, ...], str] = {}
            for entity in _blueprint.shown(view, entities):
                for packed in style.get(entity, {}).get("SeriesLines:colors", []):
                    rgba = _rgba(packed)
                    assert not all(c > 200 for c in rgba[:3]), (view.name, entity, rgba)
                    other = colours.setdefault(rgba, entity)
                    assert other == entity, f"{view.name}: {entity} and {other} share {rgba}"
                    checked += 1
    assert checked > 30


def test_the_measured_bis_shows_over_the_true_one(recorded: tuple) -> None:
    _, style = recorded
    (true_width,) = style[Paths.BIS_TRUE]["SeriesLines:widths"]
    (measured_width,) = style[Paths.BIS_MEASURED]["SeriesLines:widths"]
    (true_colour,) = map(_rgba, style[Paths.BIS_TRUE]["SeriesLines:colors"])
    (measured_colour,) = map(_rgba, style[Paths.BIS_MEASURED]["SeriesLines:colors"])
    # the true BIS wide and translucent under the measured one, thin and opaque
    assert true_width >= 2 * measured_width
    assert true_colour[3] < 200 and measured_colour[3] == 255


def test_ug_ml_and_ng_ml_never_share_a_view(recorded: tuple) -> None:
    folder, _ = recorded
    entities = _entities(folder)
    concentration_views = 0
    for tab in default_blueprint().root_container.contents:
        for view in _blueprint.views(tab):
            shown = _blueprint.shown(view, entities)
            ug = [e for e in shown if e.endswith("_ug_ml") or "/c50p_ug_ml/" in e]
            ng = [e for e in shown if e.endswith("_ng_ml") or "/c50r_ng_ml/" in e]
            assert not (ug and ng), (view.name, ug, ng)
            concentration_views += bool(ug or ng)
    assert concentration_views >= 4  # Ce/Cp of each drug, C50p, C50r


def test_infusing_is_green_and_an_alarm_red(recorded: tuple) -> None:
    _, style = recorded
    for drug in ("propofol", "remifentanil"):
        config = style[pump_paths(drug).state]
        colours = dict(
            zip(
                config["StateConfiguration:values"],
                map(_rgba, config["StateConfiguration:colors"]),
                strict=True,
            )
        )
        infusing, alarm = colours["INFUSING"], colours["ALARM"]
        assert infusing[1] > infusing[0] + 40, infusing  # green, not red
        assert alarm[0] > alarm[1] + 100, alarm  # red


def test_legends_sit_where_the_induction_leaves_room() -> None:
    right_top, left_top = rrb.components.Corner2D.RightTop, rrb.components.Corner2D.LeftTop
    corners = {}
    for view in _blueprint.views(_blueprint.tab("Clinician")):
        legend = view.properties.get("PlotLegend") if hasattr(view, "properties") else None
        if legend is not None:
            corners[view.name] = legend.corner.as_arrow_array().to_pylist()[0]
    assert corners["BIS: patient, monitor, target 50"] == right_top.value
    assert corners["Propofol (mg/s)"] == corners["Remifentanil (ug/s)"] == right_top.value
    assert corners["Propofol Ce, Cp (ug/mL)"] == left_top.value
    assert corners["Remifentanil Ce, Cp (ng/mL)"] == left_top.value


def test_a_live_sink_without_a_viewer_takes_the_whole_blueprint(tmp_path: Path) -> None:
    """rerun's gRPC sink buffers a bounded number of messages while no viewer has connected,
    and ``set_sinks`` waits (unboundedly, in rerun's own code) for room for the blueprint: 92
    blueprint chunks fit in rerun-sdk 0.41, 94 do not. The recorder opened on a port where
    nobody listens must still open, log and close (a child process: a wait cannot hang the
    tests)."""
    script = textwrap.dedent(
        f"""
        import socket, warnings
        from pathlib import Path
        from bridge.recording import RecordingOptions, SessionRecorder
        s = socket.socket(); s.bind(("127.0.0.1", 0)); port = s.getsockname()[1]; s.close()
        url = f"rerun+http://127.0.0.1:{{port}}/proxy"
        warnings.simplefilter("ignore")
        options = RecordingOptions(connect_url=url)
        rec = SessionRecorder(Path({str(tmp_path)!r}), "controller", options)
        rec.log_controller_step(0.0, bis_measured=90.0, propofol_mg_s=0.0, remifentanil_ug_s=0.0)
        rec.close()
        print("closed")
        """
    )
    done = subprocess.run(
        [sys.executable, "-c", script],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
        cwd=Path(__file__).resolve().parents[2],
        env={**os.environ, "CI": "1"},
    )
    assert done.returncode == 0 and done.stdout.strip() == "closed", done.stderr[-2000:]
    rbl = tmp_path / "blueprint.rbl"
    default_blueprint().save("tiva-hil", str(rbl))
    reader = RrdReader(rbl)
    assert sum(1 for _ in reader.stream(store=reader.blueprints()[0])) <= 90  # some room left
