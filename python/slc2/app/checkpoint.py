"""Checkpoints of a run: ``checkpoint.pt`` in the run folder, written atomically, loadable with
``torch.load(weights_only=True)`` (tensors, numbers, strings, lists and dicts only)."""

from __future__ import annotations

import errno
from pathlib import Path

import torch

from .._atomic import atomic_path, is_disk_full

NAME = "checkpoint.pt"


class CheckpointError(ValueError):
    """A checkpoint is missing or unreadable (the message names the file)."""

FORMAT = 1


def save_checkpoint(run_dir: Path, state: dict, meta: dict) -> Path:
    """Write ``{"format", "meta", "state"}`` to ``run_dir/checkpoint.pt`` (temp name, then rename)."""
    path = Path(run_dir) / NAME
    try:
        with atomic_path(path, suffix=".pt") as tmp:
            torch.save({"format": FORMAT, "meta": meta, "state": state}, tmp)
    except RuntimeError as exc:
        if is_disk_full(exc):  # torch's writer says "file write failed": name the file as an OSError would
            raise OSError(errno.ENOSPC, "No space left on device", str(path)) from exc
        raise
    return path


def load_checkpoint(run_dir: Path) -> dict:
    """Read ``run_dir/checkpoint.pt``; ``CheckpointError`` naming the file when it is missing or unreadable."""
    path = Path(run_dir) / NAME
    if not path.is_file():
        raise CheckpointError(f"{path}: no checkpoint to resume from")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # any unpickling failure means a foreign or damaged file
        raise CheckpointError(f"{path}: not a readable slc2 checkpoint ({type(exc).__name__})") from None
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an slc2 checkpoint of format {FORMAT}")
    return ck
