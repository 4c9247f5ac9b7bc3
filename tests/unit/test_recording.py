"""bridge.recording: a synthetic session of both sides written through the recorder API, read back
with rerun's own reader (rerun.chunk.RrdReader) and checked with ``rerun rrd verify``."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import time
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from bridge import recording
from bridge.recording import (
    APPLICATION_ID,
    BIS_GUIDE_LINES,
    Paths,
    RecordingOptions,
    SessionRecorder,
    check_connect_url,
    install_exit_handlers,
    pump_paths,
    session_recording_id,
)
from controllers.base import ControllerEvent, Diagnostics, EventKind, Fallback
from protocols import PumpAlarm, PumpState
from tests.unit._rrd_read import read_recording, scalars, texts, verify
from tiva_hil import cli
from tiva_hil.view import has_display, session_files, viewer_command

N_STEPS = 100
N_MODELS = 45
HORIZON = 30
REPO = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class Synthetic:
    """Per-step values of a synthetic session (independent of any model: random numbers)."""

    t_s: np.ndarray
    emu: dict[str, np.ndarray]
    ctrl: dict[str, np.ndarray]
    criterion: np.ndarray
    predicted: np.ndarray
    measured: list[float | None]
    model_index: np.ndarray
    propofol_state: list[PumpState]
    solver_status: list[str]
    alarms: np.ndarray


def synthetic(n: int = N_STEPS, seed: int = 7) -> Synthetic:
    rng = np.random.default_rng(seed)
    names_emu = [
        "bis",
        "ce_p",
        "cp_p",
        "ce_r",
        "cp_r",
        "dp",
        "dr",
        "dp_ml",
        "dr_ml",
        "sqi",
        "mon",
        "vol_p",
        "vol_r",
    ]
    names_ctrl = ["filt", "yref", "up", "ur", "up_ml", "ur_ml", "c50p", "c50r", "gamma", "dt"]
    emu = {k: rng.uniform(0.0, 100.0, n) for k in names_emu}
    ctrl = {k: rng.uniform(0.0, 100.0, n) for k in names_ctrl}
    measured: list[float | None] = [
        None if k % 17 == 5 else float(v) for k, v in enumerate(rng.uniform(0, 100, n))
    ]
    states = [
        PumpState.STOPPED if k < 3 else PumpState.INFUSING if k < 60 else PumpState.ALARM
        for k in range(n)
    ]
    status = [
        "Solve_Succeeded" if k < 40 or k >= 45 else "Maximum_Iterations_Exceeded" for k in range(n)
    ]
    alarms = np.where(np.arange(n) >= 60, int(PumpAlarm.OCCLUSION), 0)
    return Synthetic(
        t_s=np.arange(n) * 1.0,
        emu=emu,
        ctrl=ctrl,
        criterion=rng.uniform(0, 1e3, (n, N_MODELS)),
        predicted=rng.uniform(0, 100, (n, HORIZON)),
        measured=measured,
        model_index=rng.integers(0, N_MODELS, n),
        propofol_state=states,
        solver_status=status,
        alarms=alarms,
    )


THETA_TRUE = (4.47, 19.3, 1.43)


def write_emulator(rec: SessionRecorder, s: Synthetic) -> None:
    e = s.emu
    for k, t in enumerate(s.t_s):
        rec.log_emulator_step(
            float(t),
            bis_true=e["bis"][k],
            ce_propofol_ug_ml=e["ce_p"][k],
            cp_propofol_ug_ml=e["cp_p"][k],
            ce_remifentanil_ng_ml=e["ce_r"][k],
            cp_remifentanil_ng_ml=e["cp_r"][k],
            theta_true=THETA_TRUE,
            delivered_propofol_mg_s=e["dp"][k],
            delivered_remifentanil_ug_s=e["dr"][k],
            delivered_propofol_ml_h=e["dp_ml"][k],
            delivered_remifentanil_ml_h=e["dr_ml"][k],
            propofol_state=s.propofol_state[k],
            remifentanil_state=PumpState.INFUSING,
            propofol_alarms=PumpAlarm(int(s.alarms[k])),
            remifentanil_alarms=0,
            monitor_bis=None if k == 13 else e["mon"][k],
            sqi_pct=e["sqi"][k],
            bis_valid=k != 13,
            propofol_volume_infused_ml=e["vol_p"][k],
            remifentanil_volume_infused_ml=e["vol_r"][k],
        )


def write_controller(rec: SessionRecorder, s: Synthetic) -> None:
    c = s.ctrl
    for k, t in enumerate(s.t_s):
        rec.log_controller_step(
            float(t),
            bis_measured=s.measured[k],
            propofol_mg_s=c["up"][k],
            remifentanil_ug_s=c["ur"][k],
            propofol_ml_h=c["up_ml"][k],
            remifentanil_ml_h=c["ur_ml"][k],
            bis_filtered=c["filt"][k],
            y_ref=c["yref"][k],
            model_index=int(s.model_index[k]),
            theta=(c["c50p"][k], c["c50r"][k], c["gamma"][k]),
            criterion=s.criterion[k],
            predicted_bis=s.predicted[k],
            solver_status=s.solver_status[k],
            step_time_s=c["dt"][k] / 1e3,
        )
        if k == 40:
            rec.log_event(float(t), "fallback: shifted-plan", level="WARN")
        if k == 41:
            rec.log_event(float(t), "model switch 3 -> 4")


EMULATOR_SCALARS = {
    Paths.BIS_TRUE: "bis",
    Paths.CE_PROPOFOL_UG_ML: "ce_p",
    Paths.CP_PROPOFOL_UG_ML: "cp_p",
    Paths.CE_REMIFENTANIL_NG_ML: "ce_r",
    Paths.CP_REMIFENTANIL_NG_ML: "cp_r",
    Paths.DELIVERED_PROPOFOL_MG_S: "dp",
    Paths.DELIVERED_REMIFENTANIL_UG_S: "dr",
    pump_paths("propofol").delivered_ml_h: "dp_ml",
    pump_paths("remifentanil").delivered_ml_h: "dr_ml",
    Paths.MONITOR_SQI_PCT: "sqi",
    pump_paths("propofol").volume_infused_ml: "vol_p",
    pump_paths("remifentanil").volume_infused_ml: "vol_r",
}
CONTROLLER_SCALARS = {
    Paths.BIS_FILTERED: "filt",
    Paths.BIS_REFERENCE: "yref",
    Paths.COMMANDED_PROPOFOL_MG_S: "up",
    Paths.COMMANDED_REMIFENTANIL_UG_S: "ur",
    pump_paths("propofol").commanded_ml_h: "up_ml",
    pump_paths("remifentanil").commanded_ml_h: "ur_ml",
    Paths.THETA_C50P_ESTIMATE: "c50p",
    Paths.THETA_C50R_ESTIMATE: "c50r",
    Paths.THETA_GAMMA_ESTIMATE: "gamma",
}


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Synthetic, int, int]:
    """Both sides of one synthetic session (flushes every 7 steps: partial batches on close)."""
    folder = tmp_path_factory.mktemp("session")
    s = synthetic()
    before = time.time_ns()
    options = RecordingOptions(flush_every_steps=7)
    with SessionRecorder(folder, "emulator", options) as emu:
        write_emulator(emu, s)
    with SessionRecorder(folder, "controller", options) as ctrl:
        write_controller(ctrl, s)
    return folder, s, before, time.time_ns()


def _one(rows: list) -> np.ndarray:
    assert all(len(r) == 1 for r in rows)
    return np.array([r[0] for r in rows])


def test_both_files_are_one_recording_with_the_blueprint(session: tuple) -> None:
    folder, *_ = session
    ids = set()
    for name in ("emulator.rrd", "controller.rrd"):
        reader = RrdReader(folder / name)
        (entry,) = reader.recordings()
        assert entry.application_id == APPLICATION_ID
        ids.add(entry.recording_id)
        (blueprint,) = reader.blueprints()
        assert blueprint.application_id == APPLICATION_ID
        names = set()
        for chunk in reader.stream(store=blueprint):
            batch = chunk.to_record_batch()
            for column in batch.schema.names:
                if column.endswith(":display_name"):
                    names.update(v[0] for v in batch.column(column).to_pylist() if v)
        assert {
            "Clinician",
            "Control engineer",
            "Devices",
            "BIS: patient, monitor, target 50",
            "Events",
            "C50p (ug/mL): estimate vs true",
            "Criterion of every model",
            "Predicted BIS (+1..+N steps)",
            "Pump states",
        } <= names
    assert ids == {session_recording_id(folder)}


def test_emulator_streams_hold_every_step(session: tuple) -> None:
    folder, s, before, after = session
    rec = read_recording(folder / "emulator.rrd")
    for path, key in EMULATOR_SCALARS.items():
        t, rows = scalars(rec, path)
        np.testing.assert_array_equal(t, s.t_s, err_msg=path)
        np.testing.assert_array_equal(_one(rows), s.emu[key], err_msg=path)
    for path, value in zip(
        (Paths.THETA_C50P_TRUE, Paths.THETA_C50R_TRUE, Paths.THETA_GAMMA_TRUE),
        THETA_TRUE,
        strict=True,
    ):
        t, rows = scalars(rec, path)
        assert len(t) == N_STEPS and set(_one(rows)) == {value}
    # the monitor's BIS is missing where the monitor marked it invalid
    t, rows = scalars(rec, Paths.MONITOR_BIS)
    keep = np.arange(N_STEPS) != 13
    np.testing.assert_array_equal(t, s.t_s[keep])
    np.testing.assert_array_equal(_one(rows), s.emu["mon"][keep])
    _, rows = scalars(rec, Paths.MONITOR_BIS_VALID)
    np.testing.assert_array_equal(_one(rows), keep.astype(float))
    _, rows = scalars(rec, pump_paths("propofol").alarms)
    np.testing.assert_array_equal(_one(rows), s.alarms)
    # pump states: one StateChange per change
    state = rec[("/" + pump_paths("propofol").state, "StateChange:state")]
    assert [v[0] for v in state.values] == ["STOPPED", "INFUSING", "ALARM"]
    np.testing.assert_array_equal(state.sim_ns, [0, 3_000_000_000, 60_000_000_000])
    remi = rec[("/" + pump_paths("remifentanil").state, "StateChange:state")]
    assert [v[0] for v in remi.values] == ["INFUSING"]
    # an alarm change is an event
    assert texts(rec, "events/emulator", "TextLog:text") == ["propofol pump alarms: OCCLUSION"]
    assert texts(rec, "events/emulator", "TextLog:level") == ["WARN"]
    assert rec[("/events/emulator", "TextLog:text")].sim_ns[0] == 60 * 10**9
    # wall time: the monotonic clock from an epoch read at open, within the writing interval
    wall = rec[("/" + Paths.BIS_TRUE, "Scalars:scalars")].wall_ns
    assert np.all(np.diff(wall) >= 0) and before <= wall[0] and wall[-1] <= after


def test_controller_streams_hold_every_step(session: tuple) -> None:
    folder, s, _, _ = session
    rec = read_recording(folder / "controller.rrd")
    for path, key in CONTROLLER_SCALARS.items():
        t, rows = scalars(rec, path)
        np.testing.assert_array_equal(t, s.t_s, err_msg=path)
        np.testing.assert_array_equal(_one(rows), s.ctrl[key], err_msg=path)
    t, rows = scalars(rec, Paths.BIS_MEASURED)
    logged = [k for k, v in enumerate(s.measured) if v is not None]
    assert len(logged) < N_STEPS  # some were None: no row
    np.testing.assert_array_equal(t, s.t_s[logged])
    np.testing.assert_array_equal(_one(rows), [s.measured[k] for k in logged])
    t, rows = scalars(rec, Paths.CRITERION)
    assert len(rows) == N_STEPS and {len(r) for r in rows} == {N_MODELS}
    np.testing.assert_array_equal(np.array(rows), s.criterion)
    _, rows = scalars(rec, Paths.PREDICTED_BIS)
    np.testing.assert_array_equal(np.array(rows), s.predicted)
    _, rows = scalars(rec, Paths.MODEL_INDEX)
    np.testing.assert_array_equal(_one(rows), s.model_index)
    _, rows = scalars(rec, Paths.STEP_TIME_MS)
    np.testing.assert_allclose(_one(rows), s.ctrl["dt"], rtol=1e-15)
    _, rows = scalars(rec, Paths.BIS_TARGET_BAND)
    assert len(rows) == N_STEPS and {tuple(r) for r in rows} == {BIS_GUIDE_LINES}
    status = rec[("/" + Paths.SOLVER_STATUS, "StateChange:state")]
    assert [v[0] for v in status.values] == [
        "Solve_Succeeded",
        "Maximum_Iterations_Exceeded",
        "Solve_Succeeded",
    ]
    np.testing.assert_array_equal(status.sim_ns, np.array([0, 40, 45]) * 10**9)
    assert texts(rec, "events/controller", "TextLog:text") == [
        "fallback: shifted-plan",
        "model switch 3 -> 4",
    ]
    assert texts(rec, "events/controller", "TextLog:level") == ["WARN", "INFO"]


def test_every_file_verifies(session: tuple) -> None:
    folder, *_ = session
    for name in ("emulator.rrd", "controller.rrd"):
        result = verify(folder / name)
        assert result.returncode == 0, result.stderr


def test_unbatched_logging_records_the_same(session: tuple, tmp_path: Path) -> None:
    folder, s, _, _ = session
    with SessionRecorder(tmp_path, "controller", RecordingOptions(batched=False)) as rec:
        write_controller(rec, s)
    batched = read_recording(folder / "controller.rrd")
    unbatched = read_recording(tmp_path / "controller.rrd")
    assert batched.keys() == unbatched.keys()
    for key, column in batched.items():
        other = unbatched[key]
        np.testing.assert_array_equal(other.sim_ns, column.sim_ns, err_msg=str(key))
        assert other.values == column.values, key
    assert verify(tmp_path / "controller.rrd").returncode == 0


def test_controller_output_from_diagnostics(tmp_path: Path) -> None:
    event = ControllerEvent(t_s=4.0, step=1, kind=EventKind.FALLBACK, message="hold last rates")
    d = Diagnostics(
        t_s=4.0,
        step=1,
        bis_measured=61.5,
        bis_filtered=60.2,
        model_index=22,
        theta=(4.0, 18.0, 2.5),
        y_ref=49.0,
        predicted_bis=(60.0, 58.0),
        solver_status="ok",
        solve_time_s=0.012,
        fallback=Fallback.HOLD_LAST_RATES,
        events=(event,),
        criterion=tuple(float(i) for i in range(N_MODELS)),
    )
    with SessionRecorder(tmp_path, "controller") as rec:
        rec.log_controller_output(2.0, None, propofol_mg_s=0.5, remifentanil_ug_s=0.1)
        rec.log_controller_output(
            4.0,
            d,
            propofol_mg_s=0.5,
            remifentanil_ug_s=0.1,
            propofol_ml_h=90.0,
            remifentanil_ml_h=7.2,
        )
    r = read_recording(tmp_path / "controller.rrd")
    t, rows = scalars(r, Paths.THETA_GAMMA_ESTIMATE)
    assert list(t) == [4.0] and rows == [[2.5]]
    assert scalars(r, Paths.MODEL_INDEX)[1] == [[22.0]]
    assert scalars(r, Paths.BIS_MEASURED)[1] == [[61.5]]
    assert scalars(r, Paths.STEP_TIME_MS)[1] == [[12.0]]
    assert scalars(r, Paths.COMMANDED_PROPOFOL_MG_S)[1] == [[0.5], [0.5]]
    assert scalars(r, pump_paths("remifentanil").commanded_ml_h)[1] == [[7.2]]
    assert texts(r, "events/controller", "TextLog:text") == ["fallback: hold last rates"]
    assert texts(r, "events/controller", "TextLog:level") == ["WARN"]


def test_logging_after_close_is_dropped_and_counted(tmp_path: Path) -> None:
    rec = SessionRecorder(tmp_path, "controller")
    rec.close()
    rec.close()  # idempotent
    with pytest.warns(RuntimeWarning, match="after close"):
        rec.log_controller_step(0.0, bis_measured=50.0, propofol_mg_s=0.0, remifentanil_ug_s=0.0)
    assert rec.n_dropped_after_close == 1 and rec.closed
    assert verify(tmp_path / "controller.rrd").returncode == 0


def test_the_records_describe_their_fields_on_the_recording_entities() -> None:
    from controllers.supervisor import ControllerStep
    from patient_emulator.emulator_core import EmulatorRecord

    known = {v for k, v in vars(Paths).items() if k.isupper()}
    known |= {p for d in ("propofol", "remifentanil") for p in vars(pump_paths(d)).values()}
    for record in (EmulatorRecord, ControllerStep):
        names = {f.name for f in fields(record)}
        for name, _, path, how in record.ENTITIES:
            assert name in names and path in known and how in ("scalar", "state", "alarms"), name


def test_bad_input_is_refused_with_the_field() -> None:
    with pytest.raises(ValueError, match="side: 'pump'"):
        SessionRecorder(Path("/nonexistent"), "pump")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="flush_every_steps: must be an integer >= 1, got 0"):
        RecordingOptions(flush_every_steps=0)
    with pytest.raises(ValueError, match="write_file: False with no connect_url"):
        RecordingOptions(write_file=False)
    with pytest.raises(ValueError, match="drug: 'ketamine'"):
        pump_paths("ketamine")


def test_bad_times_and_levels_are_refused(tmp_path: Path) -> None:
    with SessionRecorder(tmp_path, "emulator") as rec:
        with pytest.raises(ValueError, match=r"t_s: must be finite and >= 0 s, got nan"):
            rec.log_event(float("nan"), "x")
        with pytest.raises(ValueError, match="level: 'LOUD'"):
            rec.log_event(0.0, "x", level="LOUD")
        rec.log_event(1.0, "still open")
    recorded = read_recording(tmp_path / "emulator.rrd")
    assert texts(recorded, "events/emulator", "TextLog:text") == ["still open"]


@pytest.mark.parametrize(
    ("url", "part"),
    [
        ("rerun+http://192.168.1.20:9876/proxy", "host '192.168.1.20'"),
        ("rerun+http://viewer.example:9876/proxy", "host 'viewer.example'"),
        ("http://127.0.0.1:9876/proxy", "scheme 'http'"),
        ("rerun+http://127.0.0.1:9876/", "path '/'"),
    ],
)
def test_connect_url_must_be_a_loopback_proxy(url: str, part: str) -> None:
    with pytest.raises(ValueError, match=f"connect_url: {part}"):
        check_connect_url(url)
    with pytest.raises(ValueError, match="connect_url"):
        RecordingOptions(connect_url=url)


@pytest.mark.parametrize(
    "url",
    [
        "rerun+http://127.0.0.1:9876/proxy",
        "rerun://localhost:9876/proxy",
        "rerun+http://127.0.0.7:9000/proxy",
        "rerun+http://[::1]:9876/proxy",
    ],
)
def test_connect_url_loopback_accepted(url: str) -> None:
    assert check_connect_url(url) == url


def test_recording_arguments() -> None:
    import argparse

    parser = argparse.ArgumentParser()
    recording.add_recording_arguments(parser)
    assert RecordingOptions.from_args(parser.parse_args([])) == RecordingOptions()
    live = RecordingOptions.from_args(parser.parse_args(["--connect"]))
    assert live.connect_url == recording.DEFAULT_CONNECT_URL and live.write_file
    only = RecordingOptions.from_args(
        parser.parse_args(["--connect", "rerun+http://127.0.0.1:9000/proxy", "--no-rrd"])
    )
    assert only == RecordingOptions(
        write_file=False, connect_url="rerun+http://127.0.0.1:9000/proxy"
    )


def test_recording_id_is_derived_from_the_folder(tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    assert session_recording_id(a) == session_recording_id(tmp_path / "x" / ".." / "a")
    assert session_recording_id(a) != session_recording_id(b)


# --------------------------------------------------------------------------- exit paths


def test_a_signal_during_a_step_is_handled_after_the_step(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The handler defers while a step is being logged: the process's handler sees it whole."""
    seen: list[int] = []
    rec = SessionRecorder(tmp_path, "controller", RecordingOptions(flush_every_steps=1000))
    original = signal.signal(signal.SIGUSR1, lambda signum, frame: seen.append(rec.n_steps))
    try:
        install_exit_handlers((signal.SIGUSR1,))
        install_exit_handlers((signal.SIGUSR1,))  # idempotent: chains once
        real_state = rec._state

        def state_then_signal(path: str, state: object) -> None:
            real_state(path, state)
            signal.raise_signal(signal.SIGUSR1)  # mid-step

        monkeypatch.setattr(rec, "_state", state_then_signal)
        rec.log_controller_step(
            2.0, bis_measured=50.0, propofol_mg_s=0.1, remifentanil_ug_s=0.2, solver_status="ok"
        )
        assert seen == [1]  # the whole step was logged when the process's handler ran
        assert not any(b.values for b in rec._buffers.values())  # and it was flushed
    finally:
        signal.signal(signal.SIGUSR1, original)
        recording._PREVIOUS_HANDLERS.pop(int(signal.SIGUSR1), None)
        rec.close()
    t, rows = scalars(read_recording(tmp_path / "controller.rrd"), Paths.BIS_MEASURED)
    assert list(t) == [2.0] and rows == [[50.0]]


CHILD = textwrap.dedent(
    """
    import signal
    import sys
    from pathlib import Path
    from bridge.recording import RecordingOptions, SessionRecorder, install_exit_handlers

    # Python's own SIGINT action even when started from a background job, which inherits SIGINT
    # ignored (and install_exit_handlers rightly leaves an ignored signal ignored)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    rec = SessionRecorder(Path(sys.argv[1]), "controller", RecordingOptions(flush_every_steps=7))
    install_exit_handlers()
    for k in range(1_000_000):
        rec.log_controller_step(
            2.0 * k, bis_measured=k % 100, propofol_mg_s=k * 1e-3, remifentanil_ug_s=k * 2e-3,
            criterion=[k + i for i in range(45)],
        )
        print(k + 1, flush=True)
    """
)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_process_killed_mid_session_leaves_a_complete_recording(
    tmp_path: Path, sig: signal.Signals
) -> None:
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(tmp_path)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert child.stdout is not None
    reported = 0
    for line in child.stdout:  # wait until the child has logged 50 steps
        reported = int(line)
        if reported >= 50:
            break
    child.send_signal(sig)
    rest = child.stdout.read()  # through the same buffered reader: no line is skipped
    assert child.stderr is not None
    err = child.stderr.read()
    child.wait(timeout=60)
    reported = int(rest.split()[-1]) if rest.split() else reported
    assert child.returncode == (143 if sig == signal.SIGTERM else -signal.SIGINT), err
    assert verify(tmp_path / "controller.rrd").returncode == 0
    r = read_recording(tmp_path / "controller.rrd")
    t, rows = scalars(r, Paths.BIS_MEASURED)
    # every step reported before the kill, at most the one logged after the last report
    assert reported <= len(t) <= reported + 1
    np.testing.assert_array_equal(t, 2.0 * np.arange(len(t)))
    np.testing.assert_array_equal(_one(rows), np.arange(len(t)) % 100)
    _, crit = scalars(r, Paths.CRITERION)
    assert len(crit) == len(t) and crit[-1] == [len(t) - 1 + i for i in range(45)]


# --------------------------------------------------------------------------- tiva-hil view


def test_view_lists_the_session_files_in_order(session: tuple, tmp_path: Path) -> None:
    folder, *_ = session
    assert [p.name for p in session_files(folder)] == ["emulator.rrd", "controller.rrd"]
    (tmp_path / "zz.rrd").touch()
    (tmp_path / "replay.rrd").touch()
    (tmp_path / "controller.rrd").touch()
    assert [p.name for p in session_files(tmp_path)] == ["controller.rrd", "replay.rrd", "zz.rrd"]
    command = viewer_command(session_files(folder))
    assert command[1:3] == ["--bind", "127.0.0.1"] and Path(command[0]).name == "rerun"
    assert command[3:] == [str(folder / "emulator.rrd"), str(folder / "controller.rrd")]


def test_view_without_display_prints_the_command(
    session: tuple, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    folder, *_ = session
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert not has_display()
    assert has_display({"WAYLAND_DISPLAY": "wayland-0"})
    assert cli.main(["view", str(folder)]) == 0
    out = capsys.readouterr()
    assert "no display" in out.err
    import shlex

    assert shlex.split(out.out.strip()) == viewer_command(session_files(folder))


def test_view_of_a_folder_without_recordings_fails(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(["view", str(tmp_path), "--print"]) == 2
    assert "holds no .rrd file" in capsys.readouterr().err
    assert cli.main(["view", str(tmp_path / "missing"), "--print"]) == 2
    assert "is not a folder" in capsys.readouterr().err


# --------------------------------------------------------------------------- the two cores


def test_an_in_process_session_of_the_two_cores(tmp_path: Path) -> None:
    """EmulatorCore and ControllerCore (MMPC) joined tick by tick as the bus joins them, logged
    through the record adapters: the recording holds every tick's record, theta equals the
    MMPC's diagnostics and the criterion of all 45 models is there at every controller step."""
    from controllers.registry import make_controller
    from controllers.supervisor import ControllerCore, PumpObservation, PumpSetup, TickInputs
    from patient_emulator.emulator_core import EmulatorCore
    from patient_emulator.models.pk import Covariates, Sex
    from patient_emulator.models.spec import nominal_spec
    from protocols import NmtCommand
    from protocols.descriptions import DrugCode

    spec = nominal_spec(Covariates(age_yr=35, height_cm=170, weight_kg=70, sex=Sex.FEMALE))
    pumps = (0x21, 0x22)
    emulator = EmulatorCore(spec)
    core = ControllerCore(
        make_controller("mmpc", spec),
        PumpSetup(0x21, DrugCode.PROPOFOL, 20_000, 1_200_000),
        PumpSetup(0x22, DrugCode.REMIFENTANIL, 50, 1_200_000),
    )
    emulator.boot()
    for node in (*pumps, 0x30):
        emulator.nmt_command(node, NmtCommand.START)
    records, steps, diagnostics = [], [], []
    with (
        SessionRecorder(tmp_path, "emulator") as emu_rec,
        SessionRecorder(tmp_path, "controller") as ctrl_rec,
    ):
        for tick in range(41):
            t = float(tick)
            readings = emulator.advance(t)
            inputs = TickInputs(
                t_s=t,
                bis1=readings.bis_proc1,
                bis1_received_t_s=t,
                bis3=readings.bis_proc3,
                pumps={
                    n: PumpObservation(readings.pump(n).status, readings.pump(n).volume)
                    for n in pumps
                },
                emcy=readings.propofol.emcy + readings.remifentanil.emcy,
            )
            out = core.on_tick(inputs)
            for command in out.commands:
                emulator.apply_command(command.node_id, command)
            emulator.heartbeat_received(0x01)
            record = emulator.record()
            d = out.diagnostics  # None on ticks where the controller did not run
            emu_rec.log_emulator_record(record, theta_true=spec.pd.theta)
            ctrl_rec.log_controller_tick(out.step, out.events, diagnostics=d)
            records.append(record)
            steps.append(out.step)
            diagnostics.append(d)
    ran = [k for k, st in enumerate(steps) if st.controller_ran]
    assert len(ran) == 20
    emu = read_recording(tmp_path / "emulator.rrd")
    t, rows = scalars(emu, Paths.BIS_TRUE)
    np.testing.assert_array_equal(t, np.arange(41.0))
    np.testing.assert_array_equal(_one(rows), [r.bis_true for r in records])
    _, rows = scalars(emu, pump_paths("propofol").volume_infused_ml)
    np.testing.assert_array_equal(_one(rows), [r.propofol_infused_ul / 1000 for r in records])
    _, rows = scalars(emu, Paths.MONITOR_BIS)
    np.testing.assert_array_equal(_one(rows), [r.bis_measured for r in records])
    assert texts(emu, pump_paths("propofol").state, "StateChange:state")[-1] == "INFUSING"
    ctrl = read_recording(tmp_path / "controller.rrd")
    t, rows = scalars(ctrl, Paths.THETA_C50P_ESTIMATE)
    logged = [k for k, st in enumerate(steps) if st.theta_c50p_ug_ml is not None]
    np.testing.assert_array_equal(t, logged)
    for path, i in (
        (Paths.THETA_C50P_ESTIMATE, 0),
        (Paths.THETA_C50R_ESTIMATE, 1),
        (Paths.THETA_GAMMA_ESTIMATE, 2),
    ):
        _, rows = scalars(ctrl, path)
        expected = [diagnostics[max(j for j in ran if j <= k)].theta[i] for k in logged]
        np.testing.assert_array_equal(_one(rows), expected, err_msg=path)
    t, rows = scalars(ctrl, Paths.CRITERION)
    np.testing.assert_array_equal(t, ran)
    np.testing.assert_array_equal(np.array(rows), [diagnostics[k].criterion for k in ran])
    assert {len(r) for r in rows} == {N_MODELS}
    _, rows = scalars(ctrl, Paths.PREDICTED_BIS)
    np.testing.assert_array_equal(np.array(rows), [diagnostics[k].predicted_bis for k in ran])
    _, rows = scalars(ctrl, pump_paths("remifentanil").commanded_ml_h)
    np.testing.assert_array_equal(_one(rows), [st.remifentanil_rate_ul_h / 1000 for st in steps])
    boot = texts(ctrl, "events/controller", "TextLog:text")[0]
    assert boot.startswith("boot 0x01: first rates")
    for name in ("emulator.rrd", "controller.rrd"):
        assert verify(tmp_path / name).returncode == 0


# --------------------------------------------------------------------------- live viewer


def _free_loopback_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # rerun's --save writes none
def test_live_to_a_viewer_and_to_the_file_at_once(tmp_path: Path) -> None:
    """--connect: rerun's own gRPC server (``rerun --bind 127.0.0.1 --port P --save FILE``, the
    viewer's server without a window) receives every step while the .rrd is written too."""
    import os
    import signal
    import socket

    from tests.unit._rrd_read import RERUN_CLI

    port = _free_loopback_port()
    saved = tmp_path / "viewer.rrd"
    server = subprocess.Popen(
        [str(RERUN_CLI), "--bind", "127.0.0.1", "--port", str(port), "--save", str(saved)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ, "CI": "1"},  # CI set: rerun's analytics stay off
        start_new_session=True,  # the `rerun` script starts the real binary: stop the group
    )
    try:
        for _ in range(600):  # wait (at most about 60 s) for the server to listen
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.1).close()
                break
            except OSError:
                time.sleep(0.1)
        else:
            pytest.fail(f"rerun's gRPC server did not listen on 127.0.0.1:{port}")
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        options = RecordingOptions(connect_url=url, flush_every_steps=9)
        with SessionRecorder(tmp_path / "session", "controller", options) as rec:
            for k in range(50):
                rec.log_controller_step(
                    2.0 * k, bis_measured=float(k), propofol_mg_s=0.1, remifentanil_ug_s=0.2
                )
        for _ in range(600):  # the server writes what it received (at most about 60 s)
            try:
                if len(scalars(read_recording(saved), Paths.BIS_MEASURED)[0]) == 50:
                    break
            except (OSError, KeyError, ValueError):
                pass
            time.sleep(0.1)
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=30)
    live = read_recording(saved)
    t, rows = scalars(live, Paths.BIS_MEASURED)
    np.testing.assert_array_equal(t, 2.0 * np.arange(50))
    np.testing.assert_array_equal(_one(rows), np.arange(50.0))
    assert RrdReader(saved).blueprints(), "the blueprint goes live too"
    ours = tmp_path / "session" / "controller.rrd"
    assert verify(ours).returncode == 0
    assert scalars(read_recording(ours), Paths.BIS_MEASURED)[1] == rows


def test_a_missing_live_viewer_is_a_warning_and_the_file_is_complete(tmp_path: Path) -> None:
    url = f"rerun+http://127.0.0.1:{_free_loopback_port()}/proxy"  # nobody listens there
    rec = SessionRecorder(tmp_path, "controller", RecordingOptions(connect_url=url))
    for k in range(10):
        rec.log_controller_step(
            2.0 * k, bis_measured=float(k), propofol_mg_s=0.0, remifentanil_ug_s=0.0
        )
    import re

    with pytest.warns(RuntimeWarning, match=re.escape(f"connect_url {url}: the viewer did not")):
        rec.close()
    assert verify(tmp_path / "controller.rrd").returncode == 0
    t, _ = scalars(read_recording(tmp_path / "controller.rrd"), Paths.BIS_MEASURED)
    assert len(t) == 10
