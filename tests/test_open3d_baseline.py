"""The classical baseline behind the headline comparison (benchmarks/RESULTS.md, "SLAM"): Open3D's
frame-to-model SLAM (:mod:`slc2.eval.open3d_slam`) on a short synthetic sequence.

It runs in its own process, as in bench_slam: in a long-lived process that has run torch, Open3D's kernels spin
with torch's threads (the reason the in-process test was dropped)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from slc2.data.synth import SynthConfig, synthesize

ROOT = Path(__file__).resolve().parents[1]


def _run(seq: Path, frames: int, shuffle: bool = False) -> dict:
    code = f"""
import dataclasses, json
import numpy as np
from slc2.data import open_dataset
from slc2.data.trajectory import Trajectory
from slc2.eval.open3d_slam import track_frame_to_model
from slc2.eval.trajectory import evaluate_trajectory

ds = open_dataset({str(seq)!r}, max_frames={frames})
order = list(range(len(ds)))
if {shuffle!r}:
    order = order[:5] + order[5:][::-1]  # a jump back and forth: the frame-to-frame motion is no longer small
frames = [dataclasses.replace(ds[i], pose=None) for i in order]  # the baseline never sees a GT pose
res = track_frame_to_model(frames, ds.K)
gt = Trajectory(ds.timestamps()[order], np.stack([ds[i].pose for i in order]))
est = Trajectory(ds.timestamps()[order], res.poses)
ev = evaluate_trajectory(est, gt, align="se3", assoc="index")
print(json.dumps({{"n": len(res.poses), "first": res.poses[0].tolist(), "failures": res.failures,
                   "ate_cm": 100 * ev.result.ate_rmse_m, "seconds": res.seconds}}))
"""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT / "python"), os.environ.get("PYTHONPATH", "")]),
               OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    return synthesize(tmp_path_factory.mktemp("o3d") / "seq", SynthConfig(seed=2, frames=30, width=160, height=120))


def test_open3d_frame_to_model_tracks_a_synthetic_sequence(seq):
    out = _run(seq, 30)
    assert out["n"] == 30 and out["failures"] == []
    assert out["first"] == [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]]  # starts at identity
    # Measured 2.12 cm at 160x120 (2026-12-21, AMD EPYC without AVX-512; 1.46 cm at 320x240); bound 2x that.
    assert out["ate_cm"] < 4.2, out


@pytest.mark.slow
def test_open3d_baseline_is_not_a_constant(seq):
    """The ATE bound above separates a tracking baseline from a broken one: the same frames with the last 25
    reversed (a jump of 25 frames, then motion backwards) leave frame-to-model ICP without the small motion it
    relies on, and the error grows ~10x (measured 19.9 cm)."""
    out = _run(seq, 30, shuffle=True)
    assert out["n"] == 30
    assert out["ate_cm"] > 10.0, out
