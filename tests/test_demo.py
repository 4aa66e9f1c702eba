"""`slc2 demo` end to end on a short synthetic sequence."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np

from slc2.commands.demo import simulated_pose_graph
from slc2.ops.posegraph import optimize


def test_demo_runs_and_reports(tmp_path):
    out = tmp_path / "demo"
    cmd = [sys.executable, "-m", "slc2", "demo", "--out", str(out), "--frames", "90", "--vocab", "64", "--json"]
    run = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ), timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    rep = json.loads(run.stdout)
    assert rep == json.loads((out / "demo.json").read_text())
    assert not (out / "demo.json.tmp").exists()
    assert rep["loops"]["places"] >= 2 and rep["loops"]["queries"] >= 1
    assert set(rep["loops"]["methods"]) == {"random", "hsv", "orb-bow"}
    pg = rep["posegraph"]
    assert pg["simulated"] is True and pg["loop_edges"] > 0
    assert pg["ate_rmse_after_m"] < pg["ate_rmse_before_m"]
    again = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ), timeout=600)
    assert again.returncode == 0
    assert "reusing the synthetic scene" in again.stderr


def test_demo_rejects_too_short_sequences(tmp_path):
    run = subprocess.run([sys.executable, "-m", "slc2", "demo", "--out", str(tmp_path / "d"), "--frames", "10"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 2
    assert "--frames must be at least 60" in run.stderr
    assert not (tmp_path / "d").exists()


def test_simulated_graph_closes_drift():
    """A circle of poses: noisy odometry drifts; revisit edges pull the optimum back towards ground truth."""
    n = 200
    ang = np.linspace(0, 4 * np.pi, n, endpoint=False)  # two laps: the second revisits the first
    gt = np.tile(np.eye(4), (n, 1, 1))
    gt[:, 0, 3], gt[:, 1, 3] = 2 * np.cos(ang), 2 * np.sin(ang)
    graph, kf = simulated_pose_graph(gt, 5, seed=3)
    assert (graph.kinds == 1).sum() > 0
    res = optimize(graph)
    err_before = np.linalg.norm(graph.c2w()[:, :3, 3] - gt[kf, :3, 3], axis=1).mean()
    err_after = np.linalg.norm(res.c2w()[:, :3, 3] - gt[kf, :3, 3], axis=1).mean()
    assert err_after < 0.5 * err_before
