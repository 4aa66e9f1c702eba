"""The loop-detection protocol on a dataset folder: its keyframes read, methods named as on the command line
built, and :func:`slc2.eval.loops.evaluate_loops` run (``slc2 eval loops``)."""

from __future__ import annotations

from typing import Callable, Sequence

from .baselines import make_method
from .datasets import load_keyframes
from .loops import LoopMethod, LoopProtocol, evaluate_loops

__all__ = ["run_loop_benchmark"]


def run_loop_benchmark(
    dataset: str,
    method_names: Sequence[str],
    proto: LoopProtocol,
    vocab_size: int = 2000,
    seed: int = 0,
    stride: int = 1,
    max_frames: int | None = None,
    progress: Callable[[str], None] | None = None,
    methods: Sequence[LoopMethod] = (),
) -> dict:
    """Read a dataset's keyframes and run :func:`evaluate_loops` with methods named as on the command line,
    then the ready-made ``methods`` (e.g. :class:`slc2.eval.latent.LatentMethod`). A method with a
    ``check_frames(keyframes)`` method checks the keyframes (``index``, ``source_index``) before any image is
    read (the latent methods: that the run estimated every one of them)."""
    methods = [make_method(n, vocab_size=vocab_size, seed=seed) for n in method_names] + list(methods)
    for m in methods:
        if hasattr(m, "progress"):
            m.progress = progress
    checks = [m.check_frames for m in methods if callable(getattr(m, "check_frames", None))]

    def check(keyframes):
        for c in checks:
            c(keyframes)

    frames = load_keyframes(dataset, proto.keyframe_every, stride=stride, max_frames=max_frames, progress=progress,
                            check=check)
    return evaluate_loops(frames, methods, proto, progress)
