"""A handheld-like camera path through the rooms of :mod:`.scene`: a closed loop walked at a bounded speed and
turn rate, so the sequence contains true revisits and moves like a real RGB-D sequence.

The camera walks a "stadium" loop (two straight lanes joined by half circles) in the furniture-free corridor,
pointing at the scene ahead (towards +x, down the row of rooms) while it moves, with a slow look-around sway in
yaw, a pitch and roll sway and a height bob. Everything is a periodic function of the position on the loop, so
once a lap is done the camera sees the first frames' view again: a loop closure. With ``second_pass`` the camera
walks the loop once, then turns around smoothly on the spot (it steps a little forward, stops, and comes back
while turning through 180 degrees), and walks the loop once more in reverse, looking the other way (towards -x).

Per-frame motion is bounded: the translation per frame is at most ``speed`` and the rotation between two
consecutive frames (yaw, pitch and roll together) at most ``turn_rate_deg``; the camera slows down where the
rotation would exceed the cap (the turnaround). The loop's size is chosen so that the walk fits the frames:
one lap plus 15 % (or, with ``second_pass``, lap + turnaround + reverse lap) takes exactly ``frames`` frames.
Longer sequences get a larger loop, out through the doorways, up to the whole row of rooms; past that the camera
walks several laps. Too few frames for even the smallest loop (0.5 m) end before the lap closes; with
``second_pass`` the 180-degree turnaround alone takes about ``180 / turn_rate_deg`` frames (120 at the default),
so at the default rates the reverse lap is complete from about 200 frames on, and shorter sequences end during
the turnaround or the reverse lap.

Measured (``benchmarks/bench_synth_motion.py``, figures in ``benchmarks/history/data-and-mesh.md``; 2 rooms, 300 frames, the
defaults speed 0.015 m and turn rate 1.5 degrees per frame):

- default: a 3.9 m loop in the middle of the first room (x 1.25-2.75 m, y 1.41-2.19 m); translation 1.5 cm
  every frame; rotation mean 0.71, max 1.17 degrees per frame; the lap closes at frame 259, so frames 259-299
  revisit frames 0-40 after a 1.5 m excursion.
- ``second_pass``: a 1.3 m loop (x 1.76-2.24 m): the forward lap closes at frame 84, the turnaround slows the
  camera over frames 88-205 (180 degrees at no more than 1.45 degrees per frame), the reverse lap is frames
  205-299; translation mean 1.06, max 1.5 cm; rotation mean 0.95, max 1.45 degrees per frame.
- ``FAST`` (0.08 m, 10 degrees; stress tests): the whole row of rooms (x 1.1-6.9 m), 8 cm per frame, rotation
  mean 3.7, max 8.0 degrees per frame (9.7 with ``second_pass``).

The first room is then the one the default sequence sees; the 2-room loop (12.5 m) needs about 970 frames at
the default speed. 7-Scenes RedKitchen's ground truth moves 0.74 cm and turns 1.55 degrees per frame on average
(max 3.6 cm, 2.2 degrees). The generator's previous path (version 1: one lap whatever the frame count) moved
4.2 cm per frame (8.3 cm with the second pass), turned up to 9.5 degrees per frame and 170 degrees at the start
of the reverse pass.
"""

from __future__ import annotations

import numpy as np

from ...geometry.se3 import rotation_angle_deg
from .scene import SceneLayout

#: Per-frame motion caps: handheld RGB-D at 30 Hz (the defaults), and a fast camera for stress tests (about the
#: motion of the generator before version 2).
HANDHELD = {"speed": 0.015, "turn_rate_deg": 1.5}
FAST = {"speed": 0.08, "turn_rate_deg": 10.0}
#: The smallest loop (m): below it the sequence ends before the lap closes.
MIN_LOOP = 0.5
#: Fraction of a lap walked again after closing it (single pass), so the revisit spans many frames.
OVERLAP = 0.15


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


def _rotations(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """``[N, 3, 3]`` camera-to-world rotations from angles ``[N]`` (radians)."""
    fwd = np.stack([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)], -1)
    return _look_at(fwd, roll)


class Loop:
    """A stadium loop of perimeter ``P`` in the corridor, parametrised by arc length (counter-clockwise from
    the middle of the lane at ``y = cy - w``, heading +x).

    The half-width ``w`` grows with the loop up to ``lane`` (the doorways leave 0.6 m either side of the
    corridor's axis); small loops sit in the middle of the first room, large ones start ``margin`` from the end
    wall and reach at most ``margin`` from the far end wall.
    """

    def __init__(self, layout: SceneLayout, perimeter: float, lane: float = 0.4, margin: float = 1.1):
        self.cy = layout.width / 2
        self.w = float(np.clip(perimeter / 10, MIN_LOOP / (2 * np.pi), lane))
        self.a = max(0.0, perimeter / 2 - np.pi * self.w)
        ext = self.a + 2 * self.w
        x_lo = max(margin, layout.length / 2 - ext / 2)
        self.xc = x_lo + ext / 2
        self.perimeter = 2 * self.a + 2 * np.pi * self.w

    @staticmethod
    def max_perimeter(layout: SceneLayout, lane: float = 0.4, margin: float = 1.1) -> float:
        """The largest loop that fits the row of rooms (m)."""
        ext = max(layout.rooms * layout.length - 2 * margin, 2 * lane)
        return 2 * (ext - 2 * lane) + 2 * np.pi * lane

    def xy(self, s: np.ndarray) -> np.ndarray:
        """Points ``[N, 2]`` at arc lengths ``s [N]`` (any real: the loop is periodic)."""
        a, w, xc, cy = self.a, self.w, self.xc, self.cy
        s = np.mod(s, self.perimeter)
        b1, b2, b3, b4 = a / 2, a / 2 + np.pi * w, 1.5 * a + np.pi * w, 1.5 * a + 2 * np.pi * w
        phi_r = -np.pi / 2 + (s - b1) / w
        phi_l = np.pi / 2 + (s - b3) / w
        x = np.select([s < b1, s < b2, s < b3, s < b4],
                      [xc + s, xc + a / 2 + w * np.cos(phi_r), xc + a / 2 - (s - b2), xc - a / 2 + w * np.cos(phi_l)],
                      xc - a / 2 + (s - b4))
        y = np.select([s < b1, s < b2, s < b3, s < b4],
                      [np.full_like(s, cy - w), cy + w * np.sin(phi_r), np.full_like(s, cy + w),
                       cy + w * np.sin(phi_l)], np.full_like(s, cy - w))
        return np.stack([x, y], -1)


def _dense(n: int, length: float) -> int:
    """Dense samples for ``length`` metres of walk: at least ``n``, at most 2 mm apart."""
    return max(n, int(np.ceil(length / 0.002)))


def _script(loop: Loop, laps_fwd: float, laps_bwd: float | None, height: float, sway_deg: float,
            pitch_deg: float, look_ahead: float = 4.0) -> dict[str, np.ndarray]:
    """Dense samples ``[N]`` of the walk (x, y, z, yaw, pitch, roll), in walking order.

    ``laps_bwd`` None: one pass of ``laps_fwd`` laps; otherwise forward laps, the turnaround, backward laps.
    """
    P = loop.perimeter
    parts_s = [np.linspace(0.0, laps_fwd * P, _dense(400, laps_fwd * P))]
    parts_b = [np.zeros_like(parts_s[0])]
    if laps_bwd is not None:
        s_end = laps_fwd * P
        step = min(0.3, P / 4)  # forward, stop, back while turning: no jump in velocity at either end
        sig = np.linspace(0.0, 1.0, 2000)[1:]
        parts_s.append(s_end + step * np.sin(np.pi * sig))
        parts_b.append(sig * sig * (3 - 2 * sig))
        back = np.linspace(0.0, laps_bwd * P, _dense(400, laps_bwd * P))[1:]
        parts_s.append(s_end - back)
        parts_b.append(np.ones_like(back))
    s, blend = np.concatenate(parts_s), np.concatenate(parts_b)
    xy = loop.xy(s)
    u = np.mod(s, P) / P  # lap phase: every channel is periodic in it

    def cycles(wavelength: float) -> int:  # whole cycles per lap, so the lap closes on the same view
        return max(1, int(round(P / wavelength)))

    ahead = np.arctan2(loop.cy - xy[:, 1], loop.xc + look_ahead - xy[:, 0])
    behind = np.arctan2(loop.cy - xy[:, 1], loop.xc - look_ahead - xy[:, 0])
    behind = ahead + np.mod(behind - ahead, 2 * np.pi)  # turn left through +pi
    yaw = ahead + blend * (behind - ahead) + np.radians(sway_deg) * np.sin(2 * np.pi * cycles(1.0) * u)
    pitch = np.radians(pitch_deg + 5.0 * np.sin(2 * np.pi * cycles(1.5) * u + 1.0))
    roll = np.radians(2.0 * np.sin(2 * np.pi * cycles(0.8) * u))
    z = height + 0.06 * np.sin(2 * np.pi * cycles(2.0) * u)
    return {"x": xy[:, 0], "y": xy[:, 1], "z": z, "yaw": yaw, "pitch": pitch, "roll": roll}


def _timing(d: dict[str, np.ndarray], speed: float, turn_rate: float) -> np.ndarray:
    """Time ``[N]`` (frames) at each dense sample when no step exceeds ``speed`` (m) or ``turn_rate``
    (radians) per frame."""
    xyz = np.stack([d["x"], d["y"], d["z"]], -1)
    dist = np.linalg.norm(np.diff(xyz, axis=0), axis=1)
    r = _rotations(d["yaw"], d["pitch"], d["roll"])
    ang = np.radians(rotation_angle_deg(np.einsum("nji,njk->nik", r[:-1], r[1:])))
    return np.concatenate([[0.0], np.cumsum(np.maximum(dist / speed, ang / turn_rate))])


def camera_path(
    layout: SceneLayout,
    frames: int,
    *,
    second_pass: bool = False,
    speed: float = 0.015,
    turn_rate_deg: float = 1.5,
    height: float = 1.35,
    sway_deg: float = 10.0,
    pitch_deg: float = -12.0,
) -> np.ndarray:
    """Camera-to-world poses ``float64 [frames, 4, 4]`` (OpenCV camera axes) along the loop.

    Args:
        layout: the world sizes (the path stays in the furniture-free corridor).
        frames: number of poses.
        second_pass: walk the loop once, turn around smoothly, walk it back looking the other way.
        speed: the most the camera moves between two frames (m); it walks at this speed except while turning
            around.
        turn_rate_deg: the most the camera rotates between two frames (degrees).
        height: mean camera height (m).
        sway_deg: amplitude of the look-around yaw sway (one cycle per metre walked).
        pitch_deg: mean pitch (negative looks down).

    With ``layout.twin`` the loop is always the whole row of rooms, walked at the speed (and turn rate) that
    fits ``frames`` (``speed`` and ``turn_rate_deg`` then set only the relative timing).
    """
    if frames < 2:
        raise ValueError("need at least 2 frames")
    if not (speed > 0 and turn_rate_deg > 0):
        raise ValueError(f"speed and turn_rate_deg must be > 0, got {speed}, {turn_rate_deg}")
    budget = frames - 1
    cap = np.radians(turn_rate_deg) * 0.97  # margin for the resampling between dense samples

    def walk(perimeter: float, laps: float) -> tuple[dict, np.ndarray]:
        d = _script(Loop(layout, perimeter), laps, laps if second_pass else None, height, sway_deg, pitch_deg)
        return d, _timing(d, speed, cap)

    laps = 1.0 if second_pass else 1.0 + OVERLAP
    p_max = Loop.max_perimeter(layout)
    if layout.twin:
        # Twin rooms: always the whole row (room after room), at the speed that fits the frames.
        d, t = walk(p_max, laps)
        return _poses(d, t, np.arange(frames, dtype=np.float64) * t[-1] / budget)
    if walk(p_max, laps)[1][-1] <= budget:
        # The longest loop fits with time to spare: walk more laps of it (lap time is additive).
        t_lap = _timing(_script(Loop(layout, p_max), 1.0, None, height, sway_deg, pitch_deg), speed, cap)[-1]
        t_turn = walk(p_max, 1.0)[1][-1] - 2 * t_lap if second_pass else 0.0
        laps = (budget - t_turn) / (2 * t_lap) if second_pass else budget / t_lap
        perimeter = p_max
    else:
        lo, hi = MIN_LOOP, p_max
        if walk(lo, laps)[1][-1] >= budget:
            hi = lo  # even the smallest loop is too long: the sequence ends early
        for _ in range(40):
            if hi - lo < 1e-4:
                break
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if walk(mid, laps)[1][-1] < budget else (lo, mid)
        perimeter = hi
    d, t = walk(perimeter, laps)
    return _poses(d, t, np.arange(frames, dtype=np.float64) * min(1.0, t[-1] / budget))


def _poses(d: dict, t: np.ndarray, tf: np.ndarray) -> np.ndarray:
    """Poses ``[F, 4, 4]`` of the dense walk ``d`` (timed ``t``) resampled at the frame times ``tf``."""
    frames = len(tf)
    ch = {k: np.interp(tf, t, v) for k, v in d.items()}
    p = np.zeros((frames, 4, 4))
    p[:, :3, :3] = _rotations(ch["yaw"], ch["pitch"], ch["roll"])
    p[:, 0, 3], p[:, 1, 3], p[:, 2, 3] = ch["x"], ch["y"], ch["z"]
    p[:, 3, 3] = 1.0
    return p


def motion_stats(poses: np.ndarray) -> dict[str, float]:
    """Per-frame motion of ``poses [N, 4, 4]``: mean and max translation (m) and rotation (degrees) between
    consecutive frames."""
    step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    ang = rotation_angle_deg(np.einsum("nji,njk->nik", poses[:-1, :3, :3], poses[1:, :3, :3]))
    return {"step_mean_m": float(step.mean()), "step_max_m": float(step.max()),
            "turn_mean_deg": float(ang.mean()), "turn_max_deg": float(ang.max())}
