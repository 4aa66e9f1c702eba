"""Trajectory metrics: TUM files, association, Horn/Umeyama alignment, ATE and RPE.

The metrics follow the TUM RGB-D benchmark (Sturm et al., "A Benchmark for the Evaluation of RGB-D SLAM
Systems", IROS 2012) and agree with ``evo`` (Grupp, https://github.com/MichaelGrupp/evo) run with the same
options: ATE is ``evo_ape --pose_relation trans_part`` after ``-a`` (SE(3)) or ``-as`` (Sim(3)) alignment;
RPE is ``evo_rpe --delta 1 --delta_unit f --all_pairs`` with the relative error
``E_ij = (G_i^-1 G_j)^-1 (P_i^-1 P_j)`` and its RMSE over pairs. Alignment is the closed-form least-squares
similarity of Umeyama ("Least-squares estimation of transformation parameters between two point patterns",
TPAMI 1991), equivalent to Horn's quaternion method for the rigid case.

Poses are camera-to-world ``[N, 4, 4]`` float64; TUM rows are ``timestamp tx ty tz qx qy qz qw``.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .._atomic import atomic_path
from ..geometry.se3 import invert_pose, pose_from_tq, pose_to_tq, rotation_angle_deg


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


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares ``dst ~ s R src + t`` (Umeyama 1991).

    Args:
        src, dst: ``[N, 3]`` corresponding points, N >= 3 and not all collinear for a unique rotation.
        with_scale: estimate ``s`` (Sim(3)); otherwise ``s = 1`` (SE(3)).

    Returns:
        ``(R [3, 3], t [3], s)``.
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"umeyama: need two [N, 3] arrays, got {src.shape} and {dst.shape}")
    if len(src) < 3:
        raise ValueError(f"alignment needs at least 3 pose pairs, got {len(src)}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    u, d, vt = np.linalg.svd(cov)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0
    rot = u @ sign @ vt
    if with_scale:
        var_s = (xs**2).sum() / len(src)
        if var_s <= 0:
            raise ValueError("Sim(3) alignment: the estimated positions are all equal")
        scale = float(np.trace(np.diag(d) @ sign) / var_s)
    else:
        scale = 1.0
    t = mu_d - scale * rot @ mu_s
    return rot, t, scale


def project_to_so3(poses: np.ndarray) -> np.ndarray:
    """``[N, 4, 4]`` poses with each rotation replaced by the nearest rotation matrix (SVD, Frobenius norm).

    Why: some ground truths are not orthonormal (7-Scenes' KinectFusion rotations have determinants down to
    0.9995), and the trace formula then reads about 1.5 degrees of rotation into ``R^T R`` of a pose with
    itself. Non-finite poses are left as they are.
    """
    out = np.array(poses, dtype=np.float64, copy=True)
    ok = np.isfinite(out).all(axis=(1, 2))
    if ok.any():
        u, _, vt = np.linalg.svd(out[ok, :3, :3])
        d = np.sign(np.linalg.det(u @ vt))
        u[:, :, 2] *= d[:, None]
        out[ok, :3, :3] = u @ vt
    return out


def apply_sim3(poses: np.ndarray, rot: np.ndarray, t: np.ndarray, scale: float) -> np.ndarray:
    """``[N, 4, 4]`` poses moved by the similarity: centres ``s R c + t``, orientations ``R R_i``."""
    out = poses.copy()
    out[:, :3, :3] = rot @ poses[:, :3, :3]
    out[:, :3, 3] = scale * poses[:, :3, 3] @ rot.T + t
    return out


@dataclass
class TrajectoryResult:
    """ATE/RPE of an estimate. Lengths in metres, angles in degrees; ``pairs`` counts the associated pose
    pairs used, ``excluded`` the associated pairs dropped because the ground truth was invalid there, and
    ``unmatched`` the estimate poses that found no ground-truth partner (timestamp association), so
    ``pairs + excluded + unmatched`` is the length of the estimate."""

    ate_rmse_m: float
    ate_mean_m: float
    ate_median_m: float
    ate_max_m: float
    rpe_trans_m: float
    rpe_rot_deg: float
    pairs: int
    excluded: int
    unmatched: int = 0

    @property
    def matched_fraction(self) -> float:
        """Share of the estimate's poses that were associated with a ground-truth pose."""
        n = self.pairs + self.excluded + self.unmatched
        return (self.pairs + self.excluded) / n if n else 0.0

    def to_json(self) -> dict:
        """The fields as a dict; NaN (no RPE pair at this delta) becomes None so the JSON stays valid."""
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in asdict(self).items()}


@dataclass
class TrajectoryEvaluation:
    """Everything :func:`evaluate_trajectory` computed, for plots and reports.

    Attributes:
        result: the metrics.
        est_aligned: ``[M, 4, 4]`` aligned estimate poses of the used pairs.
        gt: ``[M, 4, 4]`` their ground truth.
        timestamps: ``[M]`` estimate stamps.
        errors: ``[M]`` translation errors (m).
        rotation, translation, scale: the alignment applied (identity for ``align="none"``).
    """

    result: TrajectoryResult
    est_aligned: np.ndarray
    gt: np.ndarray
    timestamps: np.ndarray
    errors: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    scale: float


class DeltaTooLongError(ValueError):
    """The RPE step is not shorter than the associated trajectory, so there is no pose pair to measure."""

    def __init__(self, delta: int, n: int):
        self.delta, self.n = delta, n
        super().__init__(f"RPE delta {delta} must be smaller than the number of associated poses ({n})")


def relative_pose_errors(est: np.ndarray, gt: np.ndarray, pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation (m) and rotation (deg) of ``E = (G_i^-1 G_j)^-1 (P_i^-1 P_j)`` for ``pairs [K, 2]``."""
    i, j = pairs[:, 0], pairs[:, 1]
    rel_e = invert_pose(est[i]) @ est[j]
    rel_g = invert_pose(gt[i]) @ gt[j]
    err = invert_pose(rel_g) @ rel_e
    return np.linalg.norm(err[:, :3, 3], axis=1), rotation_angle_deg(err[:, :3, :3])


def evaluate_trajectory(
    est: Trajectory,
    gt: Trajectory,
    align: str = "se3",
    assoc: str = "timestamp",
    max_diff: float = 0.02,
    delta: int = 1,
) -> TrajectoryEvaluation:
    """ATE and RPE of ``est`` against ``gt``.

    Args:
        est: the estimate; every pose must be valid.
        gt: ground truth; invalid poses are excluded (and counted in ``excluded``). The rotations of both
            are projected onto SO(3) first (:func:`project_to_so3`).
        align: ``"se3"`` (rigid, default), ``"sim3"`` (with scale, for monocular or drifting scale) or
            ``"none"``; estimated on the valid associated pairs.
        assoc, max_diff: see :func:`associate`.
        delta: RPE frame step: pairs ``(k, k + delta)`` of consecutive associated poses, every ``k``;
            pairs touching an excluded pose are skipped. :class:`DeltaTooLongError` when it is not shorter
            than the associated trajectory (RPE would be NaN).

    Returns:
        the evaluation, metrics in ``.result``.
    """
    if align not in ("se3", "sim3", "none"):
        raise ValueError(f"unknown alignment {align!r} (se3, sim3, none)")
    if int(delta) != delta or delta < 1:
        raise ValueError(f"RPE delta must be a positive integer, got {delta}")
    if not est.valid.all():
        bad = int(np.flatnonzero(~est.valid)[0])
        raise ValueError(f"{est.source}: estimated pose {bad} is not finite")
    ei, gi = associate(est, gt, assoc, max_diff)
    if delta >= len(ei):
        raise DeltaTooLongError(int(delta), len(ei))
    ok = gt.valid[gi]
    excluded = int((~ok).sum())
    if ok.sum() < 3:
        raise ValueError(
            f"only {int(ok.sum())} valid associated pose pairs between {est.source} and {gt.source} "
            f"({excluded} excluded for invalid ground truth); need at least 3"
        )
    p_est, p_gt = project_to_so3(est.poses[ei]), project_to_so3(gt.poses[gi])
    if align == "none":
        rot, t, s = np.eye(3), np.zeros(3), 1.0
    else:
        rot, t, s = umeyama(p_est[ok, :3, 3], p_gt[ok, :3, 3], with_scale=(align == "sim3"))
    aligned = apply_sim3(p_est, rot, t, s)
    errs = np.linalg.norm(aligned[ok, :3, 3] - p_gt[ok, :3, 3], axis=1)

    k = np.arange(len(ei) - delta)
    pairs = np.stack([k, k + delta], axis=1)
    pairs = pairs[ok[pairs[:, 0]] & ok[pairs[:, 1]]]
    if len(pairs):
        rt, rr = relative_pose_errors(aligned, p_gt, pairs)
        rpe_t, rpe_r = float(np.sqrt(np.mean(rt**2))), float(np.sqrt(np.mean(rr**2)))
    else:
        rpe_t = rpe_r = float("nan")
    res = TrajectoryResult(
        ate_rmse_m=float(np.sqrt(np.mean(errs**2))),
        ate_mean_m=float(errs.mean()),
        ate_median_m=float(np.median(errs)),
        ate_max_m=float(errs.max()),
        rpe_trans_m=rpe_t,
        rpe_rot_deg=rpe_r,
        pairs=int(ok.sum()),
        excluded=excluded,
        unmatched=int(len(est) - len(ei)),
    )
    return TrajectoryEvaluation(
        result=res,
        est_aligned=aligned[ok],
        gt=p_gt[ok],
        timestamps=est.timestamps[ei][ok],
        errors=errs,
        rotation=rot,
        translation=t,
        scale=s,
    )


def plot_trajectory(ev: TrajectoryEvaluation, path: str | os.PathLike, up_axis: int = 1, title: str = "") -> None:
    """Draw the aligned estimate and the ground truth top-down and from the side, and the ATE over time,
    into a PNG (matplotlib Agg; written to a temp file then renamed).

    Args:
        ev: from :func:`evaluate_trajectory`.
        path: the PNG.
        up_axis: world axis that points up or down (1 = y, as in OpenCV-style world frames such as
            7-Scenes/Replica after their readers; 2 = z for z-up worlds). Top-down drops it; the side view
            plots it against the horizontal axis of largest extent (with ``up_axis=1`` the vertical axis is
            drawn inverted, y pointing down as in OpenCV).
        title: figure title.
    """
    # A bare Figure renders through Agg without pyplot, so no global backend state is touched.
    from matplotlib.figure import Figure

    if up_axis not in (0, 1, 2):
        raise ValueError(f"up_axis must be 0, 1 or 2, got {up_axis}")
    horiz = [a for a in range(3) if a != up_axis]
    g, e = ev.gt[:, :3, 3], ev.est_aligned[:, :3, 3]
    ext = np.ptp(g[:, horiz], axis=0)
    side = horiz[int(np.argmax(ext))]
    names = "xyz"
    fig = Figure(figsize=(15, 4.5))
    axes = fig.subplots(1, 3)
    for ax, (a, b), label in ((axes[0], horiz, "top-down"), (axes[1], (side, up_axis), "side")):
        ax.plot(g[:, a], g[:, b], "k-", lw=1.2, label="ground truth")
        ax.plot(e[:, a], e[:, b], "r-", lw=1.0, label="estimate (aligned)")
        ax.set_xlabel(f"{names[a]} [m]")
        ax.set_ylabel(f"{names[b]} [m]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(label)
        ax.legend(loc="best", fontsize=8)
    if up_axis == 1:
        axes[1].invert_yaxis()  # OpenCV-style worlds have y pointing down: draw up as up
    t = ev.timestamps - ev.timestamps[0]
    axes[2].plot(t, ev.errors * 100.0, "b-", lw=1.0)
    axes[2].axhline(ev.result.ate_rmse_m * 100.0, color="gray", ls="--", label=f"RMSE {ev.result.ate_rmse_m*100:.2f} cm")
    axes[2].set_xlabel("time [s]")
    axes[2].set_ylabel("ATE [cm]")
    axes[2].set_title("translation error")
    axes[2].legend(loc="best", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=100, format="png")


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
