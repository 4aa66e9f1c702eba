"""Mesh reconstruction metrics: accuracy, completion and completion ratio, as NICE-SLAM and Co-SLAM report them.

Both meshes are sampled uniformly on their surface (``n_samples`` points each, seeded); accuracy is the mean
distance from reconstruction samples to their nearest ground-truth sample, completion the mean distance from
ground-truth samples to their nearest reconstruction sample, and completion ratio the percentage of
ground-truth samples closer than ``threshold`` (5 cm) to the reconstruction (Zhu et al., "NICE-SLAM", CVPR
2022; Wang et al., "Co-SLAM", CVPR 2023). Distances are reported in centimetres.

Optional culling keeps only what the dataset's cameras saw, as Co-SLAM's evaluation does before measuring
(following Wang et al.'s neural_slam_eval): a surface point survives when it projects inside the image of at
least one camera, in front of it, and (with ``occlusion``) is not behind the ground-truth surface seen from
that camera (depth of the GT mesh rendered by ray casting, plus ``occlusion_eps``). The culling is applied
to the sampled points rather than to whole faces, which equals culling an infinitely subdivided mesh (their
script subdivides to 1.5 cm edges for the same reason); points are resampled until ``n_samples`` survive
(in a few bounded rounds; a mesh the cameras barely see can end with fewer, reported as ``samples``).

Surface sampling is done here in numpy (area-weighted triangle choice, uniform barycentric coordinates,
``numpy.random.default_rng(seed)``) instead of Open3D's sampler, which draws from a process-global seed.
Open3D reads the meshes and casts the occlusion rays.
"""

from __future__ import annotations

import math
import os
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
    if not path.is_file():
        raise FileNotFoundError(f"mesh file not found: {path}")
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
    """

    cameras: Sequence
    occlusion: bool = True
    occlusion_eps: float = 0.03
    render_scale: float = 0.25
    cull_gt: bool = True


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
        seed: each mesh is sampled from ``default_rng(seed)``, so a mesh against itself gives exactly 0.
        threshold: m, completion-ratio distance.
        cull: keep only what the dataset's cameras saw (see :class:`CullConfig`), or None.
        progress: called with progress lines.
    """
    from scipy.spatial import cKDTree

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
    p_rec = _sample_seen(rec_m, n_samples, np.random.default_rng(seed), vis, progress)
    p_gt = _sample_seen(gt_m, n_samples, np.random.default_rng(seed), vis if (cull and cull.cull_gt) else None,
                        progress)
    d_acc, _ = cKDTree(p_gt).query(p_rec)
    d_comp, _ = cKDTree(p_rec).query(p_gt)
    return MeshResult(
        accuracy_cm=float(d_acc.mean() * 100.0),
        completion_cm=float(d_comp.mean() * 100.0),
        completion_ratio_pct=float((d_comp < threshold).mean() * 100.0),
        samples=int(min(len(p_rec), len(p_gt))),
        culled=cull is not None,
        rec_to_gt_m=d_acc,
        gt_to_rec_m=d_comp,
    )
