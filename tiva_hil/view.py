"""``tiva-hil view SESSION``: open the rerun viewer on a session's recordings.

The session folder holds one ``.rrd`` per process (``emulator.rrd``, ``controller.rrd``: one
recording, merged by the viewer) and, after ``tiva-hil replay``, ``replay.rrd`` (a recording of
its own). Every ``.rrd`` in the folder is opened, in that order. The viewer is the ``rerun``
executable that ships with rerun-sdk (beside this Python, else on PATH), with its server bound
to 127.0.0.1. Where no display is available (neither DISPLAY nor WAYLAND_DISPLAY on Linux), or
with ``--print``, the exact command is printed instead, to run where there is one. (The viewer
keeps its own settings: ``rerun analytics disable`` turns off its anonymous usage reports.)
"""

from __future__ import annotations

import argparse
import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

from protocols.session import RRD_FILES

__all__ = ["has_display", "register", "session_files", "viewer_command"]


def session_files(session_dir: Path) -> list[Path]:
    """The session's ``.rrd`` files: the known ones in :data:`RRD_FILES` order, then any
    other, by name.

    Raises
    ------
    FileNotFoundError
        ``session_dir`` is not a folder, or holds no ``.rrd`` file.
    """
    session_dir = Path(session_dir)
    if not session_dir.is_dir():
        raise FileNotFoundError(f"SESSION: {str(session_dir)!r} is not a folder")
    order = {name: i for i, name in enumerate(RRD_FILES.values())}
    files = sorted(session_dir.glob("*.rrd"), key=lambda p: (order.get(p.name, len(order)), p.name))
    if not files:
        raise FileNotFoundError(f"SESSION: {str(session_dir)!r} holds no .rrd file")
    return files


def _rerun_executable() -> str:
    beside = Path(sys.executable).with_name("rerun")
    if beside.is_file() and os.access(beside, os.X_OK):
        return str(beside)
    return shutil.which("rerun") or "rerun"


def viewer_command(files: list[Path]) -> list[str]:
    """The command that opens the viewer on ``files`` (its server on 127.0.0.1 only)."""
    return [_rerun_executable(), "--bind", "127.0.0.1", *(str(f) for f in files)]


def has_display(environ: dict[str, str] | os._Environ[str] | None = None) -> bool:
    """True where a window can open: on Linux and the BSDs, DISPLAY or WAYLAND_DISPLAY is set."""
    env = os.environ if environ is None else environ
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(env.get("DISPLAY") or env.get("WAYLAND_DISPLAY"))


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "view",
        help="open the rerun viewer on a session's recordings",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("session", type=Path, metavar="SESSION", help="the session folder")
    p.add_argument("--print", action="store_true", help="print the command, do not run it")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    try:
        files = session_files(args.session)
    except FileNotFoundError as error:
        print(f"tiva-hil view: {error}", file=sys.stderr)
        return 2
    command = viewer_command(files)
    if args.print or not has_display():
        if not args.print:
            print(
                "no display (DISPLAY / WAYLAND_DISPLAY unset); run this where there is one:",
                file=sys.stderr,
            )
        print(shlex.join(command))
        return 0
    return subprocess.run(command, check=False).returncode
