"""Trajectory metrics: ATE and RPE of an estimate against ground truth, and their plot.

The metrics follow the TUM RGB-D benchmark (Sturm et al., "A Benchmark for the Evaluation of RGB-D SLAM
Systems", IROS 2012) and agree with ``evo`` (Grupp, https://github.com/MichaelGrupp/evo) run with the same
options: ATE is ``evo_ape --pose_relation trans_part`` after ``-a`` (SE(3)) or ``-as`` (Sim(3)) alignment;
RPE is ``evo_rpe --delta 1 --delta_unit f --all_pairs`` with the relative error
``E_ij = (G_i^-1 G_j)^-1 (P_i^-1 P_j)`` and its RMSE over pairs. Alignment is the closed-form least-squares
similarity of Umeyama ("Least-squares estimation of transformation parameters between two point patterns",
TPAMI 1991), equivalent to Horn's quaternion method for the rigid case.

Poses are camera-to-world ``[N, 4, 4]`` float64. Trajectory files and association are
:mod:`slc2.data.trajectory`, the alignment :mod:`slc2.geometry.align`.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .._atomic import atomic_path
from ..data.trajectory import Trajectory, associate
from ..geometry.align import apply_sim3, project_to_so3, umeyama
from ..geometry.se3 import invert_pose, rotation_angle_deg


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
