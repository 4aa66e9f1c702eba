"""Depth overlap of two RGB-D frames: how much of one frame's surface the other frame sees.

The definition is the one of the SLC2-SLAM loop-detection protocol (Ming et al., RA-L 2025): the directed
overlap ``a -> b`` is the fraction of ``a``'s valid back-projected depth points that project inside ``b``'s
image with a z-depth agreeing with ``b``'s measured depth there within ``depth_tol``; the overlap of the pair
is the minimum of both directions, so a close-up that sees a small part of a wide view scores low.

numpy throughout, built on :mod:`slc2.geometry.camera` (pixel centres at integer coordinates, nearest-pixel
lookup of the target depth).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import backproject_depth, intrinsics_params, project_points, transform_points, valid_depth_mask
from .se3 import invert_pose


@dataclass
class DepthView:
    """A depth map ready for overlap tests.

    Attributes:
        depth: ``float32 [H, W]`` metres, 0 invalid.
        K: ``float64 [3, 3]`` intrinsics.
        c2w: ``float64 [4, 4]`` camera-to-world pose.
        points: ``float64 [M, 3]`` world points of the valid pixels on the sampling grid.
    """

    depth: np.ndarray
    K: np.ndarray
    c2w: np.ndarray
    points: np.ndarray


def make_view(depth: np.ndarray, K: np.ndarray, c2w: np.ndarray, step: int = 1) -> DepthView:
    """Back-project the valid pixels of ``depth`` (every ``step``-th row and column) to world points.

    Args:
        depth: ``[H, W]`` metres; values <= 0 or non-finite are invalid.
        K: ``[3, 3]`` pinhole intrinsics (pixel centres at integer coordinates, as OpenCV).
        c2w: ``[4, 4]`` camera-to-world pose; must be finite.
        step: pixel subsampling of the source points (the target depth map is always used in full).
    """
    depth = np.asarray(depth, np.float32)
    K = np.asarray(K, np.float64)
    c2w = np.asarray(c2w, np.float64)
    if depth.ndim != 2:
        raise ValueError(f"make_view: depth must be [H, W], got shape {depth.shape}")
    if K.shape != (3, 3) or c2w.shape != (4, 4):
        raise ValueError(f"make_view: K must be [3, 3] and c2w [4, 4], got {K.shape} and {c2w.shape}")
    if not np.isfinite(c2w).all():
        raise ValueError("make_view: pose is not finite")
    if step < 1:
        raise ValueError(f"make_view: step must be >= 1, got {step}")
    intrinsics_params(K, "make_view: K")
    ok = valid_depth_mask(depth)
    clean = np.where(ok, depth, 0).astype(np.float32)
    # Back-project at full resolution, then subsample, so pixel coordinates stay those of the full image.
    cam = backproject_depth(clean.astype(np.float64), K)[::step, ::step]
    world = transform_points(cam[ok[::step, ::step]], c2w)
    return DepthView(depth=clean, K=K, c2w=c2w, points=world)


def directed_overlap(a: DepthView, b: DepthView, depth_tol: float = 0.05) -> float:
    """Fraction of ``a.points`` that land inside ``b``'s image with ``|z - depth_b| < depth_tol``.

    Returns 0 when ``a`` has no valid points.
    """
    n = len(a.points)
    if n == 0:
        return 0.0
    cam = transform_points(a.points, invert_pose(b.c2w))
    front = cam[:, 2] > 1e-6
    uv, z = project_points(cam[front], b.K)
    u = np.rint(uv[:, 0]).astype(np.int64)
    v = np.rint(uv[:, 1]).astype(np.int64)
    h, w = b.depth.shape
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    d = b.depth[v[inside], u[inside]]
    agree = (d > 0) & (np.abs(d - z[inside]) < depth_tol)
    return float(agree.sum()) / n


def frame_overlap(a: DepthView, b: DepthView, depth_tol: float = 0.05) -> float:
    """Symmetric overlap: ``min(directed_overlap(a, b), directed_overlap(b, a))``."""
    return min(directed_overlap(a, b, depth_tol), directed_overlap(b, a, depth_tol))
