"""The synthetic world: determinism, geometric consistency, semantics vs the mesh, loops, atomic writing, CLI."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from _data_helpers import reprojection_residuals

from slc2.data import open_dataset
from slc2.data.synth import (
    CLASS_NAMES,
    SceneLayout,
    SensorNoise,
    SynthConfig,
    build_scene,
    camera_path,
    motion_stats,
    read_ply,
    synthesize,
)
from slc2.geometry import rotation_angle_deg

SMALL = dict(frames=64, width=96, height=72)


@pytest.fixture(scope="module")
def synth_dir(tmp_path_factory):
    return synthesize(tmp_path_factory.mktemp("synth") / "seq", SynthConfig(seed=3, **SMALL))


def _all_bytes(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_same_bytes(tmp_path):
    cfg = dict(frames=4, width=64, height=48, noise="kinect")
    a = _all_bytes(synthesize(tmp_path / "a", SynthConfig(seed=7, **cfg)))
    b = _all_bytes(synthesize(tmp_path / "b", SynthConfig(seed=7, **cfg)))
    c = _all_bytes(synthesize(tmp_path / "c", SynthConfig(seed=8, **cfg)))
    assert a.keys() == b.keys() and len(a) == 4 * 3 + 3
    assert all(a[k] == b[k] for k in a)
    assert a["results/frame000000.jpg"] != c["results/frame000000.jpg"]


def test_reads_back_with_metadata(synth_dir):
    ds = open_dataset(synth_dir)
    assert len(ds) == 64 and ds.size == (72, 96)
    assert ds.info.class_names == CLASS_NAMES and len(CLASS_NAMES) >= 10
    np.testing.assert_allclose(ds.info.bounds, [[0, 0, 0], [8.0, 3.6, 2.6]])
    assert ds.info.mesh_path == synth_dir / "mesh.ply"
    meta = json.loads((synth_dir / "scene.json").read_text())
    assert meta["generator"]["config"]["seed"] == 3 and meta["intrinsics"]["width"] == 96
    f = ds[10]
    assert f.semantics is not None and f.semantics.shape == (72, 96) and f.semantics.dtype == np.int32
    assert f.semantics.min() >= 0 and f.semantics.max() < len(CLASS_NAMES)  # closed rooms: every ray hits
    assert (f.depth > 0).all() and f.depth.max() < 10.0
    np.testing.assert_allclose(f.K, ds.K)
    assert abs(f.K[0, 2] - 47.5) < 1e-9 and abs(f.K[1, 2] - 35.5) < 1e-9


def test_depth_and_poses_reproject_exactly(synth_dir):
    ds = open_dataset(synth_dir)
    meds = []
    for t in range(0, 63, 9):
        a, b = ds[t], ds[t + 1]
        res = reprojection_residuals(a.depth, b.depth, ds.K, a.pose, b.pose, step=1)
        assert res.size > 1000
        meds.append(np.median(res))
    assert max(meds) < 1e-3, meds
    # wrong convention (poses read as w2c) is far off
    a, b = ds[0], ds[1]
    bad = reprojection_residuals(a.depth, b.depth, ds.K, np.linalg.inv(a.pose), np.linalg.inv(b.pose), step=1)
    assert bad.size == 0 or np.median(bad) > 0.01


def test_colour_is_consistent_across_views(synth_dir):
    """Lambertian shading and mip-mapped textures: a surface point has the same colour in the next frame."""
    ds = open_dataset(synth_dir)
    for t in (5, 35):
        a, b = ds[t], ds[t + 1]
        h, w = a.depth.shape
        v, u = np.mgrid[0:h, 0:w]
        z = a.depth
        x = np.stack([(u - ds.K[0, 2]) / ds.K[0, 0] * z, (v - ds.K[1, 2]) / ds.K[1, 1] * z, z], -1).reshape(-1, 3)
        rel = np.linalg.inv(b.pose) @ a.pose
        y = x @ rel[:3, :3].T + rel[:3, 3]
        ub = np.rint(ds.K[0, 0] * y[:, 0] / y[:, 2] + ds.K[0, 2]).astype(int)
        vb = np.rint(ds.K[1, 1] * y[:, 1] / y[:, 2] + ds.K[1, 2]).astype(int)
        ok = (ub >= 0) & (vb >= 0) & (ub < w) & (vb < h)
        ok[ok] &= np.abs(b.depth[vb[ok], ub[ok]] - y[ok, 2]) < 0.01  # visible in b
        diff = np.abs(b.rgb[vb[ok], ub[ok]].astype(int) - a.rgb.reshape(-1, 3)[ok].astype(int))
        assert ok.mean() > 0.3 and np.median(diff) < 6, (ok.mean(), np.median(diff))
        # and the colour is not trivially constant: a shifted comparison is much worse
        assert np.median(np.abs(np.roll(a.rgb, 3, axis=1).astype(int) - a.rgb.astype(int))) > np.median(diff)


def test_semantics_match_the_mesh(synth_dir):
    import open3d as o3d

    verts, _, labels, tris = read_ply(synth_dir / "mesh.ply")
    tri_labels = labels[tris]
    assert (tri_labels == tri_labels[:, :1]).all()  # one class per triangle
    assert set(np.unique(labels)) == set(range(len(CLASS_NAMES)))  # every class is in the world
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(tris.astype(np.uint32)))
    ds = open_dataset(synth_dir)
    agree, total, seen = 0, 0, set()
    for t in (0, 20, 40, 60):
        f = ds[t]
        v, u = np.mgrid[0:72, 0:96]
        z = f.depth
        pc = np.stack([(u - f.K[0, 2]) / f.K[0, 0] * z, (v - f.K[1, 2]) / f.K[1, 1] * z, z], -1).reshape(-1, 3)
        pw = pc @ f.pose[:3, :3].T + f.pose[:3, 3]
        q = scene.compute_closest_points(o3d.core.Tensor(pw.astype(np.float32)))
        mesh_cls = tri_labels[q["primitive_ids"].numpy().astype(np.int64), 0]
        dist = np.linalg.norm(q["points"].numpy() - pw, axis=1)
        assert np.median(dist) < 1e-3
        agree += int((mesh_cls == f.semantics.reshape(-1)).sum())
        total += mesh_cls.size
        seen |= set(np.unique(f.semantics).tolist())
    assert agree / total > 0.995, agree / total
    assert len(seen) >= 6


def test_textures_have_photometric_detail(synth_dir):
    ds = open_dataset(synth_dir)
    f = ds[30]
    grey = f.rgb.astype(np.float64).mean(-1)
    gx = np.abs(np.diff(grey, axis=1))
    for c in np.unique(f.semantics):
        region = f.semantics == c
        if region.sum() < 300:
            continue
        inner = region[:, 1:] & region[:, :-1]
        assert grey[region].std() > 2.0, CLASS_NAMES[c]  # not a flat colour
        assert gx[inner].mean() > 0.5, CLASS_NAMES[c]  # gradients inside the surface


def _revisits(p: np.ndarray, dist: float = 0.5, angle: float = 30.0, gap: int = 30) -> np.ndarray:
    """``[K, 2]`` frame pairs more than ``gap`` apart within ``dist`` m and ``angle`` degrees."""
    n = len(p)
    d = np.linalg.norm(p[:, None, :3, 3] - p[None, :, :3, 3], axis=-1)
    ang = rotation_angle_deg(np.einsum("aji,bjk->abik", p[:, :3, :3], p[:, :3, :3]))
    g = np.arange(n)[None, :] - np.arange(n)[:, None]
    return np.argwhere((d < dist) & (ang < angle) & (g > gap))


def _excursion(p: np.ndarray, pairs: np.ndarray) -> float:
    """The farthest any revisit pair's camera went from the first frame of the pair before coming back (m)."""
    c = p[:, :3, 3]
    return max(np.linalg.norm(c[i:j + 1] - c[i], axis=1).max() for i, j in pairs)


@pytest.mark.parametrize("second_pass", [False, True])
def test_default_path_motion_is_handheld(second_pass):
    """The defaults (2 rooms, 300 frames) move like a handheld RGB-D camera at 30 Hz: at most 1.5 cm and
    1.5 degrees between any two consecutive frames, the reverse pass's turnaround included, and still loop."""
    p = camera_path(SceneLayout(rooms=2), 300, second_pass=second_pass)
    st = motion_stats(p)
    assert st["step_max_m"] <= 0.015 + 1e-9 and st["turn_max_deg"] <= 1.5, st
    assert st["step_mean_m"] > (0.008 if second_pass else 0.014) and st["turn_mean_deg"] > 0.5, st
    # a loop: frames more than 30 apart at the same place and view, after the camera went away and came back
    pairs = _revisits(p)
    assert len(pairs) > 0
    assert _excursion(p, pairs) > (0.4 if second_pass else 1.2)
    # the camera stays inside the rooms, in the furniture-free corridor, below the ceiling
    xyz = p[:, :3, 3]
    assert (xyz[:, 0] > 0.8).all() and (xyz[:, 0] < 7.2).all() and (np.abs(xyz[:, 1] - 1.8) < 0.75).all()
    assert (xyz[:, 2] > 1.0).all() and (xyz[:, 2] < 2.0).all()
    r = p[:, :3, :3]
    np.testing.assert_allclose(np.einsum("nji,njk->nik", r, r), np.broadcast_to(np.eye(3), r.shape), atol=1e-9)
    assert np.allclose(np.linalg.det(r), 1.0)


@pytest.mark.parametrize("speed,turn_rate", [(0.01, 1.0), (0.03, 3.0), (0.08, 10.0)])
@pytest.mark.parametrize("second_pass", [False, True])
def test_path_respects_the_motion_caps(speed, turn_rate, second_pass):
    p = camera_path(SceneLayout(rooms=2), 300, second_pass=second_pass, speed=speed, turn_rate_deg=turn_rate)
    st = motion_stats(p)
    assert st["step_max_m"] <= speed + 1e-9 and st["turn_max_deg"] <= turn_rate, st
    assert st["step_max_m"] > 0.95 * speed  # it walks at the given speed, not slower
    assert len(_revisits(p)) > 0


def test_fast_preset_is_fast_and_covers_the_rooms():
    from slc2.data.synth.path import FAST

    p = camera_path(SceneLayout(rooms=2), 300, **FAST)
    st = motion_stats(p)
    assert st["step_mean_m"] > 0.07 and 5.0 < st["turn_max_deg"] <= 10.0, st
    # the long loop goes through the doorway into the second room and comes back: a large loop
    assert p[:, 0, 3].max() > 6.0 and _excursion(p, _revisits(p)) > 4.0


def test_longer_sequences_walk_a_larger_loop():
    short, long = (camera_path(SceneLayout(rooms=2), n) for n in (300, 900))
    assert np.ptp(short[:, 0, 3]) < 2.0 and long[:, 0, 3].max() > 6.0  # through the doorway
    assert motion_stats(long)["step_max_m"] <= 0.015 + 1e-9


def test_written_sequence_has_a_revisit(synth_dir):
    p = open_dataset(synth_dir).poses()
    n = len(p)
    d = np.linalg.norm(p[:, None, :3, 3] - p[None, :, :3, 3], axis=-1)
    ang = rotation_angle_deg(np.einsum("aji,bjk->abik", p[:, :3, :3], p[:, :3, :3]))
    gap = np.abs(np.arange(n)[:, None] - np.arange(n)[None, :])
    assert ((d < 1.0) & (ang < 35.0) & (gap > 30)).any()


def test_default_second_pass_sequence_sees_geometry(tmp_path):
    """The demo's sequence (300 frames, second pass), written small: every pixel has depth, nothing is too near
    (the camera stays in free space), and scene.json records the motion caps."""
    out = synthesize(tmp_path / "seq", SynthConfig(seed=1, frames=300, width=40, height=30, second_pass=True))
    ds = open_dataset(out)
    near = []
    for t in range(0, 300, 10):
        f = ds[t]
        assert (f.depth > 0).all(), t
        near.append(f.depth.min())
    assert min(near) > 0.5, min(near)
    cfg = json.loads((out / "scene.json").read_text())["generator"]["config"]
    assert (cfg["speed"], cfg["turn_rate_deg"], cfg["second_pass"]) == (0.015, 1.5, True)
    assert motion_stats(ds.poses())["turn_max_deg"] <= 1.5


def test_second_pass_turns_around_smoothly_and_retraces():
    p = camera_path(SceneLayout(), 300, second_pass=True)
    view_x = p[:, 0, 2]  # camera z axis along the row of rooms
    assert (view_x[:60] > 0.8).all() and (view_x[-60:] < -0.8).all()  # looks ahead, then back
    # the turn through 180 degrees is spread over many frames, never more than the cap per frame
    turning = np.where(np.abs(view_x) < 0.7)[0]
    assert turning.max() - turning.min() > 60
    assert motion_stats(p[turning.min() - 5:turning.max() + 5])["turn_max_deg"] <= 1.5
    # the reverse pass walks the same loop: every later position is on the forward pass's path
    fwd, rev = p[:turning.min(), :3, 3], p[turning.max():, :3, 3]
    gap = np.linalg.norm(rev[:, None, :2] - fwd[None, :, :2], axis=-1).min(axis=1)
    assert gap.max() < 0.02, gap.max()


def test_noise_changes_depth_within_model(tmp_path):
    cfg = dict(frames=2, width=80, height=60)
    clean = open_dataset(synthesize(tmp_path / "clean", SynthConfig(seed=1, **cfg)))[0]
    noisy = open_dataset(synthesize(tmp_path / "noisy", SynthConfig(
        seed=1, noise=SensorNoise(depth_sigma=1.0, holes=0.02, color_sigma=3.0), **cfg)))[0]
    holes = (noisy.depth == 0) & (clean.depth > 0)
    assert 0.005 < holes.mean() < 0.2
    both = (noisy.depth > 0) & (clean.depth > 0)
    err = noisy.depth[both] - clean.depth[both]
    sigma = 0.0012 + 0.0019 * (clean.depth[both] - 0.4) ** 2
    assert 0.5 < np.std(err / sigma) < 1.5  # noise follows the z^2 model
    assert np.abs(noisy.rgb.astype(int) - clean.rgb.astype(int)).mean() > 1.0


def test_scene_is_deterministic_and_varies_with_seed():
    a, b, c = build_scene(5, texels=32), build_scene(5, texels=32), build_scene(6, texels=32)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.textures, b.textures)
    assert a.vertices.shape != c.vertices.shape or not np.array_equal(a.vertices, c.vertices)
    three = build_scene(0, SceneLayout(rooms=3), texels=32)
    np.testing.assert_allclose(three.bounds[1], [12.0, 3.6, 2.6])


def test_failed_run_leaves_nothing(tmp_path, monkeypatch):
    import slc2.data.synth.writer as writer

    calls = {"n": 0}
    real = writer.write_labels_png

    def failing(path, labels):
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError("disk full (simulated)")
        real(path, labels)

    monkeypatch.setattr(writer, "write_labels_png", failing)
    with pytest.raises(OSError, match="simulated"):
        synthesize(tmp_path / "out", SynthConfig(frames=5, width=32, height=24))
    assert list(tmp_path.iterdir()) == []


def test_existing_output_refused_unless_overwrite(tmp_path):
    out = tmp_path / "seq"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    with pytest.raises(FileExistsError, match="already exists"):
        synthesize(out, SynthConfig(frames=2, width=32, height=24))
    synthesize(out, SynthConfig(frames=2, width=32, height=24), overwrite=True)
    assert not (out / "keep.txt").exists() and (out / "traj.txt").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seq"]


def test_bad_config_rejected(tmp_path):
    with pytest.raises(ValueError, match="unknown noise preset"):
        synthesize(tmp_path / "x", SynthConfig(noise="loud"))
    with pytest.raises(ValueError, match="rooms must be >= 1, got 0"):
        synthesize(tmp_path / "x", SynthConfig(rooms=0))
    with pytest.raises(ValueError, match="seed must be >= 0, got -5"):
        synthesize(tmp_path / "x", SynthConfig(seed=-5))
    # holes=2 used to be accepted and dropped 78 % of the depth
    with pytest.raises(ValueError, match=r"noise holes must be in \[0, 0.5\], got 2"):
        synthesize(tmp_path / "x", SynthConfig(noise=SensorNoise(holes=2.0)))
    # Depth past the 16-bit range (10 m at 6553.5 units per metre) would be stored clipped, i.e. wrong.
    with pytest.raises(ValueError, match="max_depth must be in"):
        synthesize(tmp_path / "x", SynthConfig(noise=SensorNoise(max_depth=20.0)))
    assert not (tmp_path / "x").exists()


def test_cli(tmp_path, capsys):
    from slc2.cli import main

    out = tmp_path / "cli"
    rc = main(["synth", "--out", str(out), "--seed", "2", "--rooms", "1", "--frames", "3", "--size", "48x32",
               "--noise", "depth_sigma=1,holes=0.01"])
    assert rc == 0
    err = capsys.readouterr().err
    assert "frame 3/3" in err
    ds = open_dataset(out)
    assert len(ds) == 3 and ds.size == (32, 48)
    meta = json.loads((out / "scene.json").read_text())
    assert meta["generator"]["config"]["noise"]["depth_sigma"] == 1.0 and len(meta["rooms"]) == 1
    assert main(["synth", "--out", str(out), "--frames", "3"]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["synth", "--out", str(tmp_path / "y"), "--size", "big"]) == 2
    assert "--size" in capsys.readouterr().err
    assert main(["synth", "--out", str(tmp_path / "y"), "--noise", "wobble=3"]) == 2
    assert "unknown key 'wobble'" in capsys.readouterr().err
    assert main(["synth", "--out", str(tmp_path / "y"), "--noise", "max_depth=0"]) == 2
    assert "max_depth" in capsys.readouterr().err
    assert not (tmp_path / "y").exists()


def test_cli_motion_options(tmp_path, capsys):
    from slc2.cli import main

    def config(*opts):
        out = tmp_path / "-".join(opts or ("default",))
        assert main(["synth", "--out", str(out), "--frames", "3", "--size", "32x24", "--quiet", *opts]) == 0
        return json.loads((out / "scene.json").read_text())["generator"]["config"]

    c = config()
    assert (c["speed"], c["turn_rate_deg"]) == (0.015, 1.5)
    c = config("--fast")
    assert (c["speed"], c["turn_rate_deg"]) == (0.08, 10.0)
    c = config("--fast", "--speed", "0.05")
    assert (c["speed"], c["turn_rate_deg"]) == (0.05, 10.0)
    c = config("--turn-rate", "2")
    assert (c["speed"], c["turn_rate_deg"]) == (0.015, 2.0)
    capsys.readouterr()
    for opt, value in (("--speed", "0"), ("--speed", "nan"), ("--speed", "0.6"), ("--turn-rate", "-1"),
                       ("--turn-rate", "50")):
        assert main(["synth", "--out", str(tmp_path / "bad"), opt, value]) == 2
        err = capsys.readouterr().err
        assert opt in err and "must be in (0," in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "bad").exists()
    with pytest.raises(ValueError, match=r"speed must be in \(0, 0.5\]"):
        SynthConfig(speed=1.0).validate()


def test_cli_unwritable_output_is_one_line_error(tmp_path):
    import subprocess
    import sys

    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    out = subprocess.run([sys.executable, "-m", "slc2", "synth", "--out", str(blocker / "scene"), "--frames", "5",
                          "--quiet"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 2
    assert out.stderr.startswith(f"slc2 synth: error: --out: {blocker} is a file") and "Traceback" not in out.stderr
    assert out.stderr.count("\n") == 1


def test_stale_temp_folders_of_dead_runs_are_removed(tmp_path):
    from slc2.data.synth.writer import remove_stale_temps

    out = tmp_path / "seq"
    dead = tmp_path / ".seq.tmp-999999999-abc"  # no such pid
    legacy = tmp_path / ".seq.tmp-k3j2"  # the name before pids were recorded
    live = tmp_path / f".seq.tmp-{os.getpid()}-xyz"
    other = tmp_path / ".other.tmp-999999999-abc"
    for p in (dead, legacy, live, other):
        p.mkdir()
    assert sorted(remove_stale_temps(out)) == sorted([dead, legacy])
    assert live.is_dir() and other.is_dir()
    synthesize(out, SynthConfig(rooms=1, frames=2, width=16, height=12))
    assert live.is_dir() and sorted(p.name for p in tmp_path.iterdir()) == sorted([live.name, other.name, "seq"])


def test_memory_estimate_grows_with_rooms_and_rays():
    from slc2.data.synth.writer import estimate_memory_bytes

    small = estimate_memory_bytes(SynthConfig(rooms=2))
    assert estimate_memory_bytes(SynthConfig(rooms=1000)) > 30e9 > small  # the 1000-room request that was killed
    assert estimate_memory_bytes(SynthConfig(rooms=2, ssaa=3)) > small


def test_replacing_restores_the_old_output_when_interrupted(tmp_path, monkeypatch):
    from slc2.data.synth import writer

    out = synthesize(tmp_path / "seq", SynthConfig(rooms=1, frames=2, width=16, height=12))
    (out / "marker").write_text("old")
    real = os.replace
    calls = []

    def interrupted_second_rename(src, dst):
        calls.append(dst)
        if len(calls) == 2:  # the old output has been moved aside; now the new one would go in
            raise KeyboardInterrupt
        real(src, dst)

    monkeypatch.setattr(writer.os, "replace", interrupted_second_rename)
    with pytest.raises(KeyboardInterrupt):
        synthesize(out, SynthConfig(rooms=1, frames=3, width=16, height=12), overwrite=True)
    monkeypatch.setattr(writer.os, "replace", real)
    assert (out / "marker").read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["seq"]
