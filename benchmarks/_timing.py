"""Interleaved timing shared by the kernel benchmarks: every implementation of a case runs in turn inside
each repeat, so load drift from other processes on a shared machine hits all of them alike and their ratio
is taken within one run."""

from __future__ import annotations

import statistics
import time

import torch


def sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def time_interleaved(fns: dict, device: str, repeats: int | dict, warmup: int = 1) -> dict:
    """``{name: {"min", "median", "cpu", "n"}}`` wall / process-CPU milliseconds of each function.

    ``repeats``: one count for all, or per name (a slow twin can run fewer times; it still alternates with
    the others for as long as it runs). The minimum estimates the uncontended time.
    """
    reps = repeats if isinstance(repeats, dict) else {k: repeats for k in fns}
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    sync(device)
    times: dict = {k: [] for k in fns}
    cpu_times: dict = {k: [] for k in fns}
    for i in range(max(reps.values())):
        # Alternate the order too, so that no implementation always runs right after the same one.
        order = list(fns) if i % 2 == 0 else list(fns)[::-1]
        for k in order:
            if i >= reps[k]:
                continue
            c0, t0 = time.process_time(), time.perf_counter()
            fns[k]()
            sync(device)
            times[k].append((time.perf_counter() - t0) * 1e3)
            cpu_times[k].append((time.process_time() - c0) * 1e3)
    return {
        k: {"min": min(v), "median": statistics.median(v), "cpu": min(cpu_times[k]), "n": len(v)}
        for k, v in times.items()
    }
