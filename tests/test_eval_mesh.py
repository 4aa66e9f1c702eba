"""Mesh metrics: known answers on planes and boxes, culling, file errors, the CLI."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from slc2.cli import main as cli_main
from slc2.eval.mesh import CullConfig, MeshData, evaluate_mesh, load_mesh, sample_surface, subdivide

N = 20_000  # enough for the known answers below; the default 200k is exercised once in the CLI test


def _plane(x0, x1, y0, y1, z, n=1):
    """An axis-aligned square at depth z, split into 2 n^2 triangles."""
    xs, ys = np.linspace(x0, x1, n + 1), np.linspace(y0, y1, n + 1)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    v = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], 1)
    tris = []
    for i in range(n):
        for j in range(n):
            a, b, c, d = i * (n + 1) + j, (i + 1) * (n + 1) + j, (i + 1) * (n + 1) + j + 1, i * (n + 1) + j + 1
            tris += [[a, b, c], [a, c, d]]
    return MeshData(v, np.array(tris))


def _concat(*ms):
    vs, ts, off = [], [], 0
    for m in ms:
        vs.append(m.vertices)
        ts.append(m.triangles + off)
        off += len(m.vertices)
    return MeshData(np.concatenate(vs), np.concatenate(ts))


def _write(mesh: MeshData, path):
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices), o3d.utility.Vector3iVector(mesh.triangles))
    assert o3d.io.write_triangle_mesh(str(path), m)
    return path


def test_sampling_is_uniform_and_seeded():
    m = _concat(_plane(0, 1, 0, 1, 0), _plane(0, 2, 0, 1, 1))  # areas 1 and 2
    p = sample_surface(m, 30_000, np.random.default_rng(3))
    assert abs((p[:, 2] > 0.5).mean() - 2 / 3) < 0.01
    assert abs(p[p[:, 2] < 0.5, 0].mean() - 0.5) < 0.01
    np.testing.assert_array_equal(p, sample_surface(m, 30_000, np.random.default_rng(3)))


def test_mesh_against_itself_scores_the_floor(tmp_path):
    # The two meshes are sampled from independent seeds, so this measures the metric's floor, not a shared
    # draw: point-to-triangle distance has no sample-spacing floor, only float32 rounding (< 1e-4 cm here).
    m = _concat(_plane(0, 1, 0, 1, 0, n=3), _plane(0, 1, 0, 1, 0.5))
    r = evaluate_mesh(m, m, n_samples=N)
    assert r.accuracy_cm < 1e-4 and r.completion_cm < 1e-4
    assert r.completion_ratio_pct == 100.0
    re = evaluate_mesh(subdivide(m, 0.2), m, n_samples=N)  # the same surface, other triangles
    assert re.accuracy_cm < 1e-4 and re.completion_cm < 1e-4


def test_independent_sampling_seeds():
    from slc2.eval.mesh import sampling_rngs

    a, b = sampling_rngs(0)
    assert not np.array_equal(a.random(8), b.random(8))
    c, _ = sampling_rngs(0)
    a2, _ = sampling_rngs(0)
    assert np.array_equal(c.random(8), a2.random(8))  # still seeded


def test_default_synthetic_scene_floor_below_3_mm(tmp_path):
    # Nearest-sample distances had a 1.6 cm floor on this 260 m^2 scene (a re-triangulated perfect mesh scored
    # 1.59 cm, a 1 cm-shifted copy 0.93 cm); point-to-triangle keeps the floor under 0.3 cm at the defaults.
    from slc2.data.synth import SynthConfig, synthesize

    out = synthesize(tmp_path / "s", SynthConfig(frames=2, width=16, height=12))
    gt = load_mesh(out / "mesh.ply")
    same = evaluate_mesh(subdivide(gt, 1.0), gt)
    assert len(subdivide(gt, 1.0).triangles) > 2 * len(gt.triangles)
    assert same.accuracy_cm < 0.3 and same.completion_cm < 0.3
    shifted = MeshData(gt.vertices + np.array([0.0, 0.0, 0.01]), gt.triangles)
    moved = evaluate_mesh(shifted, gt)
    assert same.accuracy_cm < 0.05 < moved.accuracy_cm <= 1.0 + 1e-3


def test_one_centimetre_shift():
    gt = _plane(0, 1, 0, 1, 0.0)
    rec = _plane(0, 1, 0, 1, 0.01)
    r = evaluate_mesh(rec, gt, n_samples=N)
    # Every point is exactly 1 cm off the GT plane (to float32 rounding).
    assert r.accuracy_cm == pytest.approx(1.0, abs=1e-3)
    assert r.completion_cm == pytest.approx(1.0, abs=1e-3)
    assert r.completion_ratio_pct == 100.0
    r = evaluate_mesh(_plane(0, 1, 0, 1, 0.07), gt, n_samples=N)
    assert r.completion_ratio_pct == 0.0 and r.accuracy_cm == pytest.approx(7.0, abs=0.2)


def test_half_reconstruction_completion():
    gt = _plane(0, 1, 0, 1, 0.0)
    rec = _plane(0, 0.5, 0, 1, 0.0)
    r = evaluate_mesh(rec, gt, n_samples=N)
    assert r.accuracy_cm < 0.5  # everything reconstructed is right (sample spacing ~7 mm at 20k per m^2)
    # GT points with x < 0.55 are within 5 cm of the reconstruction: 55 %.
    assert r.completion_ratio_pct == pytest.approx(55.0, abs=1.5)
    # Mean distance of the missing half: 0.5 * 25 cm (+ ~0 for the present half) = 12.5 cm.
    assert r.completion_cm == pytest.approx(12.5, abs=0.6)


def _camera_at_origin():
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    return SimpleNamespace(K=K, c2w=np.eye(4), size=(100, 100))


def test_culling_frustum_and_occlusion():
    # The camera at the origin looks down +z at a wall at z = 2 (it sees x, y in [-1, 1]).
    wall = _plane(-4, 4, -4, 4, 2.0, n=4)
    hidden = _plane(-0.5, 0.5, -0.5, 0.5, 3.0)  # behind the wall, inside the frustum
    behind_cam = _plane(-0.5, 0.5, -0.5, 0.5, -1.0)  # outside the frustum
    rec = _concat(wall, hidden, behind_cam)
    cams = [_camera_at_origin()]

    plain = evaluate_mesh(rec, wall, n_samples=N)
    frustum = evaluate_mesh(rec, wall, n_samples=N, cull=CullConfig(cams, occlusion=False))
    full = evaluate_mesh(rec, wall, n_samples=N, cull=CullConfig(cams, occlusion=True))
    assert plain.accuracy_cm > 1.0  # the extra pieces count
    # Frustum culling removes the piece behind the camera; the seen wall is 4 m^2 and the hidden piece 1 m^2
    # at 1 m from it: accuracy about 1/5 m = 20 cm.
    assert frustum.accuracy_cm == pytest.approx(20.0, abs=2.0)
    # Occlusion also removes the hidden piece: only the seen wall remains.
    assert full.rec_to_gt_m.max() < 0.05 and full.accuracy_cm < 1.0
    assert frustum.rec_to_gt_m.max() > 0.9
    assert full.completion_ratio_pct == pytest.approx(100.0, abs=0.1)
    # Without culling the GT, the unseen wall (60 of 64 m^2) counts as incomplete.
    nogt = evaluate_mesh(rec, wall, n_samples=N, cull=CullConfig(cams, cull_gt=False))
    assert nogt.completion_ratio_pct < 15.0


def test_rendered_depth_is_z_depth():
    from slc2.eval.mesh import _Visibility

    cam = SimpleNamespace(K=np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]]), c2w=np.eye(4), size=(100, 100))
    vis = _Visibility(CullConfig([cam], render_scale=0.5), _plane(-5, 5, -5, 5, 2.0))
    depth = vis.cams[0][4]
    np.testing.assert_allclose(depth, 2.0, rtol=1e-5)  # a fronto-parallel plane has constant z-depth


def test_mesh_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.ply"):
        load_mesh(tmp_path / "nope.ply")
    junk = tmp_path / "junk.ply"
    junk.write_text("this is not a mesh\n")
    with pytest.raises(ValueError, match="junk.ply"):
        load_mesh(junk)
    with pytest.raises(ValueError, match="n_samples"):
        evaluate_mesh(_plane(0, 1, 0, 1, 0), _plane(0, 1, 0, 1, 0), n_samples=0)


def test_cli_mesh(tmp_path, capsys):
    gt = _write(_plane(0, 1, 0, 1, 0.0, n=2), tmp_path / "gt.ply")
    rec = _write(_plane(0, 1, 0, 1, 0.01, n=2), tmp_path / "rec.ply")
    assert cli_main(["eval", "mesh", str(rec), str(gt), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["samples"] == 200_000 and out["culled"] is False
    assert out["accuracy_cm"] == pytest.approx(1.0, abs=1e-3) and out["completion_ratio_pct"] == 100.0
    assert cli_main(["eval", "mesh", str(tmp_path / "missing.ply"), str(gt)]) == 2
    assert "missing.ply" in capsys.readouterr().err


def test_cli_mesh_cull_with_dataset(redkitchen, capsys, tmp_path):
    # A box around the kitchen's camera path: culling keeps what the cameras saw.
    from slc2.eval.datasets import dataset_cameras

    cams = dataset_cameras(redkitchen, stride=100)
    assert 5 <= len(cams) <= 10
    c = np.stack([cm.c2w[:3, 3] for cm in cams]).mean(0)
    walls = [_plane(c[0] - 3, c[0] + 3, c[1] - 3, c[1] + 3, c[2] + dz, n=2) for dz in (-3.0, 3.0)]
    box = _write(_concat(*walls), tmp_path / "box.ply")
    rc = cli_main(["eval", "mesh", str(box), str(box), "--dataset", str(redkitchen), "--cull-stride", "100",
                   "--samples", "5000", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["culled"] is True and out["accuracy_cm"] < 1.0 and out["completion_ratio_pct"] > 99.0


def test_culling_a_barely_seen_mesh_draws_bounded_batches_and_reports_its_samples(monkeypatch):
    import slc2.eval.mesh as mesh_mod

    draws = []
    real = mesh_mod.sample_surface

    def counting(mesh, n, rng):
        draws.append(n)
        return real(mesh, n, rng)

    monkeypatch.setattr(mesh_mod, "sample_surface", counting)
    cams = [_camera_at_origin()]
    n = 2000
    # A 0.04 m^2 patch in view and a 40 m^2 plane behind the camera: about 1 sample in 1000 is seen.
    rec = _concat(_plane(-0.1, 0.1, -0.1, 0.1, 2.0), _plane(-3.2, 3.2, -3.2, 3.2, -1.0))
    gt = _plane(-1, 1, -1, 1, 2.0)
    r = evaluate_mesh(rec, gt, n_samples=n, cull=CullConfig(cams, occlusion=False))
    # Each resampling draw stays bounded (before: n / 1e-3 points, 220 M at the default 200k samples).
    assert max(draws) <= mesh_mod._MAX_DRAW_FACTOR * n
    # Fewer than n seen points exist after the bounded rounds: the result says how many it used.
    assert 0 < r.samples < n
    assert r.samples == min(len(r.rec_to_gt_m), len(r.gt_to_rec_m))
    assert r.rec_to_gt_m.max() < 0.1  # only the seen patch (on the GT wall; the other piece is 3 m away)
    # A reconstruction entirely out of view is one clear error, after bounded draws.
    draws.clear()
    with pytest.raises(ValueError, match="no part of the mesh is seen"):
        evaluate_mesh(_plane(-0.5, 0.5, -0.5, 0.5, -1.0), gt, n_samples=n, cull=CullConfig(cams, occlusion=False))
    assert max(draws) <= mesh_mod._MAX_DRAW_FACTOR * n


def test_subdivide_keeps_the_surface_and_bounds_edges():
    m = _concat(_plane(0, 1, 0, 1, 0), _plane(0, 2, 0, 1, 1))
    fine = subdivide(m, 0.1)
    c = fine.vertices[fine.triangles]
    assert np.linalg.norm(c - np.roll(c, 1, axis=1), axis=2).max() <= 0.1
    area = 0.5 * np.linalg.norm(np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]), axis=1).sum()
    assert area == pytest.approx(3.0)


def test_bad_ply_keeps_stdout_clean(tmp_path, capfd):
    bad = tmp_path / "bad.ply"
    bad.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1\n")
    gt = _write(_plane(0, 1, 0, 1, 0.0), tmp_path / "gt.ply")
    assert cli_main(["eval", "mesh", str(bad), str(gt), "--json"]) == 2
    cap = capfd.readouterr()
    assert cap.out == "" and "\x1b[" not in cap.err and "bad.ply: not a readable triangle mesh" in cap.err
