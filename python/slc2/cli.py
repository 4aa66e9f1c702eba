"""The ``slc2`` command. Each subcommand lives in ``slc2/commands/<name>.py`` and exposes
``register(subparsers)``; heavy imports (torch, open3d) happen inside the command, so ``--help`` is fast."""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
import threading
import warnings

from ._version import __version__
from .commands import CLIError

# Order is the order shown in --help.
COMMANDS = ["demo", "run", "report", "info", "synth", "convert", "eval", "pgo", "sweep"]


class _Parser(argparse.ArgumentParser):
    """argparse with its errors in one stderr line (argparse prints the usage block first), exit status 2.
    Subcommand parsers are made of the same class (``add_subparsers`` uses the parent's type)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="slc2",
        description="SLC2-SLAM: NeRF SLAM with semantic-guided loop closure on shared latent codes.",
    )
    parser.add_argument("--version", action="version", version=f"slc2 {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"slc2.commands.{name}").register(sub)
    return parser


def _terminate(signum, frame):
    # SIGTERM unwinds like Ctrl-C (SystemExit passes every ``except Exception``), so the ``finally`` and
    # ``except BaseException`` clean-ups of half-written output run; 128 + 15 is the shell's status for it.
    raise SystemExit(128 + signum)


def _silence_stdout() -> None:
    """Point stdout at /dev/null so the interpreter's final flush does not raise again on a closed pipe."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass


def _interruption(exc: BaseException) -> BaseException | None:
    """The KeyboardInterrupt or SystemExit that ``exc`` is or was raised from, if any."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, (KeyboardInterrupt, SystemExit)):
            return exc
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return None


def _one_line_warning(command: str):
    def show(message, category, filename, lineno, file=None, line=None):
        print(f"slc2 {command}: warning: {message}", file=sys.stderr, flush=True)

    return show


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = ["slc2", *(sys.argv[1:] if argv is None else argv)]  # recorded by `slc2 run` for its report
    if args.command is None:
        parser.print_help()
        return 0
    # Signal handlers can only be set from the main thread (tests may call main() from others).
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminate) if main_thread else None
    try:
        with warnings.catch_warnings():
            # library warnings (a skipped frame, default intrinsics) as one stderr line, not file:line + source
            warnings.showwarning = _one_line_warning(args.command)
            status = int(args.func(args) or 0)
            sys.stdout.flush()  # inside the try: a reader that closed the pipe (| head) is not an error
        return status
    except CLIError as exc:
        print(f"slc2 {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        _silence_stdout()
        return 128 + signal.SIGPIPE
    except (KeyboardInterrupt, SystemExit, Exception) as exc:
        # A signal that lands inside a C extension's import comes back as "ImportError: initialization
        # failed" caused by our exception: look through the chain for the interruption.
        cause = _interruption(exc)
        # A command that stopped cleanly says where it stopped and how to go on (slc2 run: the resume command).
        if isinstance(cause, KeyboardInterrupt):
            print(f"slc2 {args.command}: interrupted" + (f": {cause}" if str(cause) else ""), file=sys.stderr)
            return 130
        if isinstance(cause, SystemExit) and cause.code == 128 + signal.SIGTERM:
            said = getattr(cause, "message", "")
            print(f"slc2 {args.command}: terminated" + (f": {said}" if said else ""), file=sys.stderr)
            return 128 + signal.SIGTERM
        raise
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
