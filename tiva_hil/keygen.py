"""``tiva-hil keygen``: a new key of the secure profile (PROTOCOL.md section 9) for a bench.

Writes 128 random bits, hex, to a new file of mode 0600 (default: ``tiva-can.key`` in this
user's state folder, where ``tiva-emulator``, ``tiva-controller`` and ``tiva-bridge`` look when
they get no ``--key-file``). The key itself is never printed. Give every node of the bench the
same file (copied with its mode kept, e.g. ``install -m 0600``); make a new one for each
bench set-up, and keep it off shared folders.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bridge.hub_auth import HubAuthError
from bridge.secure_bus import create_key_file, default_key_path


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "keygen",
        help="a new key of the secure CAN profile, in a 0600 file",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--key-file",
        type=Path,
        default=None,
        metavar="PATH",
        help=f"where to write it (default {default_key_path()})",
    )
    p.add_argument(
        "--force", action="store_true", help="replace a key file that exists (its key is lost)"
    )
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    path: Path = args.key_file or default_key_path()
    if path.exists() and not args.force:
        print(
            f"tiva-hil keygen: error: key-file: {path} exists; --force replaces it (every node "
            "keyed with it must then get the new one)",
            file=sys.stderr,
        )
        return 2
    try:
        create_key_file(path)
    except (OSError, HubAuthError) as exc:
        print(f"tiva-hil keygen: error: key-file: cannot write {path}: {exc}", file=sys.stderr)
        return 2
    print(f"wrote a new 128-bit key to {path} (mode 0600)")
    return 0
