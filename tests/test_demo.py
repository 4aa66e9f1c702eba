"""`slc2 demo` end to end on a short, small synthetic sequence."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest


@pytest.mark.slow
def test_demo_runs_and_reports(tmp_path):
    out = tmp_path / "demo"
    cmd = [sys.executable, "-m", "slc2", "demo", "--out", str(out), "--frames", "12", "--size", "80x60", "--json",
           "--quiet"]
    run = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ), timeout=900)
    assert run.returncode == 0, run.stderr[-3000:]
    rep = json.loads(run.stdout)
    assert rep == json.loads((out / "demo.json").read_text())
    assert rep["frames"] == 12 and rep["fps"] > 0
    # Recorded 1.93 cm (12 frames at 80x60, cpu preset, seed 0; 2026-12-21, AMD EPYC without AVX-512): 2x that.
    # The camera barely moves in 12 frames, so this checks the pipeline (units, alignment, a map that holds),
    # not tracking quality (2 tracking iterations a frame gave 0.88 cm; without the SDF loss the demo fails):
    # that is test_slam.py's end-to-end run (unaligned error) and benchmarks/bench_slam.py.
    assert rep["ate_rmse_cm"] is not None and rep["ate_rmse_cm"] < 4.0, rep
    for name in ("trajectory.txt", "mesh.ply", "run.json", "metrics.json"):
        assert (out / "run" / name).is_file()
    again = subprocess.run(cmd[:-2], capture_output=True, text=True, env=dict(os.environ), timeout=900)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "reusing the synthetic scene" in again.stderr
    assert "ATE" in again.stdout and "frames/s" in again.stdout


def test_demo_rejects_bad_options(tmp_path):
    for args, needle in ((["--frames", "3"], "--frames"), (["--size", "10"], "--size"), (["--seed", "-1"], "--seed")):
        run = subprocess.run([sys.executable, "-m", "slc2", "demo", "--out", str(tmp_path / "d"), *args],
                             capture_output=True, text=True, timeout=300)
        assert run.returncode == 2, run.stderr
        assert needle in run.stderr and "Traceback" not in run.stderr
        assert not (tmp_path / "d").exists()
    f = tmp_path / "file"
    f.write_text("x")
    run = subprocess.run([sys.executable, "-m", "slc2", "demo", "--out", str(f)], capture_output=True, text=True)
    assert run.returncode == 2 and "is a file" in run.stderr
