"""``tiva-hil keygen``: a new key in a 0600 file, never printed; an existing file kept unless
--force."""

from __future__ import annotations

from pathlib import Path

import pytest

from bridge.secure_bus import read_key_file
from tiva_hil import cli


def test_keygen_writes_a_0600_key_and_keeps_an_existing_one(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("TIVA_HIL_STATE_DIR", str(tmp_path / "state"))
    assert cli.main(["keygen"]) == 0
    default = tmp_path / "state" / "tiva-can.key"
    key = read_key_file(default)
    assert default.stat().st_mode & 0o777 == 0o600
    out = capsys.readouterr().out
    assert str(default) in out and key.hex() not in out
    assert cli.main(["keygen"]) == 2
    assert "exists; --force replaces it" in capsys.readouterr().err
    assert read_key_file(default) == key
    assert cli.main(["keygen", "--force"]) == 0
    assert read_key_file(default) != key
    other = tmp_path / "bench" / "can.key"
    assert cli.main(["keygen", "--key-file", str(other)]) == 0
    assert len(read_key_file(other)) == 16
