"""The life of a run folder: what state a folder is in, which command finishes it, and stopping at a frame.

Every state a run can leave its folder in is one that a command finishes:

==============  ==========================================================  ==========================
state           what is there                                               finished by
==============  ==========================================================  ==========================
``empty``       nothing, or what a run that never reached its first         ``slc2 run`` (a rerun)
                checkpoint left (``config.yaml``, temp files)
``unfinished``  a checkpoint of frame k < n (stopped, interrupted, failed)   ``slc2 run --resume DIR``
``outputs``     the final checkpoint but not ``run.json`` (stopped while     ``slc2 run --resume DIR``
                writing the mesh, metrics or report)
``complete``    ``run.json``                                                ``--overwrite`` to redo it
``foreign``     files that are not a run's                                  another ``--out``
==============  ==========================================================  ==========================
"""

from __future__ import annotations

import shlex
import shutil
import signal
import threading
from dataclasses import dataclass
from pathlib import Path

#: What a run that never reached its first checkpoint may leave: a rerun may write over these.
LEFTOVERS = ("config.yaml",)


@dataclass
class FolderState:
    """``kind``: one of the module docstring's states; ``next_frame`` / ``total``: the checkpoint's frame and
    the run's frame count where there is a checkpoint."""

    kind: str
    next_frame: int | None = None
    total: int | None = None


def resume_command(out: Path, *extra: str) -> str:
    return " ".join(["slc2", "run", "--resume", shlex.quote(str(out)), *extra])


def folder_state(out: Path) -> FolderState:
    """The state of ``out`` (see the module docstring)."""
    out = Path(out)
    if not out.is_dir():
        return FolderState("empty")
    names = {p.name for p in out.iterdir()}
    if "run.json" in names:
        return FolderState("complete")
    if "checkpoint.pt" in names:
        from .checkpoint import CheckpointError, load_checkpoint

        try:
            meta = load_checkpoint(out)["meta"]
        except CheckpointError:
            return FolderState("foreign")
        kind = "outputs" if meta.get("finished") else "unfinished"
        return FolderState(kind, meta.get("next_frame"), meta.get("frames_total"))
    if all(n in LEFTOVERS or (n.startswith(".") and n.endswith((".tmp", ".pt"))) for n in names):
        return FolderState("empty")
    return FolderState("foreign")


def refusal(out: Path, state: FolderState) -> str | None:
    """The one-line reason a fresh run may not write into ``out`` (None: it may)."""
    if state.kind == "empty":
        return None
    if state.kind == "unfinished":
        at = f" (stopped at frame {state.next_frame} of {state.total})" if state.next_frame is not None else ""
        return (f"{out} holds an unfinished run{at}: resume it with `{resume_command(out)}`, start over with "
                "--overwrite, or choose another --out")
    if state.kind == "outputs":
        return (f"{out} holds a run whose outputs were not all written: finish them with "
                f"`{resume_command(out)}`, start over with --overwrite, or choose another --out")
    if state.kind == "complete":
        return f"{out} holds a finished run: use --overwrite to replace it, or another --out"
    return f"{out} is not empty and holds no slc2 run: choose another --out (or --overwrite)"


def disk_full_message(path: Path) -> str:
    """``"PATH: no space left on device (12 MB free under DIR)"``."""
    path = Path(path)
    base = path if path.is_dir() else path.parent
    while not base.exists() and base != base.parent:
        base = base.parent
    try:
        free = f"{shutil.disk_usage(base).free / 1e6:.0f} MB free under {base}"
    except OSError:
        free = "free space unknown"
    return f"{path}: no space left on device ({free})"


class RunInterrupted(KeyboardInterrupt):
    """Ctrl-C at a frame boundary: the checkpoint of that frame is written; the message says how to resume."""


class RunTerminated(SystemExit):
    """SIGTERM at a frame boundary (exit status 143), as :class:`RunInterrupted`."""

    def __init__(self, message: str):
        super().__init__(128 + signal.SIGTERM)
        self.message = message

    def __str__(self) -> str:
        return self.message


class DeferredSignals:
    """Within the block, the first SIGINT or SIGTERM only records itself (``signum``), so the loop can stop at
    the next frame boundary with a consistent checkpoint; a second one acts at once, as it would have. Outside
    the main thread (where handlers cannot be set) it does nothing."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous: dict = {}

    def _handler(self, signum, frame):
        if self.signum is not None:  # the second one: do what the previous handler would have done
            self._restore()
            prev = self._previous_of.get(signum)
            if callable(prev):
                prev(signum, frame)
            raise KeyboardInterrupt
        self.signum = signum

    def _restore(self) -> None:
        for s, h in self._previous.items():
            signal.signal(s, h)
        self._previous = {}

    def __enter__(self) -> DeferredSignals:
        self._previous_of = {}
        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                self._previous[s] = self._previous_of[s] = signal.signal(s, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        self._restore()
