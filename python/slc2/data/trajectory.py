"""Trajectory files: a timed sequence of camera-to-world poses, TUM I/O and timestamp association.

TUM rows are ``timestamp tx ty tz qx qy qz qw`` (Sturm et al., IROS 2012), poses camera-to-world
``[N, 4, 4]`` float64 (the conventions of :mod:`slc2.geometry`). Used by the pipeline (``trajectory.txt``),
the readers and the evaluation alike, so it lives below all of them.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._atomic import atomic_path
from ..geometry.se3 import pose_from_tq, pose_to_tq

__all__ = ["Trajectory", "associate", "read_tum", "trajectory_from_frames", "write_tum"]


@dataclass
class Trajectory:
    """A timed sequence of camera-to-world poses.

    Attributes:
        timestamps: ``float64 [N]`` seconds, strictly increasing.
        poses: ``float64 [N, 4, 4]``; an invalid (unknown) pose is all-NaN and ``valid`` is False there.
        source: where it came from, for error messages.
    """

    timestamps: np.ndarray
    poses: np.ndarray
    source: str = "<memory>"

    def __post_init__(self) -> None:
        self.timestamps = np.asarray(self.timestamps, dtype=np.float64).reshape(-1)
        self.poses = np.asarray(self.poses, dtype=np.float64)
        if self.poses.shape != (len(self.timestamps), 4, 4):
            raise ValueError(
                f"{self.source}: poses have shape {self.poses.shape}, expected ({len(self.timestamps)}, 4, 4)"
            )

    def __len__(self) -> int:
        return len(self.timestamps)

    @property
    def valid(self) -> np.ndarray:
        """``bool [N]``: the pose is finite."""
        return np.isfinite(self.poses).all(axis=(1, 2))

    @property
    def positions(self) -> np.ndarray:
        """``float64 [N, 3]`` camera centres."""
        return self.poses[:, :3, 3]


def read_tum(path: str | os.PathLike, allow_invalid: bool = False) -> Trajectory:
    """Read a TUM trajectory file (``timestamp tx ty tz qx qy qz qw`` per line, ``#`` comments).

    Args:
        path: the file.
        allow_invalid: keep rows whose pose is non-finite or whose quaternion is zero as invalid (NaN) poses,
            to be excluded and counted by :func:`evaluate_trajectory` (for ground truth). When False such a
            row is an error (for estimates: a SLAM that lost track must say so, not write NaN).

    Returns:
        the trajectory; quaternions are normalised.

    Raises:
        FileNotFoundError: the file is missing. ValueError: a malformed row, with file and line number.
    """
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{path}: is a folder, expected a TUM trajectory file (timestamp tx ty tz qx qy qz qw)")
    if not path.is_file():
        raise FileNotFoundError(f"trajectory file not found: {path}")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: cannot read as a text trajectory ({exc})") from None
    stamps: list[float] = []
    poses: list[np.ndarray] = []
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.replace(",", " ").split()
        if len(fields) != 8:
            raise ValueError(
                f"{path}:{lineno}: expected 8 numbers (timestamp tx ty tz qx qy qz qw), got {len(fields)}"
            )
        try:
            vals = np.array([float(f) for f in fields])
        except ValueError:
            raise ValueError(f"{path}:{lineno}: not a number in {line!r}") from None
        if not math.isfinite(vals[0]):
            raise ValueError(f"{path}:{lineno}: timestamp is not finite")
        if stamps and vals[0] <= stamps[-1]:
            raise ValueError(f"{path}:{lineno}: timestamps must increase ({vals[0]} after {stamps[-1]})")
        qn = np.linalg.norm(vals[4:8])
        if not np.isfinite(vals[1:]).all() or not qn > 1e-9:
            if not allow_invalid:
                raise ValueError(f"{path}:{lineno}: invalid pose (NaN/inf or zero quaternion)")
            poses.append(np.full((4, 4), np.nan))
        else:
            poses.append(pose_from_tq(vals[1:4], vals[4:8] / qn))
        stamps.append(float(vals[0]))
    if not stamps:
        raise ValueError(f"{path}: no poses in the file")
    return Trajectory(np.array(stamps), np.stack(poses), source=str(path))


def write_tum(path: str | os.PathLike, traj: Trajectory) -> None:
    """Write ``traj`` as a TUM file, atomically (a temp file renamed over ``path``); invalid poses raise."""
    if not traj.valid.all():
        bad = int(np.flatnonzero(~traj.valid)[0])
        raise ValueError(f"write_tum: pose {bad} is not finite; TUM files hold valid poses only")
    path = Path(path)
    t, q = pose_to_tq(traj.poses)
    rows = np.concatenate([traj.timestamps[:, None], t, q], axis=1)
    with atomic_path(path) as tmp, open(tmp, "w") as f:
        f.write("# timestamp tx ty tz qx qy qz qw\n")
        np.savetxt(f, rows, fmt="%.9f")


def associate(
    est: Trajectory, gt: Trajectory, mode: str = "timestamp", max_diff: float = 0.02
) -> tuple[np.ndarray, np.ndarray]:
    """Pair estimate poses with ground-truth poses.

    Args:
        est, gt: the trajectories.
        mode: ``"index"`` pairs row i with row i (lengths must match); ``"timestamp"`` pairs each estimate
            with the nearest unused ground-truth stamp within ``max_diff`` seconds, closest pairs first (as
            TUM's ``associate.py``). Unmatched estimates are dropped; an empty association is an error.
        max_diff: seconds, for ``"timestamp"``.

    Returns:
        ``(est_idx, gt_idx)``, ``int64 [M]`` each, in increasing estimate order.
    """
    if mode == "index":
        if len(est) != len(gt):
            raise ValueError(
                f"index association needs equal lengths: {est.source} has {len(est)} poses, "
                f"{gt.source} has {len(gt)} (use timestamp association)"
            )
        idx = np.arange(len(est))
        return idx, idx.copy()
    if mode != "timestamp":
        raise ValueError(f"unknown association mode {mode!r} (index, timestamp)")
    if not max_diff >= 0:
        raise ValueError(f"max_diff must be >= 0, got {max_diff}")
    # The neighbour search below (searchsorted) silently pairs wrong poses on unsorted stamps; read_tum
    # guarantees order, a Trajectory built in memory or by a dataset reader may not.
    for tr in (est, gt):
        if np.any(np.diff(tr.timestamps) < 0):
            k = int(np.flatnonzero(np.diff(tr.timestamps) < 0)[0]) + 1
            raise ValueError(f"{tr.source}: timestamps must not decrease (pose {k}: {tr.timestamps[k]} after "
                             f"{tr.timestamps[k - 1]}); timestamp association needs them in order")
    # Candidates: for each estimate, the gt stamps on either side (gt is sorted); then greedy by distance
    # so each gt pose is used at most once.
    pos = np.searchsorted(gt.timestamps, est.timestamps)
    cand_e, cand_g = [], []
    for off in (-1, 0):
        g = pos + off
        ok = (g >= 0) & (g < len(gt))
        cand_e.append(np.flatnonzero(ok))
        cand_g.append(g[ok])
    ce, cg = np.concatenate(cand_e), np.concatenate(cand_g)
    diff = np.abs(est.timestamps[ce] - gt.timestamps[cg])
    keep = diff <= max_diff
    ce, cg, diff = ce[keep], cg[keep], diff[keep]
    order = np.lexsort((ce, diff))
    used_e = np.zeros(len(est), bool)
    used_g = np.zeros(len(gt), bool)
    pe, pg = [], []
    for k in order:
        e, g = ce[k], cg[k]
        if not used_e[e] and not used_g[g]:
            used_e[e] = used_g[g] = True
            pe.append(e)
            pg.append(g)
    if not pe:
        raise ValueError(
            f"no timestamps of {est.source} lie within {max_diff} s of {gt.source} "
            f"(est {est.timestamps[0]:.3f}..{est.timestamps[-1]:.3f}, "
            f"gt {gt.timestamps[0]:.3f}..{gt.timestamps[-1]:.3f}); try index association"
        )
    pe_a, pg_a = np.array(pe, dtype=np.int64), np.array(pg, dtype=np.int64)
    o = np.argsort(pe_a)
    return pe_a[o], pg_a[o]


def trajectory_from_frames(frames, source: str = "<dataset>") -> Trajectory:
    """Ground truth from dataset frames (anything with ``timestamp`` and ``pose``; ``pose=None`` is invalid)."""
    stamps, poses = [], []
    for f in frames:
        stamps.append(float(f.timestamp))
        p = f.pose
        poses.append(np.full((4, 4), np.nan) if p is None else np.asarray(p, np.float64))
    if not stamps:
        raise ValueError(f"{source}: no frames")
    return Trajectory(np.array(stamps), np.stack(poses), source=source)
