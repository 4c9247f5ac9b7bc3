"""The ``tiva-hil`` command. Each subcommand lives in its own module, which provides
``register(subparsers)``; the module is imported only when needed for its parser."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

#: subcommand modules, in help order
SUBCOMMAND_MODULES: tuple[str, ...] = (
    "tiva_hil.simulate",
    "tiva_hil.run",
    "tiva_hil.sessions",
    "tiva_hil.report",
    "tiva_hil.study",
    "tiva_hil.sweep",
    "tiva_hil.view",
    "tiva_hil.replay",
    "tiva_hil.campaign",
    "tiva_hil.keygen",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tiva-hil",
        description="Hardware-in-the-loop bench for closed-loop TIVA (propofol, remifentanil).",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in SUBCOMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
