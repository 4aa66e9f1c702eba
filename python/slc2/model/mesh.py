"""Mesh extraction from a signed-distance field: marching cubes over the scene bounds, culled to the views.

The module knows nothing of the networks: it takes plain callables on world points (the SDF, and optionally
colour and semantic label heads) so that any field, analytic or learned, can be meshed.

Grid. The SDF is sampled on the lattice ``bounds[0] + voxel_size * (i, j, k)`` for ``i = 0 .. n_x - 1``
(likewise ``j``, ``k``) with ``n = ceil((bounds[1] - bounds[0]) / voxel_size) + 1`` per axis (a ratio within
1e-6 of an integer is taken as that integer), so the first vertex sits exactly on the lower corner and the
last one on or less than one voxel beyond the upper corner: the grid always covers the bounds (so ``sdf_fn``
must accept points up to one voxel past ``bounds[1]``, e.g. by clamping its normalised input). Marching cubes
(``skimage.measure.marching_cubes``, Lewiner, level 0) then runs on the ``n_x x n_y x n_z`` volume; the SDF is
positive in free space, and the faces are wound so their normals point into free space (towards rising SDF).

Unknown values. A grid vertex whose SDF is not finite (NaN or +-inf), or that was not evaluated because no
view can see the cells around it, is *masked*: a cell (cube of 8 grid vertices) with any masked corner makes
no faces. Masking is done here, after marching cubes on a volume whose masked values are filled with a
positive (free-space) stand-in, by dropping every face whose cell is masked (a face is assigned to the cell
that contains its centroid); ``skimage``'s own ``mask`` argument is not used, its per-cell rule being an
undocumented detail.

Culling (``views``). A face is kept only when **all three of its vertices** are seen by at least one view
each (not necessarily the same one), as Co-SLAM culls by its keyframes: a point is seen by a view when it is
in front of the camera (``z > 0``), projects inside the image (``-0.5 <= u < W - 0.5`` and likewise ``v``:
the pixel areas around the integer pixel centres, ``u = fx * x / z + cx``) and, with ``max_view_depth``, has
``z <= max_view_depth``. Only cells whose bounding sphere meets some view's frustum are evaluated (a
conservative test, so culling the full mesh gives the same faces); with few or narrow views most of the
volume is never passed to ``sdf_fn``. After culling, unreferenced vertices are removed and faces reindexed.
Colours and labels are evaluated on the final vertices only.

Memory. Peak memory is about 11 bytes per grid vertex (the float32 volume and a few bool masks; the frustum
test works slab by slab), plus one evaluation chunk (``chunk * 12`` bytes of points, what ``sdf_fn``
allocates for them, and at most ``max(chunk, 2**20)`` int64 indices), plus the marching-cubes output before
culling (about ``12 * V + 24 * F`` bytes with its normals and values). Measured: a 200^3 grid raised the
peak RSS by 86 MB.

Time (2026-12-15, the project's 2-core CPU VM shared with other jobs, load average 5; benchmarks/history/data-and-mesh.md
"Mesh extraction"): a 200^3 grid (8.0 M vertices) of an analytic sphere SDF in torch takes 0.6-0.9 s without
views under ``torch.set_num_threads(1)`` (SDF sampling ~0.4 s, marching cubes ~0.16 s) and 2.5-4.5 s with 2
threads, where torch's threads contend with the other jobs; culling to 20 views adds 1.0-1.4 s.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from .._atomic import atomic_write
from ..geometry.camera import intrinsics_params, project_points, transform_points
from ..geometry.se3 import invert_pose

__all__ = ["Mesh", "cull_to_depth", "extract_mesh", "grid_shape", "observed_box", "visible_points", "label_colors",
           "write_ply"]

_MAX_GRID_POINTS = 2**31 - 1  # faces are int32, and beyond this a grid does not fit in memory anyway
_INDEX_BLOCK = 2**20  # flat grid indices gathered per block, so index arrays stay bounded

PointFn = Callable[[torch.Tensor], torch.Tensor]


@dataclass
class Mesh:
    """A triangle mesh in world metres.

    Attributes:
        vertices: float32 ``[V, 3]``.
        faces: int32 ``[F, 3]``, indices into ``vertices``, normals (right-hand rule) towards free space.
        colors: uint8 ``[V, 3]`` RGB or None.
        labels: int32 ``[V]`` class ids, ``-1`` unknown, or None.
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None = None
    labels: np.ndarray | None = None

    @property
    def is_empty(self) -> bool:
        return len(self.faces) == 0


def _empty_mesh(with_colors: bool, with_labels: bool) -> Mesh:
    return Mesh(
        np.zeros((0, 3), np.float32),
        np.zeros((0, 3), np.int32),
        np.zeros((0, 3), np.uint8) if with_colors else None,
        np.zeros(0, np.int32) if with_labels else None,
    )


def grid_shape(bounds: Any, voxel_size: float) -> tuple[np.ndarray, tuple[int, int, int]]:
    """The lattice origin (float64 ``[3]``, = ``bounds[0]``) and vertex counts ``(n_x, n_y, n_z)``.

    ``n = ceil(extent / voxel_size) + 1`` per axis (a ratio within 1e-6 of an integer counts as it), so the
    lattice ``origin + voxel_size * (i, j, k)`` covers the bounds. Bad bounds or voxel size raise ValueError.
    """
    b = np.asarray(bounds, dtype=np.float64)
    if b.shape != (2, 3) or not np.isfinite(b).all():
        raise ValueError(f"bounds: expected finite [2, 3] (min corner, max corner), got {b.tolist()}")
    if not (b[1] > b[0]).all():
        raise ValueError(f"bounds: max corner must exceed min corner on every axis, got {b.tolist()}")
    if not (isinstance(voxel_size, (int, float)) and math.isfinite(voxel_size) and voxel_size > 0):
        raise ValueError(f"voxel_size: expected a positive number of metres, got {voxel_size!r}")
    ratio = (b[1] - b[0]) / voxel_size
    near = np.abs(ratio - np.rint(ratio)) < 1e-6
    cells = np.where(near, np.rint(ratio), np.ceil(ratio)).astype(np.int64)
    n = tuple(int(c) + 1 for c in cells)
    if math.prod(n) > _MAX_GRID_POINTS:
        raise ValueError(
            f"voxel_size: {voxel_size} m gives a {n[0]}x{n[1]}x{n[2]} grid over the bounds, more than "
            f"{_MAX_GRID_POINTS} vertices; use a larger voxel size"
        )
    return b[0].copy(), n  # type: ignore[return-value]


def observed_box(depths: Sequence[np.ndarray], K: np.ndarray, poses: np.ndarray, bounds: Any, pad: float,
                 step: int = 4) -> np.ndarray:
    """``[2, 3]``: the box around the valid depth of ``depths`` (every ``step``-th pixel) back-projected at
    ``poses [N, 4, 4]``, grown by ``pad`` and cut to ``bounds``. The map's bounds may be much larger than what
    the camera saw (a generous margin costs the hash grid little, a dense grid of cells a lot), so meshing
    runs over this box. Without any valid depth: ``bounds``."""
    from ..geometry.overlap import make_view

    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for depth, pose in zip(depths, np.asarray(poses, np.float64)):
        pts = make_view(np.asarray(depth), K, pose, step=step).points
        if len(pts):
            lo, hi = np.minimum(lo, pts.min(0)), np.maximum(hi, pts.max(0))
    b = np.asarray(bounds, np.float64)
    if not np.all(hi >= lo):
        return b.copy()
    box = np.stack([np.maximum(lo - pad, b[0]), np.minimum(hi + pad, b[1])])
    return box if np.all(box[1] > box[0]) else b.copy()


def _parse_views(views: Sequence | None, max_view_depth: float | None) -> list:
    """Views as ``(fx, fy, cx, cy, K, c2w float64 [4, 4], w2c [4, 4], H, W)``; bad entries raise ValueError."""
    if max_view_depth is not None and not (math.isfinite(max_view_depth) and max_view_depth > 0):
        raise ValueError(f"max_view_depth: expected a positive number of metres or None, got {max_view_depth!r}")
    if views is None:
        return []
    out = []
    for n, view in enumerate(views):
        try:
            K, c2w, size = view
            h, w = (int(s) for s in size)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"views[{n}]: expected (K [3, 3], c2w [4, 4], (H, W)), got {view!r}") from exc
        fx, fy, cx, cy = intrinsics_params(K, name=f"views[{n}] K")
        c2w = np.asarray(c2w.detach().cpu() if isinstance(c2w, torch.Tensor) else c2w, dtype=np.float64)
        if c2w.shape != (4, 4) or not np.isfinite(c2w).all():
            raise ValueError(f"views[{n}] c2w: expected a finite [4, 4] pose, got shape {list(c2w.shape)}")
        if h <= 0 or w <= 0:
            raise ValueError(f"views[{n}]: image size must be positive, got {h} x {w}")
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        out.append((fx, fy, cx, cy, K, c2w, invert_pose(c2w), h, w))
    return out


def visible_points(points: np.ndarray, views: Sequence, max_view_depth: float | None = None) -> np.ndarray:
    """``bool [N]``: which world points ``[N, 3]`` at least one view sees (the culling rule of the module doc).

    ``views``: ``(K [3, 3], c2w [4, 4], (H, W))`` each; an empty list sees nothing.
    """
    return _visible(np.asarray(points, dtype=np.float64), _parse_views(views, max_view_depth), max_view_depth)


def _visible(points: np.ndarray, parsed: list, max_view_depth: float | None) -> np.ndarray:
    seen = np.zeros(len(points), bool)
    for _fx, _fy, _cx, _cy, K, _c2w, w2c, h, w in parsed:
        todo = np.flatnonzero(~seen)
        if not len(todo):
            break
        uv, z = project_points(transform_points(points[todo], w2c), K)
        ok = (z > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < h - 0.5)
        if max_view_depth is not None:
            ok &= z <= max_view_depth
        seen[todo[ok]] = True
    return seen


def cull_to_depth(mesh: Mesh, views: Sequence, depths: Sequence[np.ndarray], margin: float) -> Mesh:
    """Keep the faces whose vertices some view *observed*: inside its image, in front of the camera, on a
    pixel with valid depth ``d > 0`` and no farther than ``d + margin`` (so space hidden behind the observed
    surface, which the map never learnt, is dropped; free space in front of it is kept).

    Args:
        mesh: the mesh (colours and labels follow the kept vertices).
        views: ``(K [3, 3], c2w [4, 4], (H, W))`` each, as for :func:`extract_mesh`.
        depths: ``float32 [H, W]`` metres per view (0 invalid), nearest-pixel lookup.
        margin: metres behind the observed depth still counted as observed (e.g. the SDF truncation).
    """
    if len(views) != len(depths):
        raise ValueError(f"cull_to_depth: {len(views)} views but {len(depths)} depth maps")
    parsed = _parse_views(views, None)
    pts = np.asarray(mesh.vertices, dtype=np.float64)
    seen = np.zeros(len(pts), bool)
    for (_fx, _fy, _cx, _cy, K, _c2w, w2c, h, w), depth in zip(parsed, depths):
        todo = np.flatnonzero(~seen)
        if not len(todo):
            break
        uv, z = project_points(transform_points(pts[todo], w2c), K)
        u, v = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
        ok = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        d = np.zeros(len(todo))
        d[ok] = np.asarray(depth)[v[ok], u[ok]]
        ok &= (d > 0) & (z <= d + margin)
        seen[todo[ok]] = True
    faces = mesh.faces[seen[mesh.faces].all(axis=1)]
    used = np.zeros(len(pts), bool)
    used[faces.reshape(-1)] = True
    verts, faces = _compact(mesh.vertices, faces)
    return Mesh(
        vertices=verts, faces=faces.astype(np.int32),
        colors=None if mesh.colors is None else mesh.colors[used],
        labels=None if mesh.labels is None else mesh.labels[used],
    )


def _frustum_planes(view: tuple, far: float) -> np.ndarray:
    """``[6, 4]`` camera-frame planes ``(n, d)``, ``n`` unit, such that ``n . x + d >= 0`` inside the frustum.

    Sides through the image border (pixel areas, ``-0.5 .. W - 0.5``), near ``z >= 0``, far ``z <= far``.
    """
    fx, fy, cx, cy, _K, _c2w, _w2c, h, w = view
    lo_x, hi_x = (-0.5 - cx) / fx, (w - 0.5 - cx) / fx  # x / z on the left and right borders
    lo_y, hi_y = (-0.5 - cy) / fy, (h - 0.5 - cy) / fy
    planes = np.array(
        [
            [1.0, 0.0, -lo_x, 0.0],  # x - lo_x z >= 0
            [-1.0, 0.0, hi_x, 0.0],  # hi_x z - x >= 0
            [0.0, 1.0, -lo_y, 0.0],
            [0.0, -1.0, hi_y, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, -1.0, far],
        ]
    )
    planes /= np.linalg.norm(planes[:, :3], axis=1, keepdims=True)
    return planes


def _candidate_cells(origin: np.ndarray, n: tuple, voxel: float, parsed: list, max_view_depth) -> np.ndarray:
    """``bool [n_x - 1, n_y - 1, n_z - 1]``: cells whose bounding sphere meets at least one view's frustum.

    Each view tests only the block of cells inside its frustum's world bounding box, slab by slab along x.
    """
    cells = tuple(k - 1 for k in n)
    cand = np.zeros(cells, bool)
    radius = 0.5 * math.sqrt(3.0) * voxel
    lo_world, hi_world = origin, origin + voxel * np.asarray(cells, np.float64)
    box = np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)], np.float64)
    box_corners = lo_world + box * (hi_world - lo_world)
    for view in parsed:
        fx, fy, cx, cy, _K, c2w, w2c, h, w = view
        far = float(transform_points(box_corners, w2c)[:, 2].max())  # no grid point lies farther
        if far <= 0.0:
            continue  # the whole grid is behind the camera
        if max_view_depth is not None:
            far = min(far, max_view_depth)
        planes = _frustum_planes(view, far)
        # World bounding box of the frustum (apex and the far rectangle), grown by the cell radius.
        u = np.array([-0.5, w - 0.5])
        v = np.array([-0.5, h - 0.5])
        rect = np.array([[(uu - cx) / fx * far, (vv - cy) / fy * far, far] for uu in u for vv in v])
        pts = transform_points(np.vstack([np.zeros((1, 3)), rect]), c2w)
        lo = np.floor((pts.min(0) - radius - origin) / voxel - 0.5).astype(np.int64)
        hi = np.ceil((pts.max(0) + radius - origin) / voxel - 0.5).astype(np.int64) + 1
        lo, hi = np.maximum(lo, 0), np.minimum(hi, cells)
        if (hi <= lo).any():
            continue
        # Cell centres of one x-slab at a time, in the camera frame: (n . (R^T (p - t)) + d) >= -radius.
        rot_n = planes[:, :3] @ w2c[:3, :3]  # [6, 3] plane normals in world axes
        off = planes[:, 3] + planes[:, :3] @ w2c[:3, 3]
        jj = origin[1] + voxel * (np.arange(lo[1], hi[1]) + 0.5)
        kk = origin[2] + voxel * (np.arange(lo[2], hi[2]) + 0.5)
        yz = rot_n[:, 1, None, None] * jj[None, :, None] + rot_n[:, 2, None, None] * kk[None, None, :]
        yz += off[:, None, None]
        for i in range(lo[0], hi[0]):
            x = origin[0] + voxel * (i + 0.5)
            inside = ((yz + rot_n[:, 0, None, None] * x) >= -radius).all(axis=0)
            cand[i, lo[1] : hi[1], lo[2] : hi[2]] |= inside
    return cand


def _halves(axis: int) -> tuple[tuple, tuple]:
    """Index tuples dropping the last / the first entry along ``axis`` of a 3-d array."""
    lead, trail = [slice(None)] * 3, [slice(None)] * 3
    lead[axis], trail[axis] = slice(0, -1), slice(1, None)
    return tuple(lead), tuple(trail)


def _cells_to_corners(cells: np.ndarray) -> np.ndarray:
    """``bool [n_x, n_y, n_z]``: grid vertices that are a corner of at least one marked cell ``[n - 1]``."""
    out = cells
    for axis in range(3):
        shape = list(out.shape)
        shape[axis] += 1
        grown = np.zeros(shape, bool)
        lead, trail = _halves(axis)
        grown[lead] |= out
        grown[trail] |= out
        out = grown
    return out


def _corners_to_cells(points: np.ndarray) -> np.ndarray:
    """``bool [n - 1]``: cells whose 8 corners are all marked in ``points [n_x, n_y, n_z]``."""
    out = points
    for axis in range(3):
        lead, trail = _halves(axis)
        out = out[lead] & out[trail]
    return out


def _grid_points(idx: np.ndarray, origin: np.ndarray, n: tuple, voxel: float) -> np.ndarray:
    """World points float32 ``[M, 3]`` of flat grid indices ``[M]`` (row-major over ``(i, j, k)``)."""
    nyz = n[1] * n[2]
    ijk = np.stack((idx // nyz, (idx // n[2]) % n[1], idx % n[2]), axis=1)
    return (origin + voxel * ijk).astype(np.float32)


def _eval_chunks(fn: PointFn, points: np.ndarray, chunk: int, device, name: str, width: int) -> np.ndarray:
    """``fn`` on float32 points ``[M, 3]`` in chunks of ``chunk``, under no_grad: ``[M, width]`` (or ``[M]``)."""
    outs = []
    with torch.no_grad():
        for s in range(0, len(points), chunk):
            part = points[s : s + chunk]
            out = fn(torch.from_numpy(part).to(device)).detach().cpu().numpy()
            if out.size != len(part) * width:
                raise ValueError(f"{name}: expected {width} value(s) per point for {len(part)} points, got {out.shape}")
            outs.append(out.reshape(len(part), width))
    return np.concatenate(outs)


def _sample_sdf(sdf_fn: PointFn, todo: np.ndarray, origin, n, voxel, chunk: int, device) -> np.ndarray:
    """float32 volume ``[n_x, n_y, n_z]``: the SDF where ``todo`` is set, NaN elsewhere."""
    flat_todo = todo.reshape(-1)
    vol = np.full(flat_todo.shape, np.nan, np.float32)
    block = max(chunk, _INDEX_BLOCK)
    with torch.no_grad():
        for start in range(0, len(flat_todo), block):
            idx = start + np.flatnonzero(flat_todo[start : start + block])
            for s in range(0, len(idx), chunk):
                part = idx[s : s + chunk]
                p = torch.from_numpy(_grid_points(part, origin, n, voxel)).to(device)
                d = sdf_fn(p).detach().reshape(-1)
                if d.shape[0] != len(part):
                    raise ValueError(f"sdf_fn: expected {len(part)} values for {len(part)} points, got {d.shape[0]}")
                vol[part] = d.float().cpu().numpy()
    return vol.reshape(n)


def _marching_cubes(vol: np.ndarray, valid_cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (grid index units, float64 ``[V, 3]``) and faces ``[F, 3]`` at level 0 in the valid cells.

    ``vol``: finite float32 ``[n_x, n_y, n_z]``; ``valid_cells``: bool ``[n - 1]``, a face is kept when the
    cell holding its centroid is valid.
    """
    from skimage.measure import marching_cubes

    if not (vol.min() < 0 < vol.max()):
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    try:
        verts, faces, _normals, _values = marching_cubes(vol, level=0.0, allow_degenerate=False)
    except RuntimeError:  # "No surface found": e.g. only exact zeros straddle no cell
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    verts = verts.astype(np.float64)
    cell = np.floor(verts[faces].mean(axis=1)).astype(np.int64)
    cell = np.clip(cell, 0, np.asarray(valid_cells.shape) - 1)
    keep = valid_cells[cell[:, 0], cell[:, 1], cell[:, 2]]
    return verts, faces[keep]


def _compact(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop vertices no face uses and reindex the faces (vertex order kept)."""
    used = np.zeros(len(vertices), bool)
    used[faces.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    return vertices[used], remap[faces]


def extract_mesh(
    sdf_fn: PointFn,
    bounds: Any,
    voxel_size: float,
    *,
    color_fn: PointFn | None = None,
    label_fn: PointFn | None = None,
    views: Sequence | None = None,
    max_view_depth: float | None = None,
    chunk: int = 65536,
    device: str | torch.device = "cpu",
) -> Mesh:
    """The zero level set of ``sdf_fn`` over ``bounds`` as a triangle mesh (grid, masking, culling: module doc).

    Args:
        sdf_fn: float32 world points ``[N, 3]`` (on ``device``) -> signed distance ``[N]``, positive in free
            space, any positive scale.
        bounds: ``[2, 3]`` min and max corners (metres).
        voxel_size: grid spacing in metres.
        color_fn: points ``[N, 3]`` -> RGB ``[N, 3]`` in ``[0, 1]`` (clipped; NaN -> 0), stored as uint8.
        label_fn: points ``[N, 3]`` -> class ids ``[N]`` (integer; ``-1`` unknown), stored as int32.
        views: ``(K [3, 3], c2w [4, 4] OpenCV camera-to-world, (H, W))`` each; None keeps every face. An
            empty list sees nothing and gives an empty mesh.
        max_view_depth: with views, the farthest z-depth (m) a view sees; None: unlimited.
        chunk: points per call of each callable (bounds memory; results do not depend on it).
        device: where the points passed to the callables live.

    Returns:
        A :class:`Mesh`; empty (no vertices, no faces) when no surface crosses the observed volume.
    """
    if not (isinstance(chunk, (int, np.integer)) and chunk > 0):
        raise ValueError(f"chunk: expected a positive integer, got {chunk!r}")
    chunk = int(chunk)
    origin, n = grid_shape(bounds, voxel_size)
    parsed = _parse_views(views, max_view_depth)
    if views is None:
        cand = np.ones(tuple(k - 1 for k in n), bool)
    else:
        cand = _candidate_cells(origin, n, float(voxel_size), parsed, max_view_depth)
    vol = _sample_sdf(sdf_fn, _cells_to_corners(cand), origin, n, float(voxel_size), chunk, device)
    finite = np.isfinite(vol)
    valid = cand & _corners_to_cells(finite)
    del cand
    vol[~finite] = 1.0  # a free-space stand-in; the cells it touches are not valid and lose their faces
    del finite
    verts, faces = _marching_cubes(vol, valid)
    del vol, valid
    # Cast before culling so that the rule holds for the vertices as stored (a vertex on an image border
    # can fall either side of it in float64 and float32).
    verts = (origin + float(voxel_size) * verts).astype(np.float32)
    if views is not None and len(faces):
        faces = faces[_visible(verts, parsed, max_view_depth)[faces].all(axis=1)]
    if not len(faces):
        return _empty_mesh(color_fn is not None, label_fn is not None)
    verts, faces = _compact(verts, faces)
    mesh = Mesh(verts, faces.astype(np.int32))
    if color_fn is not None:
        rgb = _eval_chunks(color_fn, mesh.vertices, chunk, device, "color_fn", 3)
        rgb = np.nan_to_num(rgb.astype(np.float64), nan=0.0)
        mesh.colors = np.rint(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)
    if label_fn is not None:
        mesh.labels = _eval_chunks(label_fn, mesh.vertices, chunk, device, "label_fn", 1)[:, 0].astype(np.int32)
    return mesh


_GOLDEN = 0.6180339887498949


def label_colors(labels: Any) -> np.ndarray:
    """uint8 ``[V, 3]`` RGB for class ids ``[V]``: a fixed palette, the same in every run and on every machine.

    Label ``l >= 0`` gets HSV hue ``frac(0.1 + 0.6180339887 * l)`` (the golden-ratio sequence, so nearby ids
    get far-apart hues), saturation 0.75, value 0.95 for even ``l`` and 0.7 for odd; negative labels
    (``-1`` unknown) are grey ``(128, 128, 128)``.
    """
    lab = np.asarray(labels)
    if lab.ndim != 1 or not (np.issubdtype(lab.dtype, np.integer) or lab.size == 0):
        raise ValueError(f"labels: expected integer class ids [V], got {lab.dtype} {list(lab.shape)}")
    lab = lab.astype(np.int64)
    hue = np.mod(0.1 + _GOLDEN * np.maximum(lab, 0), 1.0)
    sat = 0.75
    val = np.where(lab % 2 == 0, 0.95, 0.7)
    sector = np.floor(hue * 6.0).astype(np.int64) % 6
    f = hue * 6.0 - np.floor(hue * 6.0)
    p, q, t = val * (1 - sat), val * (1 - sat * f), val * (1 - sat * (1 - f))
    choices = [(val, t, p), (q, val, p), (p, val, t), (p, q, val), (t, p, val), (val, p, q)]
    rgb = np.zeros((len(lab), 3))
    for s, (r, g, b) in enumerate(choices):
        m = sector == s
        rgb[m] = np.stack((r, g, b), axis=1)[m]
    out = np.rint(rgb * 255.0).astype(np.uint8)
    out[lab < 0] = 128
    return out


def _ply_bytes(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None) -> bytes:
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vert = np.empty(len(vertices), dtype=fields)
    vert["x"], vert["y"], vert["z"] = vertices[:, 0], vertices[:, 1], vertices[:, 2]
    if colors is not None:
        vert["red"], vert["green"], vert["blue"] = colors[:, 0], colors[:, 1], colors[:, 2]
    face = np.empty(len(faces), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    face["n"] = 3
    face["idx"] = faces
    header = ["ply", "format binary_little_endian 1.0", "comment slc2 mesh", f"element vertex {len(vertices)}"]
    header += [f"property float {c}" for c in "xyz"]
    if colors is not None:
        header += [f"property uchar {c}" for c in ("red", "green", "blue")]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    return ("\n".join(header) + "\n").encode("ascii") + vert.tobytes() + face.tobytes()


def write_ply(path: str | os.PathLike, mesh: Mesh, colors: np.ndarray | None = None) -> None:
    """Write ``mesh`` as a binary little-endian PLY, atomically (a temp file in the folder, then renamed).

    Vertex colours are ``colors`` (uint8 ``[V, 3]``, e.g. ``label_colors(mesh.labels)`` for
    ``mesh_semantic.ply``) or else ``mesh.colors``; without either the file has positions only. Faces are
    ``uchar`` counts with ``int`` indices. A missing folder raises FileNotFoundError naming it, a malformed
    mesh ValueError; either way nothing is left behind.
    """
    path = Path(path)
    directory = path.parent if str(path.parent) else Path(".")
    if not directory.is_dir():
        raise FileNotFoundError(f"write_ply: folder {directory} does not exist (writing {path.name})")
    verts = np.asarray(mesh.vertices)
    faces = np.asarray(mesh.faces)
    if verts.ndim != 2 or verts.shape[1] != 3:
        raise ValueError(f"write_ply: vertices must be [V, 3], got {list(verts.shape)}")
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"write_ply: faces must be integer [F, 3], got {faces.dtype} {list(faces.shape)}")
    if len(faces) and (faces.min() < 0 or faces.max() >= len(verts)):
        raise ValueError(f"write_ply: face indices must lie in [0, {len(verts) - 1}]")
    rgb = colors if colors is not None else mesh.colors
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.shape != (len(verts), 3) or rgb.dtype != np.uint8:
            raise ValueError(f"write_ply: colours must be uint8 [{len(verts)}, 3], got {rgb.dtype} {list(rgb.shape)}")
    atomic_write(path, _ply_bytes(verts, faces, rgb))
