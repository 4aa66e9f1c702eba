"""Pinhole camera: intrinsics, pixel grids, back-projection and projection (numpy or torch).

Conventions (see :mod:`slc2.geometry`): OpenCV axes (x right, y down, z forward) and **pixel centres at
integer coordinates**: the centre of the pixel in column ``u``, row ``v`` is the continuous image point
``(u, v)`` (no ``+ 0.5``), as OpenCV calibration and the 7-Scenes / TUM / Replica intrinsics assume. Its
camera-frame ray is ``((u - cx) / fx, (v - cy) / fy, 1)``: ``z = 1``, so a depth reading ``d`` back-projects
to ``d * dir`` and the ray parameter ``t`` of :func:`slc2.ops.raysample.pixel_rays` is z-depth. Every function
here and in ``slc2.ops.raysample`` uses this one convention, so back-projected depth and cast rays agree.

Functions take numpy arrays or torch tensors and return the same kind (torch keeps dtype, device and
autograd).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = [
    "intrinsics_matrix",
    "intrinsics_params",
    "pixel_grid",
    "flat_to_pixels",
    "pixels_to_flat",
    "camera_directions",
    "backproject_depth",
    "project_points",
    "transform_points",
    "valid_depth_mask",
]


def _is_torch(x: Any) -> bool:
    return type(x).__module__.startswith("torch")


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """The ``[3, 3]`` pinhole matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` (float64)."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def intrinsics_params(K: Any, name: str = "K") -> tuple[float, float, float, float]:
    """``(fx, fy, cx, cy)`` from a ``[3, 3]`` matrix (numpy, torch, nested lists) or a 4-sequence.

    Raises ``ValueError`` naming ``name`` for a wrong shape, non-finite entries, non-positive focal lengths,
    skew, or a last row other than ``[0, 0, 1]`` (the kernels model none of these).
    """
    if _is_torch(K):
        K = K.detach().cpu().double().numpy()
    try:
        a = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a [3, 3] intrinsics matrix or (fx, fy, cx, cy), got {K!r}") from exc
    if a.shape == (4,):
        fx, fy, cx, cy = (float(v) for v in a)
    elif a.shape == (3, 3):
        if a[0, 1] != 0.0 or a[1, 0] != 0.0 or not np.array_equal(a[2], [0.0, 0.0, 1.0]):
            raise ValueError(f"{name}: expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew), got {a.tolist()}")
        fx, fy, cx, cy = float(a[0, 0]), float(a[1, 1]), float(a[0, 2]), float(a[1, 2])
    else:
        raise ValueError(f"{name}: expected shape [3, 3] or [4] (fx, fy, cx, cy), got {list(a.shape)}")
    if not all(math.isfinite(v) for v in (fx, fy, cx, cy)):
        raise ValueError(f"{name}: intrinsics must be finite, got fx={fx}, fy={fy}, cx={cx}, cy={cy}")
    if fx <= 0.0 or fy <= 0.0:
        raise ValueError(f"{name}: focal lengths must be positive, got fx={fx}, fy={fy}")
    return fx, fy, cx, cy


def pixel_grid(height: int, width: int, like: Any = None) -> Any:
    """Pixel-centre coordinates ``[H, W, 2]`` as ``(u, v)``: ``grid[v, u] == (u, v)``.

    Args:
        height, width: image size.
        like: an array/tensor whose kind, dtype and device the result takes (default: numpy float64).
    """
    if height <= 0 or width <= 0:
        raise ValueError(f"pixel_grid: height and width must be positive, got {height} x {width}")
    if _is_torch(like):
        import torch

        dtype = like.dtype if like.is_floating_point() else torch.float32
        v, u = torch.meshgrid(
            torch.arange(height, dtype=dtype, device=like.device),
            torch.arange(width, dtype=dtype, device=like.device),
            indexing="ij",
        )
        return torch.stack((u, v), dim=-1)
    dtype = like.dtype if isinstance(like, np.ndarray) and np.issubdtype(like.dtype, np.floating) else np.float64
    v, u = np.meshgrid(np.arange(height, dtype=dtype), np.arange(width, dtype=dtype), indexing="ij")
    return np.stack((u, v), axis=-1)


def flat_to_pixels(indices: Any, width: int) -> Any:
    """Row-major flat pixel indices ``[N]`` (``v * width + u``) to integer ``(u, v)`` pairs ``[N, 2]``."""
    if width <= 0:
        raise ValueError(f"flat_to_pixels: width must be positive, got {width}")
    if _is_torch(indices):
        import torch

        return torch.stack((indices % width, torch.div(indices, width, rounding_mode="floor")), dim=-1)
    indices = np.asarray(indices)
    return np.stack((indices % width, indices // width), axis=-1)


def pixels_to_flat(pixels: Any, width: int) -> Any:
    """Integer ``(u, v)`` pairs ``[..., 2]`` to row-major flat indices ``[...]``; inverse of flat_to_pixels."""
    return pixels[..., 1] * width + pixels[..., 0]


def camera_directions(pixels: Any, K: Any) -> Any:
    """Camera-frame ray directions ``[..., 3]`` with ``z = 1`` of pixel coordinates ``[..., 2]`` (u, v)."""
    fx, fy, cx, cy = intrinsics_params(K)
    x = (pixels[..., 0] - cx) / fx
    y = (pixels[..., 1] - cy) / fy
    if _is_torch(pixels):
        import torch

        return torch.stack((x, y, torch.ones_like(x)), dim=-1)
    return np.stack((x, y, np.ones_like(x)), axis=-1)


def backproject_depth(depth: Any, K: Any) -> Any:
    """Camera-frame points ``[H, W, 3]`` of a z-depth map ``[H, W]`` (metres): ``depth[v, u] * dir(u, v)``.

    Holes are not removed: depth 0 gives the camera centre and NaN stays NaN; mask with
    :func:`valid_depth_mask` (a dense ``[H, W, 3]`` keeps pixel indexing intact).
    """
    if depth.ndim != 2:
        raise ValueError(f"depth: expected shape [H, W], got {list(depth.shape)}")
    if _is_torch(depth) and not depth.is_floating_point():
        raise ValueError(f"depth: expected a floating-point map in metres, got {depth.dtype}")
    if not _is_torch(depth):
        depth = np.asarray(depth)
        if not np.issubdtype(depth.dtype, np.floating):
            raise ValueError(f"depth: expected a floating-point map in metres, got {depth.dtype}")
    dirs = camera_directions(pixel_grid(depth.shape[0], depth.shape[1], like=depth), K)
    return dirs * depth[..., None]


def project_points(points: Any, K: Any) -> tuple[Any, Any]:
    """Project camera-frame points ``[..., 3]`` to pixel coordinates ``[..., 2]`` (u, v) and z-depth ``[...]``.

    Points with ``z <= 0`` lie behind the camera and get meaningless (possibly infinite) ``uv``: mask them
    with ``z > 0``. Inverse of :func:`backproject_depth` for points in front of the camera.
    """
    fx, fy, cx, cy = intrinsics_params(K)
    if _is_torch(points):
        import torch

        z = points[..., 2]
        return torch.stack((points[..., 0] / z * fx + cx, points[..., 1] / z * fy + cy), dim=-1), z
    points = np.asarray(points)
    z = points[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):  # z <= 0 is documented as the caller's to mask
        return np.stack((points[..., 0] / z * fx + cx, points[..., 1] / z * fy + cy), axis=-1), z


def transform_points(points: Any, pose: Any) -> Any:
    """Apply a 4x4 (or 3x4) rigid transform to points ``[..., 3]``: ``R @ p + t`` (e.g. c2w: camera -> world)."""
    R, t = pose[:3, :3], pose[:3, 3]
    if _is_torch(points) or _is_torch(pose):
        return points @ R.T + t
    # numpy's matmul reaches BLAS only with contiguous operands: ``R.T`` of a slice of the 4x4 is strided and
    # takes a generic loop about 10x slower for ~1e5 points, so hand it a contiguous copy of the 3x3.
    R = np.asarray(R)
    return np.asarray(points) @ np.ascontiguousarray(R.T) + np.asarray(t)


def valid_depth_mask(depth: Any, far: float = math.inf) -> Any:
    """Readings that carry a surface: finite, ``> 0`` and ``<= far`` (the rule of depth_guided_samples)."""
    if _is_torch(depth):
        import torch

        return torch.isfinite(depth) & (depth > 0) & (depth <= far)
    depth = np.asarray(depth)
    return np.isfinite(depth) & (depth > 0) & (depth <= far)
