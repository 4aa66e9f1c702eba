"""Mesh reconstruction metrics: accuracy, completion and completion ratio, as NICE-SLAM and Co-SLAM report them.

Each mesh is sampled uniformly on its surface (``n_samples`` points, the two meshes from independent seeds);
accuracy is the mean distance from reconstruction samples to the ground-truth *surface*, completion the mean
distance from ground-truth samples to the reconstruction's surface, and completion ratio the percentage of
ground-truth samples closer than ``threshold`` (5 cm) to the reconstruction (Zhu et al., "NICE-SLAM", CVPR
2022; Wang et al., "Co-SLAM", CVPR 2023). Distances are reported in centimetres.

Why point-to-triangle and not nearest sample: NICE-SLAM's script measures to the nearest *sample* of the other
mesh, whose spacing sets a floor under the metric (200k samples on the 260 m^2 default synthetic scene are
3.6 cm apart: a perfect but re-triangulated mesh scored 1.59 cm, worse than a copy shifted by 1 cm). The exact
distance to the other mesh's triangles (Open3D's ``RaycastingScene.compute_distance``) has no such floor: a
mesh against itself, or a re-triangulation of it, scores ~0 (float32 rounding, < 0.001 cm on a 20 m scene
measured about its centre), so ``n_samples`` only sets the variance of the means, not their bias.

Optional culling keeps only what the dataset's cameras saw, as Co-SLAM's evaluation does before measuring
(following Wang et al.'s neural_slam_eval): a surface point survives when it projects inside the image of at
least one camera, in front of it, and (with ``occlusion``) is not behind the ground-truth surface seen from
that camera (depth of the GT mesh rendered by ray casting, plus ``occlusion_eps``). The culling is applied
to the sampled points rather than to whole faces, which equals culling an infinitely subdivided mesh (their
script subdivides to 1.5 cm edges for the same reason); points are resampled until ``n_samples`` survive
(in a few bounded rounds; a mesh the cameras barely see can end with fewer, reported as ``samples``).
Completion then measures to the seen part of the reconstruction's surface (:func:`seen_surface`).

Surface sampling is done here in numpy (area-weighted triangle choice, uniform barycentric coordinates,
``numpy.random.default_rng``) instead of Open3D's sampler, which draws from a process-global seed.
Open3D reads the meshes (its warnings silenced and kept off stdout), casts the occlusion rays and measures
point-to-triangle distances.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..geometry.camera import camera_directions, pixel_grid


@dataclass
class MeshData:
    """A triangle mesh: ``vertices float64 [V, 3]``, ``triangles int64 [T, 3]``, and its file."""

    vertices: np.ndarray
    triangles: np.ndarray
    source: str = "<memory>"


def load_mesh(path: str | os.PathLike) -> MeshData:
    """Read a triangle mesh with Open3D (ply, obj, stl, off, gltf); an empty or unreadable file raises."""
    import open3d as o3d

    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{path}: is a folder, expected a mesh file")
    if not path.is_file():
        raise FileNotFoundError(f"mesh file not found: {path}")
    # Open3D and RPly print warnings (with ANSI colours) on stdout, which --json consumers read, and on stderr:
    # silence them; a bad file is reported below in one line.
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error), native_output_silenced():
        mesh = o3d.io.read_triangle_mesh(str(path))
    v = np.asarray(mesh.vertices, dtype=np.float64)
    t = np.asarray(mesh.triangles, dtype=np.int64)
    if len(v) == 0 or len(t) == 0:
        raise ValueError(f"{path}: not a readable triangle mesh (Open3D found {len(v)} vertices, {len(t)} triangles)")
    if not np.isfinite(v).all():
        raise ValueError(f"{path}: mesh has non-finite vertex coordinates")
    if t.min() < 0 or t.max() >= len(v):
        raise ValueError(f"{path}: triangle indices out of range")
    return MeshData(v, t, str(path))


@contextlib.contextmanager
def native_output_silenced():
    """Point file descriptors 1 and 2 at /dev/null for the block: native libraries (RPly) print there
    directly, past ``sys.stdout``, and the error that follows already says what is wrong in one line."""
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        saved = [os.dup(1), os.dup(2)]
    except OSError:  # no such descriptors: nothing to protect
        yield
        return
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        os.dup2(null, 2)
        yield
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, null):
            os.close(fd)


def sample_surface(mesh: MeshData, n: int, rng: np.random.Generator) -> np.ndarray:
    """``float64 [n, 3]`` points uniform over the surface area of ``mesh``."""
    a, b, c = (mesh.vertices[mesh.triangles[:, k]] for k in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    total = area.sum()
    if not total > 0:
        raise ValueError(f"{mesh.source}: mesh has zero surface area")
    tri = rng.choice(len(area), size=n, p=area / total)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    # (1 - sqrt r1, sqrt r1 (1 - r2), sqrt r1 r2) is uniform on a triangle (Osada et al., 2002).
    w0, w1, w2 = 1 - s, s * (1 - r2), s * r2
    return w0[:, None] * a[tri] + w1[:, None] * b[tri] + w2[:, None] * c[tri]


class SurfaceDistance:
    """Exact distance from points to a triangle mesh (Open3D ray-casting scene, float32).

    Coordinates are taken about the mesh's centre first, so float32 keeps ~1e-6 m resolution on scenes tens
    of metres from the origin."""

    def __init__(self, mesh: MeshData, triangles: np.ndarray | None = None):
        import open3d as o3d

        self._o3d = o3d
        tris = mesh.triangles if triangles is None else mesh.triangles[triangles]
        if not len(tris):
            raise ValueError(f"{mesh.source}: no triangles to measure against")
        self.centre = mesh.vertices.mean(axis=0)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor((mesh.vertices - self.centre).astype(np.float32)),
                                 o3d.core.Tensor(tris.astype(np.uint32)))

    def __call__(self, pts: np.ndarray) -> np.ndarray:
        """``float64 [N]`` metres from each of ``pts [N, 3]`` to the nearest point of the surface."""
        q = self._o3d.core.Tensor((np.asarray(pts, np.float64) - self.centre).astype(np.float32))
        return self.scene.compute_distance(q).numpy().astype(np.float64)


@dataclass
class CullConfig:
    """Culling to the dataset's view.

    Attributes:
        cameras: objects with ``K [3, 3]``, ``c2w [4, 4]`` and ``size (H, W)`` (see
            :func:`slc2.eval.datasets.dataset_cameras`).
        occlusion: also drop points hidden behind the ground-truth surface.
        occlusion_eps: m, tolerance of the occlusion test (a point up to this far behind the GT surface
            still counts as seen).
        render_scale: resolution factor of the GT depth rendered for the occlusion test.
        cull_gt: cull the ground-truth samples the same way, so unseen GT is not counted as incomplete.
        edge_m: completion measures to the seen part of the reconstruction: its triangles are split until no
            edge is longer than this, and those whose centre is seen are kept (Co-SLAM's script subdivides to
            1.5 cm for the same reason); the seen boundary is then exact to this length.
    """

    cameras: Sequence
    occlusion: bool = True
    occlusion_eps: float = 0.03
    render_scale: float = 0.25
    cull_gt: bool = True
    edge_m: float = 0.05


class _Visibility:
    """Visibility of points in a set of cameras, with GT depth maps rendered once per camera."""

    def __init__(self, cfg: CullConfig, gt: MeshData | None):
        if not len(cfg.cameras):
            raise ValueError("culling needs at least one camera")
        if not 0 < cfg.render_scale <= 1:
            raise ValueError(f"render_scale must be in (0, 1], got {cfg.render_scale}")
        self.cfg = cfg
        self.cams = []
        scene = None
        if cfg.occlusion:
            import open3d as o3d

            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(
                o3d.core.Tensor(gt.vertices.astype(np.float32)), o3d.core.Tensor(gt.triangles.astype(np.uint32))
            )
        for cam in cfg.cameras:
            K = np.asarray(cam.K, np.float64)
            c2w = np.asarray(cam.c2w, np.float64)
            h, w = (int(x) for x in cam.size)
            depth = None
            if scene is not None:
                depth, K_r = self._render(scene, K, c2w, h, w)
            else:
                K_r = K
            self.cams.append((K, c2w, h, w, depth, K_r))

    def _render(self, scene, K, c2w, h, w):
        import open3d as o3d

        s = self.cfg.render_scale
        hr, wr = max(1, int(round(h * s))), max(1, int(round(w * s)))
        K_r = K.copy()
        K_r[0, 0] *= wr / w
        K_r[1, 1] *= hr / h
        K_r[0, 2] = (K[0, 2] + 0.5) * wr / w - 0.5
        K_r[1, 2] = (K[1, 2] + 0.5) * hr / h - 0.5
        # Camera-frame directions with z = 1, so the hit distance along them is z-depth.
        d = camera_directions(pixel_grid(hr, wr), K_r).reshape(-1, 3)
        dw = d @ c2w[:3, :3].T
        rays = np.concatenate([np.broadcast_to(c2w[:3, 3], dw.shape), dw], 1).astype(np.float32)
        hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(hr, wr)
        return hit.astype(np.float64), K_r  # inf where the ray misses the GT mesh

    def seen(self, pts: np.ndarray) -> np.ndarray:
        """``bool [N]``: seen by at least one camera."""
        keep = np.zeros(len(pts), bool)
        for K, c2w, h, w, depth, K_r in self.cams:
            todo = np.flatnonzero(~keep)
            if not len(todo):
                break
            rt = c2w[:3, :3]
            cam = (pts[todo] - c2w[:3, 3]) @ rt
            z = cam[:, 2]
            zs = np.where(z > 1e-6, z, 1.0)
            u = K[0, 0] * cam[:, 0] / zs + K[0, 2]
            v = K[1, 1] * cam[:, 1] / zs + K[1, 2]
            ok = (z > 1e-6) & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
            if depth is not None:
                ur = np.rint(K_r[0, 0] * cam[:, 0] / zs + K_r[0, 2]).astype(np.int64)
                vr = np.rint(K_r[1, 1] * cam[:, 1] / zs + K_r[1, 2]).astype(np.int64)
                hr, wr = depth.shape
                ur, vr = np.clip(ur, 0, wr - 1), np.clip(vr, 0, hr - 1)
                ok &= z <= depth[vr, ur] + self.cfg.occlusion_eps
            keep[todo[ok]] = True
        return keep


_MAX_DRAW_FACTOR = 10  # largest resampling draw, in multiples of the samples wanted


_MAX_TRIANGLES = 8_000_000  # subdivision stops here (about 1 GB of float64 corners)


def subdivide(mesh: MeshData, edge_m: float) -> MeshData:
    """The same surface with every triangle split at its edge midpoints until no edge exceeds ``edge_m`` (or
    the mesh reaches ``_MAX_TRIANGLES``). Vertices are not shared between the new triangles (distance queries
    do not need a connected mesh)."""
    corners = mesh.vertices[mesh.triangles]  # [T, 3, 3]
    while len(corners) < _MAX_TRIANGLES:
        longest = np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2).max(axis=1)
        big = longest > edge_m
        if not big.any() or len(corners) + 3 * int(big.sum()) > _MAX_TRIANGLES:
            break
        a, b, c = corners[big, 0], corners[big, 1], corners[big, 2]
        ab, bc, ca = (a + b) / 2, (b + c) / 2, (c + a) / 2
        split = np.stack([np.stack(t, 1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))], 1)
        corners = np.concatenate([corners[~big], split.reshape(-1, 3, 3)])
    return MeshData(corners.reshape(-1, 3), np.arange(3 * len(corners)).reshape(-1, 3), mesh.source)


def seen_surface(mesh: MeshData, vis: _Visibility) -> MeshData:
    """The part of ``mesh`` the cameras see: triangles (after :func:`subdivide`) whose centre is seen."""
    fine = subdivide(mesh, vis.cfg.edge_m)
    keep = vis.seen(fine.vertices[fine.triangles].mean(axis=1))
    if not keep.any():
        raise ValueError(f"{mesh.source}: no part of the mesh is seen by the dataset's cameras")
    return MeshData(fine.vertices, fine.triangles[keep], mesh.source)


def _sample_seen(mesh: MeshData, n: int, rng: np.random.Generator, vis: _Visibility | None,
                 progress: Callable[[str], None] | None) -> np.ndarray:
    pts = sample_surface(mesh, n, rng)
    if vis is None:
        return pts
    kept = pts[vis.seen(pts)]
    drawn = len(pts)
    # Draw more until n seen points exist; the surface seen is a fixed fraction, so this converges fast.
    # Each draw is capped at max_draw_factor * n: a mesh barely seen (say, one in the wrong frame) would
    # otherwise ask for n / 1e-3 points (220 M for 200k samples, tens of GB) before failing.
    for _ in range(6):
        if len(kept) >= n:
            break
        frac = max(len(kept) / drawn, 1e-3)
        m = min(int(math.ceil((n - len(kept)) / frac * 1.1)) + 16, _MAX_DRAW_FACTOR * n)
        extra = sample_surface(mesh, m, rng)
        drawn += m
        kept = np.concatenate([kept, extra[vis.seen(extra)]])
    if len(kept) == 0:
        raise ValueError(f"{mesh.source}: no part of the mesh is seen by the dataset's cameras")
    if progress:
        progress(f"  {mesh.source}: {min(len(kept), n)} seen samples")
    return kept[:n]


@dataclass
class MeshResult:
    """Accuracy and completion in cm, completion ratio in percent, from ``samples`` points per mesh
    (``n_samples``, unless culling left fewer seen points after its resampling rounds: then the smaller
    of the two meshes' counts)."""

    accuracy_cm: float
    completion_cm: float
    completion_ratio_pct: float
    samples: int
    culled: bool
    rec_to_gt_m: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    gt_to_rec_m: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))

    def to_json(self) -> dict:
        return {
            "accuracy_cm": self.accuracy_cm,
            "completion_cm": self.completion_cm,
            "completion_ratio_pct": self.completion_ratio_pct,
            "samples": self.samples,
            "culled": self.culled,
        }


def sampling_rngs(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    """Independent generators for the reconstruction's and the ground truth's samples. With one shared seed a
    mesh against itself drew identical points and scored exactly 0, hiding the sampling floor."""
    a, b = np.random.SeedSequence(seed).spawn(2)
    return np.random.default_rng(a), np.random.default_rng(b)


def evaluate_mesh(
    rec: str | os.PathLike | MeshData,
    gt: str | os.PathLike | MeshData,
    n_samples: int = 200_000,
    seed: int = 0,
    threshold: float = 0.05,
    cull: CullConfig | None = None,
    progress: Callable[[str], None] | None = None,
) -> MeshResult:
    """Accuracy, completion and completion ratio of ``rec`` against ``gt``.

    Args:
        rec, gt: mesh files or :class:`MeshData`.
        n_samples: surface samples per mesh.
        seed: the two meshes are sampled from independent streams spawned from ``seed``
            (:func:`sampling_rngs`), so a mesh against itself measures the metric's floor (~0 here).
        threshold: m, completion-ratio distance.
        cull: keep only what the dataset's cameras saw (see :class:`CullConfig`), or None.
        progress: called with progress lines.
    """
    if n_samples < 1:
        raise ValueError(f"n_samples must be >= 1, got {n_samples}")
    if not threshold > 0:
        raise ValueError(f"threshold must be > 0, got {threshold}")
    rec_m = rec if isinstance(rec, MeshData) else load_mesh(rec)
    gt_m = gt if isinstance(gt, MeshData) else load_mesh(gt)
    vis = None
    if cull is not None:
        if progress:
            progress(f"culling to {len(cull.cameras)} cameras (occlusion: {cull.occlusion}) ...")
        vis = _Visibility(cull, gt_m)
    rng_rec, rng_gt = sampling_rngs(seed)
    p_rec = _sample_seen(rec_m, n_samples, rng_rec, vis, progress)
    p_gt = _sample_seen(gt_m, n_samples, rng_gt, vis if (cull and cull.cull_gt) else None, progress)
    d_acc = SurfaceDistance(gt_m)(p_rec)
    # culled: completion measures to the part of the reconstruction that was seen
    d_comp = SurfaceDistance(rec_m if vis is None else seen_surface(rec_m, vis))(p_gt)
    return MeshResult(
        accuracy_cm=float(d_acc.mean() * 100.0),
        completion_cm=float(d_comp.mean() * 100.0),
        completion_ratio_pct=float((d_comp < threshold).mean() * 100.0),
        samples=int(min(len(p_rec), len(p_gt))),
        culled=cull is not None,
        rec_to_gt_m=d_acc,
        gt_to_rec_m=d_comp,
    )
