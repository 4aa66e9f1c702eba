"""The benchmark scenarios of ``slc2 synth --scenario``: deterministic, handheld, with true revisits, and a
realistic sensor whose effects each do what their docstring says."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from slc2.data.synth import PRESETS, SynthConfig, synthesize
from slc2.data.synth.path import motion_stats
from slc2.data.synth.render import Renderer, SensorNoise
from slc2.data.synth.scenarios import SCENARIOS, scenario_config
from slc2.data.synth.writer import REVISIT_MIN_LAG, exposure_gains, revisits, scene_and_path
from slc2.geometry.overlap import frame_overlap, make_view
from slc2.geometry.se3 import rotation_angle_deg

TOURS = ["multiroom", "multiroom-twin"]


@pytest.fixture(scope="module")
def tour():
    """The multi-room world and its whole tour."""
    cfg = scenario_config("multiroom")
    scene, poses = scene_and_path(cfg)
    return cfg, scene, poses


def _views(cfg, scene, poses, frames, scale=4):
    """Exact-depth views of ``frames`` at 1/``scale`` of the scenario's size, within the sensor's range (what
    the camera can see; the writer's revisit list uses the same)."""
    r = Renderer(scene, np.diag([1 / scale, 1 / scale, 1.0]) @ cfg.intrinsics(), cfg.width // scale,
                 cfg.height // scale, blur_sigma=0)
    top = cfg.resolved_noise().max_depth

    def depth(i):
        d = r.render(poses[i])[1]
        return np.where(d <= top, d, 0.0)

    return {i: make_view(depth(i), r.K, poses[i]) for i in frames}


@pytest.mark.parametrize("name", TOURS)
def test_tour_is_handheld_and_smooth(name):
    poses = scene_and_path(scenario_config(name), scene=False)[1]
    st = motion_stats(poses)
    assert 1500 <= len(poses) <= 2500  # sized for a ~15 min cpu run
    assert st["step_max_m"] <= 0.015 + 1e-9 and st["turn_max_deg"] <= 1.5
    assert st["step_mean_m"] > 0.012  # it walks, not creeps
    step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    turn = rotation_angle_deg(np.einsum("nji,njk->nik", poses[:-1, :3, :3], poses[1:, :3, :3]))
    # smooth: speed and turn rate change by < 1 mm and < 0.1 degree a frame (0.9 m/s^2, 90 deg/s^2 at 30 Hz)
    assert np.abs(np.diff(step)).max() < 1e-3 and np.abs(np.diff(turn)).max() < 0.1
    # inside the corridor and at head height, never through a wall
    lay = SCENARIOS[name].layout
    assert poses[:, 0, 3].min() > 0.5 and poses[:, 0, 3].max() < lay.rooms * lay.length - 0.5
    assert np.abs(poses[:, 1, 3] - lay.width / 2).max() <= 0.4 + 1e-9
    # the tour ends where it started, looking the same way (within the two rings' lane offset)
    assert np.linalg.norm(poses[-1, :3, 3] - poses[0, :3, 3]) < 0.15
    assert rotation_angle_deg(poses[0, :3, :3].T @ poses[-1, :3, :3]) < 10


def test_tour_leaves_the_start_and_comes_back(tour):
    """Most frames see none of the first frames' surfaces; the revisits the docstring names are there."""
    cfg, scene, poses = tour
    frames = list(range(0, len(poses), 25))
    views = _views(cfg, scene, poses, sorted({*frames, 0, 10, 20, 30, len(poses) - 1}))
    start = [views[i] for i in (0, 10, 20, 30)]
    away = [max(frame_overlap(views[i], s) for s in start) for i in frames if i > 60]
    assert np.mean(np.asarray(away) < 0.05) > 0.6
    assert frame_overlap(views[0], views[len(poses) - 1]) > 0.3


def test_revisit_list_matches_the_gt_poses(tour):
    """``revisits`` on coarse keyframes: every pair is > 300 frames apart and overlaps >= 0.3 under the GT
    poses, the lags form at least two groups (one >= 800 frames), and pairs closer than the threshold are left
    out."""
    cfg, scene, poses = tour
    step = 50
    views = _views(cfg, scene, poses, range(0, len(poses), step))
    rev = revisits(list(views.values()), step, reach=2 * cfg.resolved_noise().max_depth)
    assert rev["pairs"]
    lags = sorted({j - i for i, j, _ in rev["pairs"]})
    assert min(lags) > REVISIT_MIN_LAG and max(lags) >= 800
    assert np.diff(lags).max() > 100  # at least two revisit groups of different lags
    listed = {(i, j) for i, j, _ in rev["pairs"]}
    for i, j, o in rev["pairs"]:
        assert o >= 0.3 and abs(frame_overlap(views[i], views[j]) - o) < 1e-4
    # the complement: a sample of the pairs not listed (far enough apart) overlaps < 0.3
    rng = np.random.default_rng(0)
    keys = list(views)
    for _ in range(200):
        i, j = sorted(rng.choice(keys, 2, replace=False))
        if j - i > REVISIT_MIN_LAG and (i, j) not in listed:
            assert frame_overlap(views[i], views[j]) < 0.3


def test_first_frames_render_deterministically(tmp_path):
    """Same seed, same bytes; ``frames=N`` is the first N frames of the same tour (CI renders the first 60)."""
    a = synthesize(tmp_path / "a", scenario_config("multiroom", frames=60, width=160, height=120))
    b = synthesize(tmp_path / "b", scenario_config("multiroom", frames=24, width=160, height=120))
    for i in range(24):
        for sub, name in (("results", f"frame{i:06d}.jpg"), ("results", f"depth{i:06d}.png"),
                          ("semantic", f"semantic{i:06d}.png")):
            assert (a / sub / name).read_bytes() == (b / sub / name).read_bytes(), name
    meta = json.loads((a / "scene.json").read_text())
    assert meta["scenario"] == "multiroom" and meta["frames"] == 60
    assert meta["generator"]["config"]["noise"] == {k: getattr(PRESETS["realistic"], k)
                                                    for k in meta["generator"]["config"]["noise"]}
    assert json.loads((a / "revisits.json").read_text())["pairs"] == []  # no pair 300 frames apart yet
    tr_a = np.loadtxt(a / "traj.txt")
    np.testing.assert_array_equal(tr_a[:24], np.loadtxt(b / "traj.txt"))


def test_twin_rooms_are_identical_and_multiroom_rooms_differ():
    def room_objects(name):
        scene = scene_and_path(scenario_config(name, frames=2), scene=True)[0]
        return [[(o["type"], o["wall_offset"]) for o in scene.objects if o["room"] == r] for r in range(3)]

    twin, multi = room_objects("multiroom-twin"), room_objects("multiroom")
    assert twin[0] == twin[1] == twin[2]
    kinds = [sorted(t for t, _ in r) for r in multi]
    assert len({tuple(k) for k in kinds}) == 3  # three differently furnished rooms


def test_realistic_sensor_effects(tour):
    """Each effect of the realistic preset, against the exact render of the same view."""
    cfg, scene, poses = tour
    r = Renderer(scene, cfg.intrinsics(), cfg.width, cfg.height)
    i = 400
    rgb0, d0, _ = r.render(poses[i])
    rng = np.random.default_rng(0)
    # quantisation alone: readings in disparity steps of 2.85e-3 / m, so z steps of 2.85e-3 z^2
    _, dq, _ = r.render(poses[i], SensorNoise(depth_step=2.85e-3), rng)
    ok = (dq > 0) & (d0 <= 4.5)
    u = 1.0 / (dq[ok].astype(np.float64) * 2.85e-3)
    assert np.abs(u - np.rint(u)).max() < 1e-2 and np.abs(dq[ok] - d0[ok]).max() <= 0.5 * 2.85e-3 * 4.5 ** 2
    # edge holes: only pixels beside a depth jump lose their reading
    _, de, _ = r.render(poses[i], SensorNoise(edge_holes=1.0), rng)
    lost = (d0 > 0) & (de == 0)
    assert lost.any() and lost.mean() < 0.1
    import cv2
    near = cv2.erode(np.where(d0 > 0, d0, 1e3), np.ones((5, 5), np.uint8))
    assert np.all((d0 - near)[lost] > 0.1 * d0[lost])
    # max range and no-blur colour: nothing read beyond 4.5 m
    _, dr, _ = r.render(poses[i], PRESETS["realistic"], rng)
    assert dr.max() <= 4.5 and ((dr == 0) & (d0 > 0)).mean() > 0.05
    # motion blur grows with the motion; still camera: no blur
    sharp = r.render(poses[i], SensorNoise(motion_blur=1.0), rng, prev_c2w=poses[i])[0].astype(float)
    np.testing.assert_allclose(sharp, rgb0, atol=1)
    slow = r.render(poses[i], SensorNoise(motion_blur=0.2), rng, prev_c2w=poses[i - 1])[0].astype(float)
    fast = r.render(poses[i], SensorNoise(motion_blur=1.0), rng, prev_c2w=poses[i - 1])[0].astype(float)
    assert 0 < np.abs(slow - rgb0).mean() < np.abs(fast - rgb0).mean()
    # exposure: one gain per room, eased over the doorways, never outside 1 +- exposure
    g = exposure_gains(cfg, cfg.layout, poses)
    assert np.all(np.abs(g - 1) <= PRESETS["realistic"].exposure + 1e-12)
    assert len(np.unique(np.round(g, 6))) > 3 and np.abs(np.diff(g)).max() < 0.01
    assert np.all(exposure_gains(replace(cfg, noise="none"), cfg.layout, poses) == 1)


def _synth(*args):
    return subprocess.run([sys.executable, "-m", "slc2", "synth", *args], capture_output=True, text=True)


def test_cli_scenario_options(tmp_path):
    r = _synth("--scenario", "multiroom", "--rooms", "2", "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and "--rooms" in r.stderr and "Traceback" not in r.stderr
    r = _synth("--scenario", "multiroom", "--frames", "5000", "--out", str(tmp_path / "x"))
    whole = scenario_config("multiroom").frames
    assert r.returncode == 2 and "--frames" in r.stderr and f"{whole} frames long" in r.stderr
    assert not (tmp_path / "x").exists()
    r = _synth("--scenario", "multiroom-twin", "--frames", "3", "--size", "64x48", "--noise", "none",
               "--out", str(tmp_path / "t"), "--quiet")
    assert r.returncode == 0, r.stderr
    meta = json.loads((tmp_path / "t" / "scene.json").read_text())
    assert meta["scenario"] == "multiroom-twin" and meta["generator"]["config"]["noise"]["depth_sigma"] == 0
    assert meta["generator"]["config"]["layout"]["twin"] is True


def test_default_scenario_is_todays_default():
    assert SCENARIOS["default"].__dict__ == {**SynthConfig().__dict__, "scenario": "default"}
