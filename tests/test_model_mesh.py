"""Mesh extraction (slc2.model.mesh): marching cubes on analytic SDFs, culling, colours, labels, PLY output."""

from __future__ import annotations

import colorsys
import os

import numpy as np
import pytest
import torch

from slc2.model.mesh import Mesh, extract_mesh, grid_shape, label_colors, visible_points, write_ply

RADIUS = 0.5
VOXEL = 0.05
BOUNDS = np.array([[-0.8, -0.8, -0.8], [0.8, 0.8, 0.8]])


def sphere_sdf(p: torch.Tensor) -> torch.Tensor:
    return p.norm(dim=-1) - RADIUS


def position_color(p: torch.Tensor) -> torch.Tensor:
    return (p / 1.6 + 0.5).clamp(0, 1)


def octant_label(p: torch.Tensor) -> torch.Tensor:
    return (p[:, 0] > 0).long() + 2 * (p[:, 1] > 0).long() + 4 * (p[:, 2] > 0).long()


def face_normals(mesh: Mesh) -> np.ndarray:
    v = mesh.vertices[mesh.faces].astype(np.float64)
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def sorted_faces(mesh: Mesh) -> np.ndarray:
    """Faces as rows of their 9 vertex coordinates, rotated to start at the least vertex, rows sorted."""
    out = []
    for t in mesh.vertices[mesh.faces]:
        k = min(range(3), key=lambda i: tuple(t[i]))
        out.append(np.roll(t, -k, axis=0).reshape(-1))
    out = np.array(out).reshape(-1, 9)
    return out[np.lexsort(out.T[::-1])]


def camera_looking_at_origin(distance: float) -> np.ndarray:
    """c2w of a camera on the -z axis looking along +z (OpenCV axes: the identity rotation)."""
    c2w = np.eye(4)
    c2w[2, 3] = -distance
    return c2w


K = np.array([[100.0, 0.0, 79.5], [0.0, 100.0, 59.5], [0.0, 0.0, 1.0]])


def test_grid_covers_bounds():
    origin, n = grid_shape([[0, 0, 0], [1.0, 0.52, 0.3]], 0.1)
    assert np.array_equal(origin, [0, 0, 0])
    assert n == (11, 7, 4)  # 1.0 / 0.1 is exactly 10 cells; 0.52 needs 6 cells; 0.3 / 0.1 rounds to 3
    with pytest.raises(ValueError, match="bounds"):
        grid_shape([[0, 0, 0], [1, 0, 1]], 0.1)
    with pytest.raises(ValueError, match="voxel_size"):
        grid_shape([[0, 0, 0], [1, 1, 1]], 0.0)
    with pytest.raises(ValueError, match="voxel_size"):
        grid_shape([[0, 0, 0], [1, 1, 1]], 1e-4)


def test_sphere_vertices_on_surface_and_outward():
    mesh = extract_mesh(sphere_sdf, BOUNDS, VOXEL)
    assert mesh.vertices.dtype == np.float32 and mesh.faces.dtype == np.int32
    r = np.linalg.norm(mesh.vertices, axis=1)
    assert np.abs(r - RADIUS).max() < VOXEL / 2
    # A closed sphere: Euler characteristic V - E + F = 2 and every edge shared by exactly two faces.
    edges = np.sort(mesh.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert (counts == 2).all()
    assert len(mesh.vertices) - len(counts) + len(mesh.faces) == 2
    area = 0.5 * np.linalg.norm(
        np.cross(*(mesh.vertices[mesh.faces[:, i]] - mesh.vertices[mesh.faces[:, 0]] for i in (1, 2))), axis=1
    ).sum()
    assert abs(area - 4 * np.pi * RADIUS**2) / (4 * np.pi * RADIUS**2) < 0.03
    centroid = mesh.vertices[mesh.faces].mean(axis=1)
    assert (np.einsum("ij,ij->i", face_normals(mesh), centroid) > 0).all()  # normals into free space


def test_offset_bounds_place_vertices_in_world():
    shift = np.array([1.3, -2.0, 0.7])
    mesh = extract_mesh(lambda p: sphere_sdf(p - torch.tensor(shift, dtype=torch.float32)), BOUNDS + shift, VOXEL)
    assert np.abs(np.linalg.norm(mesh.vertices - shift, axis=1) - RADIUS).max() < VOXEL / 2


def test_colors_and_labels_per_vertex():
    mesh = extract_mesh(sphere_sdf, BOUNDS, VOXEL, color_fn=position_color, label_fn=octant_label)
    v = torch.from_numpy(mesh.vertices)
    want = np.rint(position_color(v).numpy().astype(np.float64) * 255).astype(np.uint8)
    assert mesh.colors.dtype == np.uint8 and np.array_equal(mesh.colors, want)
    assert mesh.labels.dtype == np.int32 and np.array_equal(mesh.labels, octant_label(v).numpy())
    assert set(np.unique(mesh.labels)) == set(range(8))
    pal = label_colors(mesh.labels)
    assert pal.shape == (len(v), 3) and pal.dtype == np.uint8
    assert np.array_equal(pal, label_colors(octant_label(v).numpy()))


def test_label_palette_fixed():
    pal = label_colors(np.arange(-1, 40))
    assert tuple(pal[0]) == (128, 128, 128)
    assert len({tuple(c) for c in pal[1:]}) == 40  # distinct colours for 40 classes
    assert np.array_equal(label_colors(np.array([3, -1, 3, -7])), pal[[4, 0, 4, 0]])
    # The documented formula, checked against the standard library's HSV conversion.
    for lab, c in zip(range(40), pal[1:]):
        h = (0.1 + 0.6180339887498949 * lab) % 1.0
        want = colorsys.hsv_to_rgb(h, 0.75, 0.95 if lab % 2 == 0 else 0.7)
        assert np.abs(c.astype(float) - np.array(want) * 255).max() <= 0.5 + 1e-9
    with pytest.raises(ValueError, match="labels"):
        label_colors(np.array([0.5]))


def test_empty_volume_gives_empty_mesh():
    for sdf in (lambda p: p.norm(dim=-1) + 1.0, lambda p: -torch.ones(len(p))):
        mesh = extract_mesh(sdf, BOUNDS, VOXEL, color_fn=position_color, label_fn=octant_label)
        assert mesh.vertices.shape == (0, 3) and mesh.faces.shape == (0, 3)
        assert mesh.colors.shape == (0, 3) and mesh.labels.shape == (0,)
    assert extract_mesh(sphere_sdf, BOUNDS, VOXEL, views=[]).faces.shape == (0, 3)  # no view sees anything
    # Seen by a camera that looks away from the sphere: nothing survives.
    away = camera_looking_at_origin(-3.0)
    assert extract_mesh(sphere_sdf, BOUNDS, VOXEL, views=[(K, away, (120, 160))]).faces.shape == (0, 3)


def test_non_finite_sdf_masked():
    def holed(p):
        d = sphere_sdf(p)
        return torch.where(p[:, 0] > 0.2, torch.full_like(d, float("nan")), d)

    full = extract_mesh(sphere_sdf, BOUNDS, VOXEL)
    mesh = extract_mesh(holed, BOUNDS, VOXEL)
    assert 0 < len(mesh.faces) < len(full.faces)
    assert np.abs(np.linalg.norm(mesh.vertices, axis=1) - RADIUS).max() < VOXEL / 2
    assert mesh.vertices[:, 0].max() <= 0.2 + 1e-6  # no face in a cell touching a NaN


def test_culling_keeps_near_side():
    dist = 3.0
    c2w = camera_looking_at_origin(dist)
    mesh = extract_mesh(sphere_sdf, BOUNDS, VOXEL, views=[(K, c2w, (120, 160))], max_view_depth=dist)
    full = extract_mesh(sphere_sdf, BOUNDS, VOXEL)
    assert 0.35 * len(full.vertices) < len(mesh.vertices) < 0.6 * len(full.vertices)
    assert mesh.vertices[:, 2].max() <= 1e-6  # z-depth <= 3 m is the half facing the camera
    assert (face_normals(mesh)[:, 2] < 0.5).all()  # outward normals face the camera, none points away
    assert np.abs(np.linalg.norm(mesh.vertices, axis=1) - RADIUS).max() < VOXEL / 2
    used = np.zeros(len(mesh.vertices), bool)
    used[mesh.faces] = True
    assert used.all()  # unreferenced vertices removed


def room_sdf(p: torch.Tensor) -> torch.Tensor:
    """Inside of the box [-0.7, 0.7]^3: positive (free) inside, the walls its zero level."""
    return (0.7 - p.abs()).min(dim=-1).values


def _band_view():
    band = K.copy()
    band[1, 2] = 9.5  # a 20-row image centred on the optical axis
    return sphere_sdf, [(band, camera_looking_at_origin(2.0), (20, 160))], None


def _inside_room_views():
    # Two cameras inside the room (bounds), one turned 90 degrees about y, seeing parts of several walls.
    a = np.eye(4)
    a[:3, 3] = [0.1, -0.2, 0.0]
    b = np.eye(4)
    b[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]
    b[:3, 3] = [0.0, 0.1, 0.2]
    return room_sdf, [(K, a, (120, 160)), (K, b, (120, 160))], 0.9


@pytest.mark.parametrize("scene", [_band_view, _inside_room_views], ids=["sphere-band", "inside-room"])
def test_culling_equals_culling_the_full_mesh(scene):
    # Evaluating the SDF only near the frusta must keep exactly the faces of the full mesh whose three
    # vertices are seen.
    sdf, views, depth = scene()
    mesh = extract_mesh(sdf, BOUNDS, VOXEL, views=views, max_view_depth=depth)
    full = extract_mesh(sdf, BOUNDS, VOXEL)
    keep = visible_points(full.vertices, views, depth)[full.faces].all(axis=1)
    assert 0 < keep.sum() < 0.7 * len(full.faces)
    assert np.array_equal(sorted_faces(mesh), sorted_faces(Mesh(full.vertices, full.faces[keep])))
    assert visible_points(mesh.vertices, views, depth).all()


def test_visible_points_rule():
    c2w = camera_looking_at_origin(1.0)
    w, h = 160, 120
    # Camera-frame points at z = 1 whose pixels straddle the image border (pixel areas end at W - 0.5).
    def at(u, v, z=1.0):
        return [(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z - 1.0]

    pts = np.array([at(-0.49, 0), at(-0.51, 0), at(w - 0.51, 5), at(w - 0.49, 5), at(3, h - 0.6), at(3, h - 0.4),
                    at(10, 10, -1.0), at(10, 10, 4.0)])
    seen = visible_points(pts, [(K, c2w, (h, w))], max_view_depth=3.0)
    assert seen.tolist() == [True, False, True, False, True, False, False, False]
    assert not visible_points(pts, []).any()
    with pytest.raises(ValueError, match="views\\[0\\]"):
        visible_points(pts, [(K, np.eye(3), (h, w))])


def test_chunking_does_not_change_result():
    views = [(K, camera_looking_at_origin(2.5), (120, 160))]
    kw = dict(color_fn=position_color, label_fn=octant_label, views=views, max_view_depth=2.6)
    a = extract_mesh(sphere_sdf, BOUNDS, VOXEL, chunk=1000, **kw)
    b = extract_mesh(sphere_sdf, BOUNDS, VOXEL, chunk=1_000_000, **kw)
    assert len(a.faces) > 0
    for x, y in ((a.vertices, b.vertices), (a.faces, b.faces), (a.colors, b.colors), (a.labels, b.labels)):
        assert np.array_equal(x, y)


def test_ply_round_trip(tmp_path):
    o3d = pytest.importorskip("open3d")
    mesh = extract_mesh(sphere_sdf, BOUNDS, 0.1, color_fn=position_color, label_fn=octant_label)
    for name, colors in (("mesh.ply", None), ("mesh_semantic.ply", label_colors(mesh.labels))):
        write_ply(tmp_path / name, mesh, colors=colors)
        back = o3d.io.read_triangle_mesh(str(tmp_path / name))
        assert np.array_equal(np.asarray(back.vertices).astype(np.float32), mesh.vertices)
        assert np.array_equal(np.asarray(back.triangles), mesh.faces)
        want = mesh.colors if colors is None else colors
        assert np.array_equal(np.rint(np.asarray(back.vertex_colors) * 255).astype(np.uint8), want)
    plain = Mesh(mesh.vertices, mesh.faces)
    write_ply(tmp_path / "plain.ply", plain)
    assert b"red" not in (tmp_path / "plain.ply").read_bytes()[:400]
    assert sorted(os.listdir(tmp_path)) == ["mesh.ply", "mesh_semantic.ply", "plain.ply"]


def test_write_ply_errors_leave_nothing(tmp_path, monkeypatch):
    mesh = extract_mesh(sphere_sdf, BOUNDS, 0.2)
    with pytest.raises(FileNotFoundError, match="missing"):
        write_ply(tmp_path / "missing" / "mesh.ply", mesh)
    with pytest.raises(ValueError, match="colours"):
        write_ply(tmp_path / "mesh.ply", mesh, colors=np.zeros((2, 3), np.uint8))
    with pytest.raises(ValueError, match="face indices"):
        write_ply(tmp_path / "mesh.ply", Mesh(mesh.vertices, mesh.faces + len(mesh.vertices)))

    def fail(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        write_ply(tmp_path / "mesh.ply", mesh)
    assert os.listdir(tmp_path) == []


def test_bad_arguments():
    with pytest.raises(ValueError, match="chunk"):
        extract_mesh(sphere_sdf, BOUNDS, VOXEL, chunk=0)
    with pytest.raises(ValueError, match="max_view_depth"):
        extract_mesh(sphere_sdf, BOUNDS, VOXEL, views=[], max_view_depth=-1.0)
    with pytest.raises(ValueError, match="sdf_fn"):
        extract_mesh(lambda p: p[:, 0][:-1], BOUNDS, VOXEL)
    with pytest.raises(ValueError, match="color_fn"):
        extract_mesh(sphere_sdf, BOUNDS, VOXEL, color_fn=lambda p: p[:, :2])


def test_observed_box_is_what_the_depth_saw_inside_the_bounds():
    from slc2.model.mesh import observed_box

    K = np.array([[10.0, 0, 4.5], [0, 10.0, 3.5], [0, 0, 1]])
    depth = np.full((8, 10), 2.0, np.float32)
    depth[0, 0] = 0.0  # invalid pixels do not count
    pose = np.eye(4)
    pose[:3, 3] = [1.0, 0.0, 0.0]
    big = np.array([[-20.0, -20, -20], [20, 20, 20]])
    box = observed_box([depth], K, pose[None], big, pad=0.1, step=1)
    assert box[0, 2] == pytest.approx(1.9) and box[1, 2] == pytest.approx(2.1)  # the wall at z = 2, +-0.1
    assert box[0, 0] == pytest.approx(1.0 + (0 - 4.5) * 2.0 / 10.0 - 0.1)  # pixel column 0 at x = 1 - 0.9
    # Cut to the bounds; no valid depth at all: the bounds themselves.
    tight = np.array([[0.0, -20, -20], [20, 20, 2.0]])
    assert observed_box([depth], K, pose[None], tight, 0.1, 1)[1, 2] == 2.0
    assert np.array_equal(observed_box([np.zeros_like(depth)], K, pose[None], big, 0.1), big)
