"""Loop closure end to end: the twin layout, the GT-leak guard with loops on, resume, and a small synthetic
loop sequence where a loop is found and accepted and the trajectory error drops against ``--no-loop``."""

import json

import numpy as np
import pytest
import yaml

from _slam_helpers import FAST, NoGT

from slc2.data import open_dataset
from slc2.data.synth import SceneLayout, SynthConfig, build_scene, camera_path, synthesize
from slc2.slam.config import ConfigError, load_config
from slc2.slam.frames import SLAMView
from slc2.app.pipeline import RunOptions, run_slam
from slc2.slam.system import SLAM


def test_twin_layout_repeats_the_first_room():
    s = build_scene(0, SceneLayout(twin=True))
    L = s.layout.length
    furniture = ~np.isin(s.tri_class, [0, 1, 2, 3])  # not wall, floor, ceiling, door
    c = s.vertices[s.triangles].mean(1)
    a = c[furniture & (c[:, 0] < L)]
    b = c[furniture & (c[:, 0] > L)] - [L, 0, 0]
    assert len(a) == len(b) > 100
    assert np.allclose(np.sort(a, axis=0), np.sort(b, axis=0), atol=1e-9)
    m0 = s.tri_material[furniture & (c[:, 0] < L)]
    m1 = s.tri_material[furniture & (c[:, 0] > L)]
    assert np.array_equal(np.sort(m0), np.sort(m1))  # the same materials, hence the same textures
    p = camera_path(SceneLayout(twin=True), 200)
    assert p[:, 0, 3].min() < L - 1 and p[:, 0, 3].max() > L + 1  # the camera visits both rooms
    plain = build_scene(0, SceneLayout())
    assert len(plain.triangles) != len(s.triangles) or not np.array_equal(plain.tri_material, s.tri_material)


@pytest.fixture(scope="module")
def loopseq(tmp_path_factory):
    # 90 frames at 80x60: a 1.3 m loop that closes at frame ~78 and walks on past the start.
    return synthesize(tmp_path_factory.mktemp("loop") / "seq",
                      SynthConfig(seed=2, frames=90, width=80, height=60, speed=0.02))


def _cfg(tmp_path, extra=None, name="c.yaml"):
    # These tests need 90 frames that drift enough for a loop to pay off: the tracking of before the outlier cut,
    # the 10 m bounds margin and the odometry guess (issue 27), which on this short sequence hold the drift under
    # the 5 cm gate (with the odometry guess the trajectory run's ATE is 2.11 cm without loops, 2.30 with).
    # The ICP gates of before the cpu preset's 30 deg and slide check too: at 80x60 the box-like rooms' clouds are
    # too sparse for the constraint measure of 320x240 (these tests are about closing, not about the gates).
    data = {**FAST, "tracking": {**FAST["tracking"], "outlier_factor": 0.0, "init": "velocity"}, "bounds": {"margin": 2.5},
            "loop": {"exclude_recent": 30, "min_constraint": 0.0, "max_loop_deg": 35.0, **(extra or {})}}
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return str(path)


@pytest.mark.slow
@pytest.mark.parametrize("edge_target,correct", [("frame", "map"), ("fused", "trajectory")])
def test_slam_with_loops_never_reads_ground_truth(loopseq, edge_target, correct):
    import torch

    # The SLAM class does not apply the preset's `threads` (run_slam does): one thread, as the cpu preset.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        _run_guarded(loopseq, edge_target, correct)
    finally:
        torch.set_num_threads(threads)


def _run_guarded(loopseq, edge_target, correct):
    ds = open_dataset(loopseq, max_frames=40)  # queries at frames 30 and 35 find place frame 0
    # The travel gate, the post-loop pose hold and every correction on too, so that they also run on the guarded
    # dataset (0.3 m: the queries at 30-35 frames are 0.6-0.7 m of path from frame 0 and still find it).
    loop = {"semantics_source": "geometric", "edge_target": edge_target, "min_travel_m": 0.3,
            "hold_poses_frames": 10, "correct": correct, "min_constraint": 0.0, "max_loop_deg": 35.0,
            "min_correction_m": 0.0, "min_correction_deg": 0.0}  # close what ICP passes: the pose graph runs too
    slam = SLAM(SLAMView(NoGT(ds)), load_config("cpu", overrides={**FAST, "loop": loop}), seed=0)
    while slam.next_frame < len(ds):
        slam.step()
    s = slam.loops.summary()
    # the loop layer ran on the guarded dataset: hierarchy, place database, retrieval, validation and the ICP
    # edge (with the fused target: its keyframe window fused)
    assert s["queries"] > 0 and s["place_frames"] >= 1 and slam.loops.log
    assert any("icp_fitness" in r for r in slam.loops.log)
    if edge_target == "fused":
        assert max(r.get("fused_keyframes", 0) for r in slam.loops.log) >= 2
    assert any(r["accepted"] for r in slam.loops.log)  # and closed a loop: the pose graph ran too


def test_loop_config_keys_are_checked():
    with pytest.raises(ConfigError, match=r"loop\.tau_covis"):
        load_config("cpu", overrides={"loop": {"tau_covis": 1.5}})
    with pytest.raises(ConfigError, match=r"loop\.semantics_source"):
        load_config("cpu", overrides={"loop": {"semantics_source": "magic"}})
    with pytest.raises(ConfigError, match=r"loop\.levels"):
        load_config("cpu", overrides={"loop": {"levels": [40]}})
    assert load_config("paper").loop.samples == 1024 and load_config("cpu").loop.ba_iters == 10


@pytest.mark.slow
def test_loop_closure_end_to_end(loopseq, tmp_path, monkeypatch):
    # The torch twin of the field, pinned: on these 90 frames the fused field's run (float rounding apart, the same
    # function) happens to drift less without loops, 2.86 cm against the twin's 3.74, and with loops both end at
    # 2.93 cm, so the drop this test is about falls inside the loop correction's own noise there
    # (benchmarks/history/kernels.md, issue 29). The fused field is held to its twin in test_field_native.py.
    monkeypatch.setenv("SLC2_FIELD", "torch")
    common = dict(dataset=str(loopseq), config=_cfg(tmp_path, {"correct": "map"}), quiet=True, mesh=False)
    off = run_slam(RunOptions(out=str(tmp_path / "off"), loop=False, **common))
    on = run_slam(RunOptions(out=str(tmp_path / "on"), **common))
    assert "loops_accepted" not in off and not (tmp_path / "off" / "loops.json").exists()
    out = tmp_path / "on"
    for name in ("loops.json", "place_frames.txt", "loops.png"):
        assert (out / name).is_file(), name
    loops = json.loads((out / "loops.json").read_text())["loops"]
    acc = [r for r in loops if r["accepted"]]
    assert on["loops_accepted"] == len(acc) >= 1 and on["loops_detected"] >= on["loops_accepted"]
    gt = open_dataset(loopseq).poses()
    for r in acc:  # accepted loops are true loops (GT distance < 1 m, angle < 35 degrees)
        rel = np.linalg.inv(gt[r["place_frame"]]) @ gt[r["query_frame"]]
        ang = np.degrees(np.arccos(np.clip((np.trace(rel[:3, :3]) - 1) / 2, -1, 1)))
        assert np.linalg.norm(rel[:3, 3]) < 1.0 and ang < 35.0
        assert r["query_frame"] - r["place_frame"] >= 30
        assert r["pgo_cost_after"] <= r["pgo_cost_before"]
    for key in ("loop_keyframes", "loop_detect", "loop_pgo"):
        assert key in on["phases"]
    assert on["metrics"]["ate_rmse_cm"] < off["metrics"]["ate_rmse_cm"], (on["metrics"], off["metrics"])
    places = [l for l in (out / "place_frames.txt").read_text().splitlines() if not l.startswith("#")]
    assert len(places) == on["loops"]["place_frames"] >= 1
    assert not (out / "trajectory_map.txt").exists()  # correct: map moves the map frame itself
    # correct: trajectory leaves tracking and the map as they were without loops: its map-frame trajectory is
    # the --no-loop run's, bit for bit; the loops correct the reported trajectory only.
    traj_cfg = _cfg(tmp_path, {"correct": "trajectory"}, name="traj.yaml")
    traj = run_slam(RunOptions(out=str(tmp_path / "traj"), **{**common, "config": traj_cfg}))
    assert traj["loops_accepted"] >= 1
    assert (tmp_path / "traj" / "trajectory_map.txt").read_text().splitlines()[1:] == \
        (tmp_path / "off" / "trajectory.txt").read_text().splitlines()[1:]
    assert traj["metrics"]["ate_rmse_cm"] < off["metrics"]["ate_rmse_cm"], (traj["metrics"], off["metrics"])
    kf = np.loadtxt(tmp_path / "traj" / "keyframes.txt")
    tr = np.loadtxt(tmp_path / "traj" / "trajectory.txt")
    assert np.allclose(kf[:, 3:], tr[kf[:, 0].astype(int), 1:], atol=1e-6)  # keyframes.txt: the world poses too


@pytest.mark.slow
def test_fused_edge_target_registers_against_the_place_keyframes(loopseq, tmp_path):
    cfg = _cfg(tmp_path, {"edge_target": "fused", "fuse_voxel": 0.02})
    run_slam(RunOptions(dataset=str(loopseq), out=str(tmp_path / "fused"), config=cfg, quiet=True, mesh=False))
    loops = json.loads((tmp_path / "fused" / "loops.json").read_text())["loops"]
    tried = [r for r in loops if "fused_keyframes" in r]
    assert tried and max(r["fused_keyframes"] for r in tried) >= 2
    # The window is the place's visit, at least exclude_recent (30) frames before the query: one keyframe
    # (too few views to fuse) right at the start, more later.
    assert all(r["fused_keyframes"] <= 1 + 2 * 6 for r in tried)
    assert any(r["icp_fitness"] > 0.3 for r in tried)
    gt = open_dataset(loopseq).poses()
    for r in loops:
        if r["accepted"]:
            rel = np.linalg.inv(gt[r["place_frame"]]) @ gt[r["query_frame"]]
            assert np.linalg.norm(rel[:3, 3]) < 1.0


@pytest.mark.slow
def test_resume_through_loops_gives_the_same_trajectory(loopseq, tmp_path, monkeypatch):
    """A run cut after a loop was closed, resumed from its checkpoint, ends bit for bit like the uncut run
    (the loop state, hierarchy and place database are in the checkpoint)."""
    # A 2 cm closing gate: this test is about the loop state surviving a resume, and with the default 5 cm the
    # first 50 frames close a loop on one CPU and none on another (AVX-512 rounding).
    gate = {"min_correction_m": 0.02, "min_correction_deg": 1.0}
    common = dict(dataset=str(loopseq), config=_cfg(tmp_path, gate), quiet=True, mesh=False, frames=(0, 50))
    cfg = yaml.safe_load(open(common["config"]))
    cfg["checkpoint_every"] = 40
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(cfg))
    full = run_slam(RunOptions(out=str(tmp_path / "full"), **common))
    assert full["loops_accepted"] >= 1
    real_step = SLAM.step

    def crashing(self, *a, **k):
        if self.next_frame == 45:
            raise KeyboardInterrupt
        return real_step(self, *a, **k)

    monkeypatch.setattr(SLAM, "step", crashing)
    with pytest.raises(KeyboardInterrupt):
        run_slam(RunOptions(out=str(tmp_path / "cut"), **common))
    monkeypatch.setattr(SLAM, "step", real_step)
    rep = run_slam(RunOptions(out=str(tmp_path / "cut"), resume=True, **common))
    assert rep["resumed"] and rep["loops_accepted"] == full["loops_accepted"]
    assert (tmp_path / "cut" / "trajectory.txt").read_bytes() == (tmp_path / "full" / "trajectory.txt").read_bytes()
    a = json.loads((tmp_path / "cut" / "loops.json").read_text())["loops"]
    b = json.loads((tmp_path / "full" / "loops.json").read_text())["loops"]
    assert len(a) == len(b) >= 1
    for x, y in zip(a, b):  # timings aside; Open3D's ICP sums in a thread-dependent order (last-ulp changes)
        assert x.keys() == y.keys()
        for k in x:
            if k.endswith("_ms"):
                continue
            if isinstance(y[k], list):  # the ICP edge (icp_transform): the same last-ulp freedom
                np.testing.assert_allclose(x[k], y[k], rtol=1e-9, atol=1e-12, err_msg=k)
            else:
                assert x[k] == (pytest.approx(y[k], rel=1e-9) if isinstance(y[k], float) else y[k]), k


def _cli(*args):
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    env = {"PYTHONPATH": str(root / "python"), "PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1"}
    env.update({k: v for k, v in os.environ.items() if k.startswith("SLC2_")})
    return subprocess.run([sys.executable, "-m", "slc2", *args], capture_output=True, text=True, env=env)


def test_cli_loop_flags(tmp_path):
    r = _cli("synth", "--out", str(tmp_path / "s"), "--layout", "twin", "--rooms", "1")
    assert r.returncode == 2 and "--layout twin" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    (tmp_path / "run").mkdir()
    r = _cli("run", str(tmp_path), "--resume", str(tmp_path / "run"), "--no-loop")
    assert r.returncode == 2 and "--no-loop" in r.stderr
    r = _cli("run", "--help")
    assert "--no-loop" in r.stdout and "loops.json" in r.stdout
    r = _cli("synth", "--help")
    assert "twin" in r.stdout


@pytest.mark.slow
def test_refit_puts_the_map_where_the_world_poses_are(loopseq):
    import torch

    from slc2.geometry.overlap import make_view

    ds = open_dataset(loopseq, max_frames=10)
    slam = SLAM(SLAMView(ds), load_config("cpu", overrides={**FAST, "loop": {"enabled": False}}), seed=0)
    while slam.next_frame < len(ds):
        slam.step()
    online = slam.field
    # A loop correction moving every keyframe 0.25 m along frame 0's optical axis (the depth direction).
    shift = torch.eye(4)
    shift[:3, 3] = 0.25 * slam.kf_poses[0, :3, 2]
    slam.kf_corr = shift.expand(len(slam.kf_poses), 4, 4).clone()
    world, mapped = slam.refit(150), slam.refit(150, world=False)
    assert slam.field is online  # the run itself is unchanged

    def sdf(field, pose):  # |SDF| at keyframe 0's depth points under a pose (median; truncation units, 0.1 m)
        pts = make_view(slam.kf_depths[0].numpy(), slam.view.K, pose.double().numpy(), step=2).points
        with torch.no_grad():
            return float(field.sdf(torch.from_numpy(pts).float()).abs().median())

    wp, mp = slam.world_kf_poses()[0], slam.kf_poses[0]
    # Each refit holds the surface where its poses put it (measured 0.11 units, 1 cm); the map-frame points lie
    # 0.25 m in front of the world refit's surface, in its free space (measured 0.89; behind a surface, where the
    # world points lie for the map-frame refit, the SDF is unconstrained).
    assert sdf(world, wp) < 0.3 and sdf(mapped, mp) < 0.3
    assert sdf(world, mp) > 0.6
    # A fixed seed: the same refit twice is the same map.
    again = slam.refit(150)
    assert all(torch.equal(a, b) for a, b in zip(world.state_dict().values(), again.state_dict().values()))
