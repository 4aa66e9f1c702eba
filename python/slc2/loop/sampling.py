"""Semantic-guided stratified sampling of a frame's pixels (SLC2-SLAM, Ming et al., RA-L 2025, Sec. III-C).

The same sampler serves database (place) and query frames: ``M`` pixels with valid depth, allocated to the
frame's semantic regions in proportion to their area with a minimum per region (small objects are what tells
two similar rooms apart), uniform inside a region, deterministic given a seed.

Label sources (``semantics_source``):

* ``rendered``: SemNet's argmax at the back-projected depth points under the estimated pose (the map's own
  semantics; the caller evaluates the field and passes the labels in).
* ``input``: the dataset's semantic masks.
* ``geometric``: :func:`geometric_labels`, a built-in segmentation for data without labels (7-Scenes).
* ``random``: one region, i.e. plain uniform sampling (the paper's ablation).
"""

from __future__ import annotations

import numpy as np

from ..geometry.camera import backproject_depth

__all__ = ["SOURCES", "allocate", "stratified_sample", "geometric_labels", "dominant_azimuth", "PALETTE"]

SOURCES = ("auto", "rendered", "input", "geometric", "random")

#: Fixed colour centres of the geometric segmentation's optional colour class (RGB in [0, 1]): a fixed palette
#: rather than per-frame k-means, so the same surface gets the same colour class in every frame.
PALETTE = np.array([[0.1, 0.1, 0.1], [0.9, 0.9, 0.9], [0.5, 0.5, 0.5], [0.6, 0.35, 0.2], [0.3, 0.5, 0.25],
                    [0.25, 0.35, 0.6]], np.float64)


def allocate(counts: np.ndarray, m: int, min_per_region: int) -> np.ndarray:
    """Samples per region: every region first gets ``min(count, min_per_region)`` (the minimum shrinks to
    ``m // R`` when ``R`` regions cannot all have it), the rest goes in proportion to area by largest
    remainder, never above a region's pixel count.

    Args:
        counts: ``int [R]`` valid pixels of each region.
        m: total samples wanted (fewer come back when the frame has fewer valid pixels).
        min_per_region: the floor per region.

    Returns:
        ``int64 [R]`` samples per region, summing to ``min(m, counts.sum())``.
    """
    counts = np.asarray(counts, np.int64)
    total = int(min(m, counts.sum()))
    if total <= 0 or counts.size == 0:
        return np.zeros(counts.shape, np.int64)
    floor = min(int(min_per_region), total // max(int((counts > 0).sum()), 1))
    out = np.minimum(counts, floor)
    # Proportional shares of what is left, capped by each region's remaining pixels; repeat until placed
    # (capped regions hand their excess to the others).
    for _ in range(counts.size + 1):
        left = total - int(out.sum())
        room = counts - out
        if left <= 0 or room.sum() == 0:
            break
        share = left * counts * (room > 0) / max(int((counts * (room > 0)).sum()), 1)
        add = np.minimum(np.floor(share).astype(np.int64), room)
        if add.sum() == 0:  # largest remainder: one each to the regions with the biggest fractional parts
            order = np.lexsort((np.arange(counts.size), -(share - np.floor(share))))
            order = [r for r in order if room[r] > 0][:left]
            add = np.zeros_like(out)
            add[order] = 1
        out = out + add
    return out


def stratified_sample(labels: np.ndarray, valid: np.ndarray, m: int, min_per_region: int,
                      seed: int) -> np.ndarray:
    """``m`` pixels with valid depth, stratified by ``labels`` (see :func:`allocate`), uniform in a region.

    Args:
        labels: ``int [H, W]`` region ids (any integers; negative ids are a region too: "unknown").
        valid: ``bool [H, W]`` pixels that may be drawn (valid depth).
        m: samples wanted. min_per_region: floor per region. seed: the draw is a function of it.

    Returns:
        ``int64 [M', 2]`` pixel coordinates ``(u, v)`` (column, row), ``M' = min(m, valid.sum())``, sorted by
        flat index (so the order does not depend on the region ids).
    """
    labels = np.asarray(labels)
    valid = np.asarray(valid, bool)
    if labels.shape != valid.shape or labels.ndim != 2:
        raise ValueError(f"stratified_sample: labels {labels.shape} and valid {valid.shape} must be the same [H, W]")
    flat = np.flatnonzero(valid.reshape(-1))
    lab = labels.reshape(-1)[flat]
    ids, inverse, counts = np.unique(lab, return_inverse=True, return_counts=True)
    n = allocate(counts, m, min_per_region)
    rng = np.random.default_rng(int(seed))
    order = np.argsort(inverse, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)])
    picks = [flat[order[starts[r]:starts[r + 1]]][rng.choice(counts[r], n[r], replace=False)]
             for r in range(ids.size) if n[r]]
    pick = np.sort(np.concatenate(picks)) if picks else np.zeros(0, np.int64)
    w = labels.shape[1]
    return np.stack([pick % w, pick // w], axis=1).astype(np.int64)


def _box_mean(values: np.ndarray, ok: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean of ``values [H, W]`` over the valid pixels of each ``k x k`` window (``k`` odd) and the share of
    valid pixels in it, from integral images (windows clipped at the border count missing pixels as invalid)."""
    r = k // 2
    h, w = values.shape

    def window_sum(a):
        c = np.pad(np.cumsum(np.cumsum(a, 0), 1), ((1, 0), (1, 0)))
        y0 = np.clip(np.arange(h) - r, 0, h)[:, None]
        y1 = np.clip(np.arange(h) + r + 1, 0, h)[:, None]
        x0 = np.clip(np.arange(w) - r, 0, w)[None]
        x1 = np.clip(np.arange(w) + r + 1, 0, w)[None]
        return c[y1, x1] - c[y0, x1] - c[y1, x0] + c[y0, x0]

    num = window_sum(np.where(ok, values, 0.0))
    den = window_sum(ok.astype(np.float64))
    return num / np.maximum(den, 1.0), den / float(k * k)


def _normals(cam: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame unit normals ``[H, W, 3]`` from central differences of the back-projected points, facing
    the camera, and their validity ``[H, W]`` (all four neighbours valid)."""
    n = np.zeros_like(cam)
    good = np.zeros(ok.shape, bool)
    dx = cam[1:-1, 2:] - cam[1:-1, :-2]
    dy = cam[2:, 1:-1] - cam[:-2, 1:-1]
    c = np.cross(dx, dy)
    norm = np.linalg.norm(c, axis=-1, keepdims=True)
    inner = ok[1:-1, 1:-1] & ok[1:-1, 2:] & ok[1:-1, :-2] & ok[2:, 1:-1] & ok[:-2, 1:-1] & (norm[..., 0] > 0)
    c = c / np.maximum(norm, 1e-12)
    flip = np.sum(c * cam[1:-1, 1:-1], axis=-1) > 0  # face the camera: normal against the viewing ray
    c[flip] *= -1
    n[1:-1, 1:-1] = c
    good[1:-1, 1:-1] = inner
    return n, good


def _world_geometry(depth: np.ndarray, K: np.ndarray, c2w: np.ndarray, smooth: int):
    """Valid mask, world normals (and their validity) and world points of a depth image; normals are taken
    on the depth averaged over ``smooth x smooth`` windows (Kinect depth is too noisy for 1-pixel differences:
    on 7-Scenes the orientation class of true correspondences agreed 0.63-0.69 raw, 0.75-0.84 at 5 x 5)."""
    depth = np.asarray(depth, np.float64)
    ok = np.isfinite(depth) & (depth > 0)
    d0 = np.where(ok, depth, 0.0)
    K = np.asarray(K, np.float64)
    cam = backproject_depth(d0, K)
    if smooth > 1:
        dm, share = _box_mean(d0, ok, int(smooth) | 1)
        ok_n = ok & (share >= 0.8)  # windows mostly off the surface (depth edges) give no normal
        n_cam, n_ok = _normals(backproject_depth(np.where(ok_n, dm, 0.0), K), ok_n)
    else:
        n_cam, n_ok = _normals(cam, ok)
    R, t = np.asarray(c2w, np.float64)[:3, :3], np.asarray(c2w, np.float64)[:3, 3]
    x_w = cam @ R.T + t
    return ok, n_cam @ R.T, n_ok, x_w


def _ground_axes(up: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit ``up`` and two horizontal axes: world x (or y where x is nearly vertical) projected onto the ground
    plane, and ``up x e1``."""
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    ref = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = ref - up * (ref @ up)
    e1 /= np.linalg.norm(e1)
    return up, e1, np.cross(up, e1)


def dominant_azimuth(depth: np.ndarray, K: np.ndarray, c2w: np.ndarray, up: np.ndarray, smooth: int = 5) -> float:
    """The azimuth (radians, in ``[-pi/4, pi/4)``) of a frame's vertical surfaces modulo 90 degrees: the
    circular mean of ``4 * azimuth`` of their normals. Rooms are mostly box-shaped; aligning the four wall
    quadrants of :func:`geometric_labels` to it keeps walls away from the quadrant boundaries, where noise
    would flip their label. 0 when the frame has no vertical surface.

    Args:
        depth: ``[H, W]`` metres (0 invalid). K: ``[3, 3]``. c2w: ``[4, 4]`` estimated pose. up: ``[3]``.
        smooth: the depth window of the normals (see :func:`geometric_labels`).
    """
    _, n_w, n_ok, _ = _world_geometry(depth, K, c2w, smooth)
    up, e1, e2 = _ground_axes(up)
    vert = n_ok & (np.abs(n_w @ up) < 0.5)
    if not vert.any():
        return 0.0
    az = np.arctan2(n_w @ e2, n_w @ e1)[vert]
    a = float(np.arctan2(np.sin(4 * az).mean(), np.cos(4 * az).mean()) / 4)
    return float(np.mod(a + np.pi / 4, np.pi / 2) - np.pi / 4)


def geometric_labels(depth: np.ndarray, rgb: np.ndarray, K: np.ndarray, c2w: np.ndarray, up: np.ndarray,
                     height_step: float = 1.0, vertical_cos: float = 0.8, azimuth0: float = 0.0,
                     smooth: int = 5, colour: bool = False) -> np.ndarray:
    """A label-free segmentation: surface orientation x height band (x colour class), per pixel.

    Orientation (6): facing up (floor, table tops: ``n . up > vertical_cos``), facing down (ceiling), or one of
    4 azimuth quadrants, centred on ``azimuth0`` (:func:`dominant_azimuth`), of a vertical-ish surface about
    ``up``. Height band (4): ``floor(h / height_step)`` of the point's height along ``up`` relative to the world
    origin (the first camera), clipped to [-2, 1]. Colour (6, only with ``colour``): nearest :data:`PALETTE`
    entry. Everything is in the world frame of the estimated poses, so a surface seen again gets the same label
    while the pose is roughly right.

    Colour is off by default: on 7-Scenes (Kinect auto-exposure) the palette class of true pixel
    correspondences agreed only 0.49-0.79 between a frame and its revisit, and the combined label 0.34-0.56,
    against 0.74-0.83 for orientation x height (benchmarks/history/loop-closure.md, "7-Scenes RedKitchen with loop closure";
    ``benchmarks/loop_diagnostics.py labels``).

    Args:
        depth: ``[H, W]`` metres (0 invalid). rgb: ``[H, W, 3]`` in [0, 1]. K: ``[3, 3]``.
        c2w: ``[4, 4]`` estimated pose. up: ``[3]`` world up direction (unit).
        height_step: metres per height band. vertical_cos: ``|n . up|`` above which a surface is horizontal.
        azimuth0: radians, the centre of the first wall quadrant. smooth: odd window (pixels) of the depth
            average the normals are computed on (1: raw depth). colour: include the colour class.

    Returns:
        ``int64 [H, W]`` labels in ``[0, 24)`` (``[0, 144)`` with colour), -1 where the depth is invalid. Pixels
        without a normal (depth edges) count as the first vertical quadrant.
    """
    ok, n_w, n_ok, x_w = _world_geometry(depth, K, c2w, smooth)
    up, e1, e2 = _ground_axes(up)
    nu = n_w @ up
    az = np.arctan2(n_w @ e2, n_w @ e1) - float(azimuth0)
    quad = np.mod(np.floor((az + np.pi / 4) / (np.pi / 2)).astype(np.int64), 4)
    orient = np.where(nu > vertical_cos, 0, np.where(nu < -vertical_cos, 1, 2 + quad))
    orient = np.where(n_ok, orient, 2)
    band = np.clip(np.floor((x_w @ up) / height_step).astype(np.int64), -2, 1) + 2
    lab = orient * 4 + band
    if colour:
        col = np.asarray(rgb, np.float64).reshape(-1, 3)
        d2 = ((col[:, None, :] - PALETTE[None]) ** 2).sum(-1)
        lab = lab * len(PALETTE) + d2.argmin(1).reshape(ok.shape)
    return np.where(ok, lab, -1).astype(np.int64)
