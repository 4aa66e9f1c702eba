"""The rerun stream (``slc2 run --record/--viewer``): a short run writes an .rrd that rerun's own loader reads
back with the expected entities; without rerun the flags fail in one line and the SLAM is unaffected."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from slc2.data.synth import SynthConfig, synthesize

ROOT = Path(__file__).resolve().parents[1]
FAST = {"mapping": {"first_iters": 40, "iters": 5, "rays": 512, "current_rays": 128},
        "tracking": {"iters": 8, "extra_iters": 4, "rays": 192}, "mesh": {"voxel_size": 0.08},
        "field": {"voxel_size": 0.04}, "checkpoint_every": 5}


def _cli(*args, pythonpath=()):
    env = {"PYTHONPATH": os.pathsep.join([*map(str, pythonpath), str(ROOT / "python")]), "PATH": "/usr/bin:/bin",
           "OMP_NUM_THREADS": "1"}
    env.update({k: v for k, v in os.environ.items() if k.startswith("SLC2_")})
    return subprocess.run([sys.executable, "-m", "slc2", *args], capture_output=True, text=True, env=env)


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    base = tmp_path_factory.mktemp("viewer")
    cfg = base / "fast.yaml"
    cfg.write_text(yaml.safe_dump(FAST))
    return synthesize(base / "seq", SynthConfig(seed=2, frames=12, width=80, height=60)), cfg


def _need_rerun():
    pytest.importorskip("rerun", reason="rerun-sdk not installed (pip install 'slc2[viewer]'; CI installs it)")


@pytest.mark.slow
def test_record_writes_an_rrd_rerun_reads_back(seq, tmp_path):
    _need_rerun()
    from slc2.app.viewer import rrd_entities

    data, cfg = seq
    rrd = tmp_path / "run.rrd"
    r = _cli("run", str(data), "--out", str(tmp_path / "run"), "--config", str(cfg), "--record", str(rrd),
             "--no-report", "--quiet")
    assert r.returncode == 0, r.stderr
    ents = rrd_entities(rrd)
    for name in ("/world/camera", "/world/camera/image", "/world/camera/image/rgb", "/world/camera/image/depth",
                 "/world/camera/image/semantics", "/render/rgb", "/render/depth", "/world/trajectory",
                 "/world/keyframes", "/world/mesh"):
        assert ents.get(name, 0) >= 1, (name, ents)
    assert ents["/world/camera"] == 12  # a pose on every frame
    viewer = json.loads((tmp_path / "run" / "run.json").read_text())["viewer"]
    assert viewer["frames"] == 12 and viewer["meshes"] >= 2  # a checkpoint mesh and the final mesh.ply
    assert 0 < viewer["seconds"] and viewer["record"] == str(rrd)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".run.rrd")]  # temp name renamed


def test_loop_hook_logs_edges_and_place_frames(tmp_path):
    _need_rerun()
    from slc2.app.viewer import RerunStream, rrd_entities

    s = RerunStream(record=tmp_path / "loops.rrd")
    centres = {i: np.array([i * 0.1, 0.0, 0.0]) for i in range(10)}
    s.log_loops([{"query_frame": 9, "place_frame": 1, "accepted": True},
                 {"query_frame": 8, "place_frame": 2, "accepted": False, "rejected": "icp"}], centres, [1, 2, 5])
    s.close()
    ents = rrd_entities(tmp_path / "loops.rrd")
    assert {"/world/loops/accepted", "/world/loops/rejected", "/world/place_frames"} <= set(ents)


def test_without_rerun_the_flags_fail_in_one_line(seq, tmp_path):
    data, _ = seq
    fake = tmp_path / "hide"
    (fake / "rerun").mkdir(parents=True)
    (fake / "rerun" / "__init__.py").write_text("raise ImportError('hidden for the test')\n")
    for flags in (["--record", str(tmp_path / "x.rrd")], ["--viewer"], ["--viewer-connect", "rerun+http://127.0.0.1:1/proxy"]):
        r = _cli("run", str(data), "--out", str(tmp_path / "o"), *flags, pythonpath=[fake])
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and "slc2[viewer]" in lines[0] and flags[0] in lines[0], r.stderr
        assert "Traceback" not in r.stderr and not (tmp_path / "o").exists()
    r = _cli("run", str(data), "--out", str(tmp_path / "o"), "--record", str(tmp_path / "x.txt"))
    assert r.returncode == 2 and "--record" in r.stderr and ".rrd" in r.stderr


def test_slam_does_not_import_the_viewer():
    code = ("import sys, slc2.app.pipeline, slc2.slam.system, slc2.app.report; "
            "print('rerun' in sys.modules, 'slc2.app.viewer' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(ROOT / "python")})
    assert r.stdout.split() == ["False", "False"], r.stderr
