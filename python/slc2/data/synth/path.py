"""A smooth closed camera path through the rooms of :mod:`.scene`, so the sequence contains true loops.

The path is a periodic cubic spline through waypoints that run out along one side of the corridor, through
every doorway, turn in the last room and come back along the other side to the start. It is sampled at
constant speed; the heading follows the path (smoothed so turns are spread over many frames) plus a slow
look-around sway, and height, pitch and roll vary gently. All of these are periodic in the lap, so the last
frame of a lap looks at nearly the same view as the first: a loop closure.

At the default 300 frames for two rooms the camera moves about 4 cm and turns at most about 5 degrees per
frame (the two hairpin turns); more frames give proportionally gentler motion.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline

from .scene import SceneLayout


def waypoints(layout: SceneLayout, turn_margin: float = 1.1, lane: float = 0.5) -> np.ndarray:
    """Planar waypoints ``[N, 2]`` of one lap (closed: the first point is not repeated)."""
    L, cy, R = layout.length, layout.width / 2, layout.rooms
    out = [(turn_margin, cy)]
    for r in range(R):
        out.append(((r + 0.5) * L, cy - lane))
        if r < R - 1:
            out.append(((r + 1) * L, cy - 0.2))
    out.append((R * L - turn_margin, cy))
    for r in reversed(range(R)):
        out.append(((r + 0.5) * L, cy + lane))
        if r > 0:
            out.append((r * L, cy + 0.2))
    return np.asarray(out, dtype=np.float64)


def _look_at(forward: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """Rotations ``[N, 3, 3]`` (columns: camera x right, y down, z forward in world, z up) with roll."""
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(forward, up)
    right /= np.linalg.norm(right, axis=1, keepdims=True)
    down = np.cross(forward, right)
    c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
    r2 = c * right + s * down
    d2 = -s * right + c * down
    return np.stack([r2, d2, forward], axis=-1)


def camera_path(
    layout: SceneLayout,
    frames: int,
    *,
    second_pass: bool = False,
    height: float = 1.35,
    sway_deg: float = 12.0,
    pitch_deg: float = -12.0,
    smooth_frac: float = 0.2,
) -> np.ndarray:
    """Camera-to-world poses ``float64 [frames, 4, 4]`` (OpenCV camera axes) along the closed path.

    Args:
        layout: the world sizes (the path stays in the furniture-free corridor).
        frames: number of poses.
        second_pass: the second half of the frames runs the lap in the opposite direction.
        height: mean camera height (m).
        sway_deg: amplitude of the look-around yaw sway.
        pitch_deg: mean pitch (negative looks down).
        smooth_frac: heading smoothing window as a fraction of the lap (spreads the turns).
    """
    if frames < 2:
        raise ValueError("need at least 2 frames")
    wp = waypoints(layout)
    closed = np.vstack([wp, wp[:1]])
    chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    spline = CubicSpline(chord, closed, bc_type="periodic")
    dense = np.linspace(0.0, chord[-1], 20001)
    pts = spline(dense)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    lap = arc[-1]

    if second_pass:
        n1 = frames - frames // 2
        laps = [(n1, 1.0), (frames - n1, -1.0)]
    else:
        laps = [(frames, 1.0)]
    # Smoothed heading: unwrap along a dense lap, remove the one full turn, low-pass, add it back.
    heading = _smooth_heading(spline, dense, arc, lap, smooth_frac)
    poses = []
    for n, direction in laps:
        s = np.arange(n) / n * lap
        if direction < 0:
            s = (lap - s) % lap
        u = s / lap
        param = np.interp(s, arc, dense)
        xy = spline(param)
        yaw = np.interp(s, arc, heading) + (np.pi if direction < 0 else 0.0)
        yaw = yaw + np.radians(sway_deg) * np.sin(2 * np.pi * 4 * u)
        pitch = np.radians(pitch_deg + 6.0 * np.sin(2 * np.pi * 3 * u + 1.0))
        roll = np.radians(2.0 * np.sin(2 * np.pi * 5 * u))
        z = height + 0.08 * np.sin(2 * np.pi * 2 * u)
        fwd = np.stack([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)], -1)
        p = np.zeros((n, 4, 4))
        p[:, :3, :3] = _look_at(fwd, roll)
        p[:, :2, 3] = xy
        p[:, 2, 3] = z
        p[:, 3, 3] = 1.0
        poses.append(p)
    return np.concatenate(poses)


def _smooth_heading(spline, dense, arc, lap, frac):
    d = spline(dense, 1)
    h = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    turns = (h[-1] - h[0]) / lap  # one full turn per lap, removed so the rest is periodic
    per = h - turns * arc
    n = len(per) - 1
    k = max(1, int(frac * n))
    ext = np.concatenate([per[-k - 1:-1], per, per[1:k + 1]])
    kernel = np.hanning(2 * k + 1)
    kernel /= kernel.sum()
    sm = np.convolve(ext, kernel, mode="valid")
    return sm[: len(per)] + turns * arc
