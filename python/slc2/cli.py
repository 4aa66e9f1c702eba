"""The ``slc2`` command. Each subcommand lives in ``slc2/commands/<name>.py`` and exposes
``register(subparsers)``; heavy imports (torch, open3d) happen inside the command, so ``--help`` is fast."""

from __future__ import annotations

import argparse
import importlib
import sys

from ._version import __version__

# Order is the order shown in --help.
COMMANDS = ["demo", "run", "info", "synth", "eval", "pgo"]


class CLIError(Exception):
    """An error meant for the user: printed as one line, exit status 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="slc2",
        description="SLC2-SLAM: NeRF SLAM with semantic-guided loop closure on shared latent codes.",
    )
    parser.add_argument("--version", action="version", version=f"slc2 {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"slc2.commands.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except CLIError as exc:
        print(f"slc2 {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
