"""A user's own controller on the bench: ``--controller module:factory``, run by the controller
process exactly as the built-in ones (boot, sampling, uL/h conversion, pumps, records)."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest

from controllers.registry import check_controller_name, load_user_controller
from patient_emulator.models.spec import DEFAULT_COVARIATES, nominal_spec

USER_MODULE = '''
from controllers.base import Controller, Diagnostics, Rates, StepOutput


class BangBang(Controller):
    """Propofol at 2 ug/kg/s while BIS > 60, nothing below; every 5 s."""

    ts_s = 5.0
    first_rates = Rates(0.0, 0.0)

    def __init__(self, spec):
        super().__init__()
        self.weight_kg = spec.covariates.weight_kg

    def _step(self, bis, t_s, k):
        on = bis is not None and bis > 60.0
        rates = Rates(0.002 * self.weight_kg if on else 0.0, 0.0)
        return StepOutput(rates, Diagnostics(t_s=t_s, step=k, bis_measured=bis))


def make(spec):
    return BangBang(spec)


def not_a_controller(spec):
    return 42
'''


@pytest.fixture
def user_module(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    folder = tmp_path / "lab"
    folder.mkdir()
    (folder / "mylab_controllers.py").write_text(USER_MODULE, encoding="utf-8")
    monkeypatch.syspath_prepend(str(folder))
    return folder


def test_names_and_refusals(user_module: Path) -> None:
    assert check_controller_name("mmpc") == "mmpc"
    assert check_controller_name("mylab_controllers:make") == "mylab_controllers:make"
    with pytest.raises(ValueError, match=r"controller: 'mpc' is neither one of"):
        check_controller_name("mpc")
    spec = nominal_spec(DEFAULT_COVARIATES)
    assert load_user_controller("mylab_controllers:make", spec).ts_s == 5.0
    with pytest.raises(ValueError, match=r"cannot import 'no_such_lab'"):
        load_user_controller("no_such_lab:make", spec)
    with pytest.raises(ValueError, match=r"has no callable 'missing'"):
        load_user_controller("mylab_controllers:missing", spec)
    with pytest.raises(ValueError, match=r"returned a int, not a controllers.base.Controller"):
        load_user_controller("mylab_controllers:not_a_controller", spec)


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def _run(user_module: Path, controller: str, out: Path) -> subprocess.CompletedProcess[str]:
    """``tiva-hil run`` for 1 min with the user's module importable (PYTHONPATH)."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(user_module), *sys.path])}
    command = [sys.executable, "-m", "tiva_hil.cli", "run", "--no-progress", "--minutes", "1"]
    return subprocess.run(
        [*command, "--controller", controller, "--out", str(out)],
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )


def test_a_user_controller_runs_the_whole_session(user_module: Path, tmp_path: Path) -> None:
    out = tmp_path / "session"
    result = _run(user_module, "mylab_controllers:make", out)
    assert result.returncode == 0, result.stdout + result.stderr
    steps = _rows(out / "controller" / "controller_steps.csv")
    ran = [float(r["t_s"]) for r in steps if r["controller_ran"] == "True"]
    assert ran == [5.0 * k for k in range(1, 13)]  # its own 5 s sampling, first step at ts
    # 2 ug/kg/s x 70 kg = 0.14 mg/s of 20 mg/mL propofol = 25 200 uL/h, while BIS > 60
    on = [r for r in steps if float(r["propofol_mg_s"]) > 0.0]
    assert on and all(int(r["propofol_rate_ul_h"]) == 25_200 for r in on)
    emulator = {r["t_s"]: r for r in _rows(out / "emulator" / "emulator.csv")}
    for r in steps[1:]:  # the pump runs what the controller sent (one tick later on the bus)
        assert int(emulator[r["t_s"]]["propofol_rate_ul_h"]) in (0, 25_200)
    assert (out / "session.png").exists()


def test_a_controller_that_does_not_load_stops_the_session_with_its_reason(
    user_module: Path, tmp_path: Path
) -> None:
    out = tmp_path / "session"
    result = _run(user_module, "mylab_controllers:missing", out)
    assert result.returncode != 0
    log = (out / "controller.log").read_text(encoding="utf-8")
    assert "module 'mylab_controllers' has no callable 'missing'" in log


def test_a_user_controller_in_the_study_beside_the_pid(user_module: Path, tmp_path: Path) -> None:
    out = tmp_path / "study"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(user_module), *sys.path])}
    study = ["study", "--no-progress", "--patients", "3", "--seed", "1", "--jobs", "2"]
    controllers = ["--controllers", "pid,mylab_controllers:make"]
    result = subprocess.run(
        [sys.executable, "-m", "tiva_hil.cli", *study, *controllers, "--out", str(out)],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    rows = _rows(out / "metrics.csv")
    assert sorted({r["controller"] for r in rows}) == ["mylab_controllers:make", "pid"]
    assert len(rows) == 6
    table = (out / "table.md").read_text(encoding="utf-8")
    assert "| mylab_controllers:make |" in table and "| PID |" in table
