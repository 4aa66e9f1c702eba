"""A walk through the rooms that leaves its start and comes back: the camera path of the benchmark scenarios.

The camera walks *rings* in the corridor of the row of rooms (:mod:`.scene`): east along the south lane, a
U-turn, west along the north lane, a U-turn. The tour starts on the north lane at ``start_x`` heading west
(looking at the first room's end wall), turns at ``x_lo``, then walks one ring per entry of ``rings`` (each out
to its own east end ``x_hi``) and ends its last westward leg back at ``start_x``.

The lanes close in towards the corridor's axis at each doorway, so the camera passes through a doorway's
middle. It looks where it walks (the path's heading), with a look-around sway in yaw, a pitch and roll sway and a
height bob that depend on the position ``x`` and the walking direction only: passing a place in the same
direction again gives nearly the view of the first pass (a revisit), offset by the lanes of the two rings (each
ring has its own lane half-width, as a person never walks the same line twice). The sway fades out in the
U-turns, where the heading alone turns the camera.

Per-frame motion is capped as in :mod:`.path`: the camera walks at ``speed`` metres a frame and slows where a
U-turn would turn it faster than ``turn_rate_deg`` a frame.
"""

from __future__ import annotations

import numpy as np

from .path import _dense, _poses, _timing
from .scene import SceneLayout


def _straight(x0: float, x1: float, y: float) -> np.ndarray:
    x = np.linspace(x0, x1, _dense(50, abs(x1 - x0)))
    return np.stack([x, np.full_like(x, y)], -1)


def _uturn(x: float, y_from: float, y_to: float, east: bool) -> np.ndarray:
    """Half circle from lane ``y_from`` to lane ``y_to`` at ``x``; ``east``: the turn at the east end (bulging
    +x); both turn left (counter-clockwise)."""
    yc, r = 0.5 * (y_from + y_to), 0.5 * abs(y_from - y_to)
    a0, a1 = (-np.pi / 2, np.pi / 2) if east else (np.pi / 2, 3 * np.pi / 2)
    a = np.linspace(a0, a1, _dense(100, np.pi * r))
    return np.stack([x + r * np.cos(a), yc + r * np.sin(a)], -1)


def tour_xy(layout: SceneLayout, rings: list[float], lanes: list[float], x_lo: float, start_x: float) -> np.ndarray:
    """Dense ``[N, 2]`` points of the tour, about 2 mm apart (see the module docstring)."""
    cy = layout.width / 2
    parts = [_straight(start_x, x_lo, cy + lanes[0])]
    north = lanes[0]
    for k, (x_hi, lane) in enumerate(zip(rings, lanes)):
        parts.append(_uturn(x_lo, cy + north, cy - lane, east=False))
        parts.append(_straight(x_lo, x_hi, cy - lane))
        parts.append(_uturn(x_hi, cy - lane, cy + lane, east=True))
        parts.append(_straight(x_hi, start_x if k == len(rings) - 1 else x_lo, cy + lane))
        north = lane
    pts = np.concatenate([p if i == 0 else p[1:] for i, p in enumerate(parts)])
    return _through_doorways(pts, layout)


def _through_doorways(pts: np.ndarray, layout: SceneLayout, ratio: float = 0.3, width: float = 0.6) -> np.ndarray:
    """The lanes drawn in towards the corridor's axis at each doorway (to ``ratio`` of their offset, eased
    over ``width`` metres either side), so the camera walks through a doorway's middle, as people do, and not
    a hand's width from its frame."""
    cy = layout.width / 2
    doors = np.arange(1, layout.rooms) * layout.length
    g = np.exp(-(((pts[:, :1] - doors[None, :]) / width) ** 2)).sum(axis=1)
    out = pts.copy()
    out[:, 1] = cy + (pts[:, 1] - cy) * (1.0 - (1.0 - ratio) * np.minimum(g, 1.0))
    return out


def tour_channels(xy: np.ndarray, height: float, pitch_deg: float, sway_deg: float) -> dict[str, np.ndarray]:
    """The six pose channels ``{x, y, z, yaw, pitch, roll}`` ``[N]`` along the dense points ``xy [N, 2]``."""
    from scipy.ndimage import gaussian_filter1d

    d = np.gradient(xy, axis=0)
    # The lanes meet the U-turns' half circles with a jump in curvature: smoothing the heading over ~15 cm of
    # walk (the samples are ~2 mm apart) turns the jump in turn rate into a ramp, as a walker eases into a turn.
    heading = gaussian_filter1d(np.unwrap(np.arctan2(d[:, 1], d[:, 0])), 75.0, mode="nearest")
    c = np.cos(heading)
    straight = c * c  # 1 on the lanes, 0 in the middle of a U-turn (value and slope), so the sway fades
    x = xy[:, 0]
    east = c > 0

    def sway(amp_deg: float, wavelength: float, phase_e: float, phase_w: float) -> np.ndarray:
        phase = np.where(east, phase_e, phase_w)
        return straight * np.radians(amp_deg) * np.sin(2 * np.pi * x / wavelength + phase)

    yaw = heading + sway(sway_deg, 2.5, 0.0, 1.3)
    pitch = np.radians(pitch_deg) + sway(5.0, 1.5, 1.0, 2.1)
    roll = sway(2.0, 0.8, 0.0, 0.7)
    z = height + straight * 0.06 * np.sin(2 * np.pi * x / 2.0 + np.where(east, 0.0, 0.9))
    return {"x": x, "y": xy[:, 1], "z": z, "yaw": yaw, "pitch": pitch, "roll": roll}


def smooth_timing(t: np.ndarray, window: int = 150) -> np.ndarray:
    """Frame times ``[N]`` of the dense samples with the slow-downs spread out: each sample's time step is
    raised to the largest within ``window`` samples (~30 cm) and then averaged over the same window, so no
    step gets shorter (no cap is broken) and the speed ramps over ~30 cm instead of changing in one frame."""
    from scipy.ndimage import maximum_filter1d, uniform_filter1d

    dt = np.diff(t)
    dt = uniform_filter1d(maximum_filter1d(dt, window, mode="nearest"), window, mode="nearest")
    return np.concatenate([[0.0], np.cumsum(dt)])


def tour_path(layout: SceneLayout, rings: list[float], lanes: list[float], *, x_lo: float = 1.5,
              start_x: float = 3.0, speed: float = 0.015, turn_rate_deg: float = 1.5, height: float = 1.35,
              pitch_deg: float = -10.0, sway_deg: float = 20.0) -> np.ndarray:
    """Camera-to-world poses ``float64 [F, 4, 4]`` (OpenCV axes) of the whole tour, one per frame at 30 Hz.

    Args:
        layout: the row of rooms; the lanes must fit its doorways (``|lane| < door_width / 2 - 0.1``).
        rings: east end ``x_hi`` (m) of each ring, in walking order.
        lanes: lane half-width (m) of each ring (the distance of its lanes from the corridor's axis).
        x_lo: west end of every ring (m).
        start_x: where the tour starts and ends, on the north lane heading west (m).
        speed, turn_rate_deg: per-frame motion caps (m, degrees).
        height, pitch_deg, sway_deg: mean camera height (m), mean pitch and yaw sway amplitude (degrees).

    The frame count follows from the walk: ``F = 1 + floor(walk time)`` frames.
    """
    if len(rings) != len(lanes) or not rings:
        raise ValueError("tour_path: one lane per ring, at least one ring")
    top = layout.door_width / 2 - 0.1
    if not all(0.1 <= w <= top for w in lanes):
        raise ValueError(f"tour_path: lanes must be in [0.1, {top:g}] m to pass the doorways, got {lanes}")
    far = layout.rooms * layout.length
    if not all(x_lo < start_x < x_hi <= far - 1.0 for x_hi in rings):
        raise ValueError(f"tour_path: need x_lo < start_x < every ring's end <= {far - 1.0:g} m")
    ch = tour_channels(tour_xy(layout, rings, lanes, x_lo, start_x), height, pitch_deg, sway_deg)
    t = smooth_timing(_timing(ch, speed, np.radians(turn_rate_deg) * 0.97))
    frames = int(np.floor(t[-1])) + 1  # the last frame within the walk (no short step at its end)
    return _poses(ch, t, np.arange(frames, dtype=np.float64))
