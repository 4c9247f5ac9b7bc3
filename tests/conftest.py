"""Shared test configuration.

`require(condition, what, how)`: a test that needs a component CI provides must fail, not skip,
when CI=true and the component is missing; on a developer machine it skips and says how to
enable it.

Property tests (hypothesis) run without a deadline: a time limit per example is a timed
assertion, and on this loaded 2-core machine an example of a few ms can take a few hundred.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import settings

settings.register_profile("tiva-hil", deadline=None)
settings.load_profile("tiva-hil")

SHARED_DIR = Path(__file__).resolve().parents[1].parent / "shared"
PAS_DIR = SHARED_DIR / "reference" / "pas"

IN_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")


def require(condition: bool, what: str, how: str) -> None:
    """Skip (developer machine) or fail (CI=true) when a needed component is missing."""
    if condition:
        return
    message = f"{what} is missing: {how}"
    if IN_CI:
        pytest.fail(f"CI=true and {message}", pytrace=False)
    pytest.skip(message)


@pytest.fixture(scope="session")
def pas_dir() -> Path:
    """The reference simulator's vectors (../shared/reference/pas beside the repository)."""
    require(
        PAS_DIR.is_dir(),
        f"the reference vectors folder {PAS_DIR}",
        "check out the project beside its shared/ folder (CI lays it there)",
    )
    return PAS_DIR


@pytest.fixture(autouse=True)
def _no_leaked_virtual_bus() -> Iterator[None]:
    """Fail a test that leaves a python-can `virtual` bus open (python-can's own habit)."""
    from can.interfaces import virtual

    with virtual.channels_lock:
        before = {name: len(queues) for name, queues in virtual.channels.items()}
    yield
    with virtual.channels_lock:
        after = {name: len(queues) for name, queues in virtual.channels.items() if queues}
    before = {name: n for name, n in before.items() if n}
    assert after == before, f"a python-can virtual bus was left open: {before} -> {after}"
