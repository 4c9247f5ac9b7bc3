"""The layers of the README's "Architecture" section, as import-linter checks them.

The contracts live in ``pyproject.toml`` and run in ``make test``; these tests show that they
hold on the tree and that they do catch a forbidden import (on a copy of the packages).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("protocols", "patient_emulator", "controllers", "bridge", "tiva_hil")
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")


def _lint(where: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(LINT_IMPORTS), "--no-logo", "--no-cache"],
        cwd=where,
        env={"PYTHONPATH": str(where), "PATH": "/usr/bin:/bin"},
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


@pytest.fixture(scope="module")
def tree(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A copy of the project's packages and contracts, to break on purpose."""
    copy = tmp_path_factory.mktemp("layers")
    shutil.copy(ROOT / "pyproject.toml", copy)
    for package in PACKAGES:
        shutil.copytree(ROOT / package, copy / package, ignore=shutil.ignore_patterns("*.pyc"))
    return copy


def test_the_tree_keeps_every_contract(tree: Path) -> None:
    result = _lint(tree)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "BROKEN" not in result.stdout
    assert "Contracts: 6 kept, 0 broken." in result.stdout


@pytest.mark.parametrize(
    ("module", "line", "contract"),
    [
        # the wire must import no other package of the project
        ("protocols/ids.py", "import patient_emulator.pump", "on the cores on the wire"),
        # the patient must not know the controllers
        ("patient_emulator/pump.py", "import controllers.pid", "on the cores on the wire"),
        # a controller knows the patient's pure models only
        ("controllers/pid.py", "import patient_emulator.patient", "on the cores on the wire"),
        # the pure cores do no I/O
        ("controllers/pid.py", "import can", "do no I/O"),
        # an I/O adapter knows the wire, not the cores
        ("bridge/recording.py", "import controllers.base", "know the wire only"),
        # the pure models are the bottom of the patient
        ("patient_emulator/models/pd.py", "import patient_emulator.pump", "on the pure models"),
    ],
)
def test_a_forbidden_import_breaks_its_contract(
    tree: Path, module: str, line: str, contract: str
) -> None:
    path = tree / module
    original = path.read_text(encoding="utf-8")
    try:
        path.write_text(f"{line}  # noqa\n{original}", encoding="utf-8")
        result = _lint(tree)
    finally:
        path.write_text(original, encoding="utf-8")
    assert result.returncode != 0, result.stdout
    broken = [row for row in result.stdout.splitlines() if " BROKEN" in row]
    assert any(contract in row for row in broken), result.stdout
