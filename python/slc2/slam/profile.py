"""``slc2 run --profile``: where a frame's time goes, per phase and per op.

Phases (read, track, map, keyframe, mesh, ...) are timed for every frame by the SLAM itself. Ops are measured
with ``torch.profiler`` on a sample of frames (it costs time and memory, so not on all of them): five
consecutive frames out of every fifty (from frame 1), which holds one mapping frame per five as the whole run
does. Each op
is charged to the ``slc2.<phase>`` (track, map) and ``slc2/<category>`` scopes it ran in (see
:data:`CATEGORIES`), as ``"<phase>/<category>"``; a backward op to those of the forward op that made its
autograd node (the profiler gives both the same sequence number), as ``"<phase>/<category>.backward"``. What no
op accounts for (Python between the ops) is ``python``.

The profiler is quiet: kineto (torch.profiler's backend) prints ``USDT: ... profiler_start`` /
``profiler_stop`` lines on stderr around every sampled block, about 20 over a run. ``KINETO_LOG_LEVEL`` is set
to 6 (above its highest level) before the first profiler starts, unless the user has set it; kineto reads it
only once per process, so the start and stop calls also run with stderr's file descriptor pointed at
``/dev/null`` (:func:`quiet_stderr`), which covers a profiler a host program started earlier.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections import defaultdict

__all__ = ["CATEGORIES", "OpProfiler", "quiet_stderr"]

#: kineto's log levels run from VERBOSE 0 to USDT 5; a minimum above them prints nothing.
KINETO_QUIET_LEVEL = "6"


@contextlib.contextmanager
def quiet_stderr():
    """Point file descriptor 2 at ``/dev/null`` for the enclosed calls (C++ logs that bypass ``sys.stderr``);
    Python's own ``sys.stderr`` is flushed first so nothing already written is lost. A no-op where fd 2 cannot
    be duplicated (an embedded interpreter without one)."""
    try:
        sys.stderr.flush()
    except (AttributeError, OSError, ValueError):
        pass
    try:
        saved = os.dup(2)
    except OSError:
        yield
        return
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(devnull, 2)
        finally:
            os.close(devnull)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)

# The scopes the SLAM and model code open, as ``torch.profiler.record_function("slc2/<name>")`` (a no-op
# costing about a microsecond when no profiler runs).
CATEGORIES = {
    "raygen": "ray generation and sampling along rays",
    "encode": "hash-grid encoding (and OneBlob)",
    "mlp": "GeomNet, ColorNet, SemNet",
    "field": "the fused field: hash codes, OneBlob and the MLPs in one native op (SLC2_FIELD=native)",
    "render": "SDF to weights, compositing",
    "loss": "loss terms",
    "optim": "optimiser steps and gradient zeroing",
    "pose": "pose parametrisation (exp map, composition)",
    "pixels": "pixel and keyframe-ray selection",
}


class OpProfiler:
    """Samples frames with ``torch.profiler`` and sums op self-times per category.

    Args:
        block: frames per sampled block.
        period: a block starts every ``period`` frames (from frame 0).
    """

    def __init__(self, block: int = 5, period: int = 50) -> None:
        self.block, self.period = int(block), int(period)
        self.op_us: dict[str, float] = defaultdict(float)  # "phase/category[.backward]" -> self time
        self.aten_us: dict[str, float] = defaultdict(float)  # op name -> self time
        self.calls: dict[tuple[str, str], int] = defaultdict(int)  # ("phase/category[.backward]", op) -> count
        self.wall_us = 0.0  # inside the profiled frames' work
        self.frames = 0
        # What the profiled frames (slowed by the profiler, plus its own bookkeeping) add to the run's
        # totals: taken out again so that the phase table describes unprofiled frames.
        self.sampled_s = 0.0
        self.sampled_phases: dict[str, float] = defaultdict(float)

    def wants(self, i: int) -> bool:
        """Whether dataset frame ``i`` is profiled (never frame 0, whose long first mapping is no typical
        frame)."""
        return i >= 1 and (i - 1) % self.period < self.block

    @contextlib.contextmanager
    def frame(self, i: int, phases: dict[str, float]):
        """Profile the enclosed work when frame ``i`` is sampled; ``phases`` is the run's live seconds per
        phase (the SLAM's timer), whose growth during a sampled frame is set aside."""
        if not self.wants(i):
            yield
            return
        import time

        from torch.profiler import ProfilerActivity, profile

        os.environ.setdefault("KINETO_LOG_LEVEL", KINETO_QUIET_LEVEL)  # read when kineto first starts
        before = dict(phases)
        t_all = time.perf_counter()
        prof = profile(activities=[ProfilerActivity.CPU])
        with quiet_stderr():  # only around start and stop: the frame's own messages still show
            prof.__enter__()
        try:
            t0 = time.perf_counter()
            yield
            self.wall_us += (time.perf_counter() - t0) * 1e6
        finally:
            with quiet_stderr():
                prof.__exit__(None, None, None)  # stops it (its exit ignores the exception, if any)
        self.frames += 1
        self._account(prof.events())
        self.sampled_s += time.perf_counter() - t_all
        for k, v in phases.items():
            self.sampled_phases[k] += v - before.get(k, 0.0)

    def _account(self, events) -> None:
        seq_label: dict[int, tuple[str, str]] = {}
        labels: dict[int, tuple[str, str, bool]] = {}

        def label(e) -> tuple[str, str, bool]:
            """(phase, category, is_backward) of an event: its nearest ``slc2.<phase>`` and ``slc2/<category>``
            ancestors, or for an autograd node those of the forward op that made it."""
            key = id(e)
            if key in labels:
                return labels[key]
            name = e.name
            if name.startswith("autograd::engine::evaluate_function:"):
                res = (*seq_label.get(e.sequence_nr, ("other", "other")), True)
            else:
                phase, cat, bwd = label(e.cpu_parent) if e.cpu_parent is not None else ("other", "other", False)
                if name.startswith("slc2/"):
                    cat = name[5:]
                elif name.startswith("slc2."):
                    phase, cat = name[5:], "other"
                res = (phase, cat, bwd)
            labels[key] = res
            return res

        events = sorted(events, key=lambda e: e.time_range.start)
        # An op records the sequence number the next autograd node will get, so every op since the previous
        # node carries it; the node's maker is the last of them (or nested in it): the latest one names it.
        for e in events:
            if e.sequence_nr >= 0 and not e.name.startswith("autograd::"):
                phase, cat, bwd = label(e)
                if not bwd:
                    seq_label[e.sequence_nr] = (phase, cat)
        for e in events:
            phase, cat, bwd = label(e)
            scope = f"{phase}/{cat}" + (".backward" if bwd else "")
            self.op_us[scope] += float(e.self_cpu_time_total)
            if not e.name.startswith(("slc2/", "slc2.", "autograd::engine")):
                self.aten_us[e.name] += float(e.self_cpu_time_total)
                self.calls[(scope, e.name)] += 1

    def report(self, phases_s: dict[str, float], n_frames: int, wall_s: float, top: int = 15) -> dict:
        """``profile.json``: phases over the whole run, ops over the profiled frames.

        Args:
            phases_s: seconds per phase over the run. n_frames: frames processed. wall_s: run wall seconds.
        """
        # Phases over the frames the profiler did not touch (all of them when none was left).
        if n_frames > self.frames:
            n_frames = n_frames - self.frames
            wall_s = max(wall_s - self.sampled_s, 1e-9)
            phases_s = {k: v - self.sampled_phases.get(k, 0.0) for k, v in phases_s.items()}
        n = max(n_frames, 1)
        phases = {k: {"ms_per_frame": 1000.0 * v / n, "share": v / wall_s if wall_s > 0 else 0.0}
                  for k, v in sorted(phases_s.items(), key=lambda kv: -kv[1])}
        acc = sum(phases_s.values())
        phases["unaccounted"] = {"ms_per_frame": 1000.0 * max(wall_s - acc, 0.0) / n,
                                 "share": max(wall_s - acc, 0.0) / wall_s if wall_s > 0 else 0.0}
        f = max(self.frames, 1)
        table = dict(self.op_us)
        table["python"] = max(self.wall_us - sum(self.op_us.values()), 0.0)
        ops = {k: {"ms_per_frame": us / 1000.0 / f, "share": us / self.wall_us if self.wall_us else 0.0}
               for k, us in sorted(table.items(), key=lambda kv: -kv[1])}
        top_ops = [{"op": k, "ms_per_frame": v / 1000.0 / f}
                   for k, v in sorted(self.aten_us.items(), key=lambda kv: -kv[1])[:top]]
        return {
            "frames": n_frames,  # frames behind the phase table
            "wall_ms_per_frame": 1000.0 * wall_s / n,
            "phases": phases,
            "profiled_frames": self.frames,
            "profiled_ms_per_frame": self.wall_us / 1000.0 / f,
            "sampling": f"{self.block} consecutive frames in every {self.period}",
            "ops": ops,
            "top_ops": top_ops,
            "categories": CATEGORIES,
            "note": "ops are timed under torch.profiler, which slows them: compare shares, not ms, with phases",
        }
