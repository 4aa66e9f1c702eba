"""Loop closing: an ICP loop edge, a pose graph over the covisible frames, corrected poses.

* :func:`icp_edge`: point-to-plane ICP (Open3D), coarse to fine over ``icp_voxels``, from the current estimate
  of the query relative to the place frame; rejected on low fitness, high inlier RMSE, no correspondences,
  a correction larger than ``max_correction_*``, or one smaller than ``min_correction_*`` (nothing to close).
* :func:`close_loop`: nodes = the place frame (fixed), the covisible frames after it and the query; odometry
  edges between consecutive nodes from their current relative poses, the loop edge with the ICP information
  and a robust loss; solved by :func:`slc2.ops.posegraph.optimize`.
* :func:`close_trajectory` (``correct: trajectory``): nodes = every keyframe in the world, odometry edges from
  their map-frame poses, every accepted loop edge so far; keyframe 0 fixed.
* :func:`propagate`: every keyframe follows its anchor covisible frame rigidly (its pose relative to the
  anchor is the current one, so bundle adjustment's refinements survive the correction).

The module returns poses; the SLAM applies them (``slc2.slam`` imports this, never the reverse).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..geometry.se3 import invert_pose, rotation_angle_deg
from .config import LoopConfig

__all__ = ["IcpResult", "icp_edge", "close_loop", "close_trajectory", "LoopEdge", "propagate", "LoopSolve",
           "loop_information", "odometry_information", "correction_chi2"]


@dataclass
class IcpResult:
    """``transform [4, 4]`` maps query camera points into the place camera frame (``T_place^-1 T_query``);
    ``information [6, 6]`` (translation block first) per unit point noise (:func:`plane_information`, summed over
    ``correspondences``); ``rejected`` None or the reason."""

    transform: np.ndarray
    fitness: float
    rmse: float
    correspondences: int
    information: np.ndarray
    rejected: str | None
    correction_m: float = 0.0
    correction_deg: float = 0.0
    correction: np.ndarray | None = None  # [4, 4] init^-1 @ transform: how the edge moves the query
    constraint: float = 0.0  # smallest eigenvalue of the mean n n^T of the correspondences (plane_information)


def loop_information(icp: IcpResult, cfg: LoopConfig) -> np.ndarray:
    """``[6, 6]`` information of the loop edge in the pose graph: the ICP's (per correspondence) over
    ``loop_sigma^2``, so that its translation is known to about ``loop_sigma`` whatever the cloud size."""
    li = icp.information / max(icp.correspondences, 1) / cfg.loop_sigma ** 2
    return 0.5 * (li + li.T) + 1e-6 * np.eye(6)  # symmetric, strictly positive definite


def correction_chi2(icp: IcpResult, cfg: LoopConfig) -> float:
    """The correction's size against the edge's uncertainty: the loop edge's squared whitened residual
    ``e^T L e`` in the pose graph at the current estimate, before it is solved (``e = [t ; 2 sin(theta/2) a]``
    of ``Z^-1 T_place^-1 T_query``, i.e. of the inverse correction; ``L`` :func:`loop_information`). Under
    "no drift" (the edge's error alone) it is chi-square with 6 degrees of freedom (99 %: 16.8)."""
    if icp.correction is None:
        return float("nan")
    from ..geometry.se3 import rotmat_to_quat

    r = invert_pose(icp.correction)
    q = rotmat_to_quat(r[:3, :3])
    q = -q if q[3] < 0 else q
    e = np.concatenate([r[:3, 3], 2.0 * q[:3]])
    return float(e @ loop_information(icp, cfg) @ e)


def plane_information(src: np.ndarray, tgt: np.ndarray, normals: np.ndarray, T: np.ndarray,
                      max_dist: float) -> tuple[np.ndarray, int]:
    """Gauss-Newton information ``[6, 6]`` of the point-to-plane residuals ``r_i = n_i . (T p_i - q_i)`` about the
    query's pose, summed over the correspondences (each ``T p_i``'s nearest target point within ``max_dist``), and
    their count.

    The perturbation is on the right, ``T Exp(d)`` with ``d = [v, w]`` in the query camera frame (the pose graph's
    edge error): ``J_i = [R^T n_i, p_i x R^T n_i]``. Unlike a point-to-point information, whose translation block
    is the count times the identity, its translation block ``sum n n^T`` is weak along a direction that few
    surfaces face (a corridor, a wall and the floor): Zhang, Kaess and Singh, "On degeneracy of
    optimization-based state estimation problems", ICRA 2016.

    Args:
        src: ``[N, 3]`` query points (query camera frame). tgt, normals: ``[M, 3]`` place points and their unit
            normals (place camera frame). T: ``[4, 4]`` query camera -> place camera.
    """
    from scipy.spatial import cKDTree

    if not len(src) or not len(tgt):
        return np.zeros((6, 6)), 0
    R = T[:3, :3]
    d, j = cKDTree(tgt).query(src @ R.T + T[:3, 3], distance_upper_bound=max_dist)
    ok = np.isfinite(d)
    n = normals[j[ok]] @ R  # R^T n_i, as rows
    J = np.hstack([n, np.cross(src[ok], n)])
    return J.T @ J, int(ok.sum())


def _cloud(points: np.ndarray, voxel: float):
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    pc = pc.voxel_down_sample(voxel)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel, max_nn=30))
    return pc


def icp_edge(src: np.ndarray, tgt: np.ndarray, init: np.ndarray, cfg: LoopConfig) -> IcpResult:
    """Align query points ``src [N, 3]`` (query camera frame) to place points ``tgt [M, 3]`` (place camera
    frame) starting from ``init [4, 4]``."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    T = np.asarray(init, np.float64).copy()
    if len(src) < 10 or len(tgt) < 10:  # before Open3D, which warns on an empty cloud's normals
        return IcpResult(T, 0.0, float("inf"), 0, np.zeros((6, 6)), "too few points for ICP")
    res = None
    for voxel in cfg.icp_voxels:
        s, t = _cloud(src, voxel), _cloud(tgt, voxel)
        if len(s.points) < 10 or len(t.points) < 10:
            return IcpResult(T, 0.0, float("inf"), 0, np.zeros((6, 6)), "too few points for ICP")
        res = reg.registration_icp(s, t, 2.0 * voxel, T, reg.TransformationEstimationPointToPlane(),
                                   reg.ICPConvergenceCriteria(max_iteration=cfg.icp_iters))
        T = np.asarray(res.transformation).copy()
    n = len(np.asarray(res.correspondence_set))
    fine = cfg.icp_voxels[-1]
    info, m = plane_information(np.asarray(s.points), np.asarray(t.points), np.asarray(t.normals), T, 2.0 * fine)
    constraint = float(np.linalg.eigvalsh(info[:3, :3] / max(m, 1))[0]) if m else 0.0
    delta = invert_pose(np.asarray(init, np.float64)) @ T
    dt, dr = float(np.linalg.norm(delta[:3, 3])), float(rotation_angle_deg(delta[:3, :3]))
    reason = None
    if n == 0:
        reason = "ICP found no correspondences"
    elif res.fitness < cfg.min_fitness:
        reason = f"ICP fitness {res.fitness:.3f} < {cfg.min_fitness}"
    elif constraint < cfg.min_constraint:
        reason = (f"ICP constraint {constraint:.3f} < {cfg.min_constraint}: the surfaces leave the alignment free to "
                  "slide along one direction")
    elif res.inlier_rmse > cfg.max_rmse:
        reason = f"ICP RMSE {res.inlier_rmse:.4f} > {cfg.max_rmse}"
    elif np.linalg.norm(T[:3, 3]) > cfg.max_loop_m or float(rotation_angle_deg(T[:3, :3])) > cfg.max_loop_deg:
        reason = (f"aligned pair {np.linalg.norm(T[:3, 3]):.2f} m / {float(rotation_angle_deg(T[:3, :3])):.1f} deg "
                  f"apart, beyond {cfg.max_loop_m} m / {cfg.max_loop_deg} deg: not a revisit")
    elif dt > cfg.max_correction_m or dr > cfg.max_correction_deg:
        reason = f"ICP correction {dt:.3f} m / {dr:.1f} deg beyond {cfg.max_correction_m} m / {cfg.max_correction_deg} deg"
    elif dt < cfg.min_correction_m and dr < cfg.min_correction_deg:
        reason = (f"ICP correction {dt:.3f} m / {dr:.2f} deg below {cfg.min_correction_m} m / "
                  f"{cfg.min_correction_deg} deg: already consistent")
    out = IcpResult(T, float(res.fitness), float(res.inlier_rmse), n, info, reason, dt, dr, delta, constraint)
    if reason is None and cfg.min_correction_chi2 > 0:
        chi2 = correction_chi2(out, cfg)
        if chi2 < cfg.min_correction_chi2:
            out.rejected = (f"ICP correction chi2 {chi2:.1f} < {cfg.min_correction_chi2}: within the edge's own "
                            "uncertainty")
    return out


def odometry_information(cfg: LoopConfig) -> np.ndarray:
    """``[6, 6]`` information of an odometry edge (translation first): ``diag(1/odom_sigma_t^2 x3,
    1/odom_sigma_r^2 x3)``."""
    return np.diag([1 / cfg.odom_sigma_t ** 2] * 3 + [1 / cfg.odom_sigma_r ** 2] * 3)


def _orthonormal(poses: np.ndarray) -> np.ndarray:
    """``[N, 4, 4]`` float64 with each rotation projected onto SO(3) (float32 poses drift off it by ~1e-5,
    beyond the pose graph's tolerance)."""
    p = np.array(poses, np.float64, copy=True)
    u, _, vt = np.linalg.svd(p[:, :3, :3])
    d = np.sign(np.linalg.det(u @ vt))
    u[:, :, 2] *= d[:, None]
    p[:, :3, :3] = u @ vt
    return p


@dataclass
class LoopSolve:
    """Corrected node poses ``[N, 4, 4]`` (same order as given), costs before / after, solve seconds."""

    poses: np.ndarray
    cost_before: float
    cost_after: float
    seconds: float
    iterations: int


def close_loop(nodes: np.ndarray, loop: IcpResult, cfg: LoopConfig) -> LoopSolve:
    """Pose graph over ``nodes [N, 4, 4]`` (current c2w: place frame first, query last, covisible frames in
    between in order), odometry edges between consecutive nodes, the loop edge ``0 -> N-1``.

    The place frame is held fixed. Odometry information ``diag(1/odom_sigma_t^2 x3, 1/odom_sigma_r^2 x3)``;
    loop information the ICP's (per correspondence) over ``loop_sigma^2`` and the correspondence count, i.e.
    the loop's translation is known to about ``loop_sigma`` whatever the cloud size.
    """
    from ..ops.posegraph import PoseGraph, SolverOptions, optimize

    nodes = _orthonormal(nodes)
    n = len(nodes)
    if n < 2:
        raise ValueError("close_loop: need the place frame and the query")
    edges = [(i, i + 1) for i in range(n - 1)] + [(0, n - 1)]
    meas = [invert_pose(nodes[i]) @ nodes[i + 1] for i in range(n - 1)] + [loop.transform]
    odo = odometry_information(cfg)
    li = loop_information(loop, cfg)
    info = np.stack([odo] * (n - 1) + [li])
    kinds = ["odometry"] * (n - 1) + ["loop"]
    g = PoseGraph.from_edges(nodes, edges, _orthonormal(np.stack(meas)), info, kinds, fixed=(0,))
    backend = None if cfg.backend == "auto" else cfg.backend
    t0 = time.perf_counter()
    # From the tracked estimate, not a chordal start: the chain is short and already consistent, and a linear
    # solve could not down-weight the one edge that may be wrong (the loop).
    r = optimize(g, backend=backend, robust=cfg.robust, robust_scale=cfg.robust_scale,
                 options=SolverOptions(initialization="none"))
    return LoopSolve(r.c2w(), float(r.initial_cost), float(r.final_cost), time.perf_counter() - t0,
                     int(r.iterations))


@dataclass
class LoopEdge:
    """An accepted loop: keyframes ``place`` and ``query``, ``transform [4, 4]`` (``T_place^-1 T_query``),
    ``information [6, 6]`` (:func:`loop_information`)."""

    place: int
    query: int
    transform: np.ndarray
    information: np.ndarray


def close_trajectory(map_poses: np.ndarray, world: np.ndarray, loops: list[LoopEdge], cfg: LoopConfig) -> LoopSolve:
    """Pose graph of the whole trajectory (``correct: trajectory``).

    Args:
        map_poses: ``[K, 4, 4]`` every keyframe's c2w in the map frame (tracking and BA's), whose consecutive
            relative poses are the odometry edges (information as in :func:`close_loop`).
        world: ``[K, 4, 4]`` their current world estimate (the start of the solve).
        loops: every accepted loop edge so far (a robust loss on each).

    Returns:
        the keyframes' world poses ``[K, 4, 4]``; keyframe 0 is held fixed (it defines the world frame).
    """
    from ..ops.posegraph import PoseGraph, SolverOptions, optimize

    m, w = _orthonormal(map_poses), _orthonormal(world)
    n = len(m)
    if n < 2 or not loops:
        raise ValueError("close_trajectory: need two keyframes and a loop edge")
    edges = [(i, i + 1) for i in range(n - 1)] + [(e.place, e.query) for e in loops]
    meas = [invert_pose(m[i]) @ m[i + 1] for i in range(n - 1)] + [e.transform for e in loops]
    odo = odometry_information(cfg)
    info = np.stack([odo] * (n - 1) + [e.information for e in loops])
    kinds = ["odometry"] * (n - 1) + ["loop"] * len(loops)
    g = PoseGraph.from_edges(w, edges, _orthonormal(np.stack(meas)), info, kinds, fixed=(0,))
    backend = None if cfg.backend == "auto" else cfg.backend
    t0 = time.perf_counter()
    r = optimize(g, backend=backend, robust=cfg.robust, robust_scale=cfg.robust_scale,
                 options=SolverOptions(initialization="none"))
    return LoopSolve(r.c2w(), float(r.initial_cost), float(r.final_cost), time.perf_counter() - t0,
                     int(r.iterations))


def propagate(kf_poses: np.ndarray, anchors: np.ndarray, corrected: dict[int, np.ndarray]) -> np.ndarray:
    """Keyframe poses ``[K, 4, 4]`` after moving some covisible frames.

    Args:
        kf_poses: current c2w of every keyframe.
        anchors: ``int [K]`` anchor covisible keyframe of each keyframe (a covisible frame is its own).
        corrected: new c2w of some keyframes (the pose-graph nodes: covisible frames and the query).

    Returns:
        ``[K, 4, 4]``: a corrected keyframe takes its new pose; another keyframe anchored to a corrected frame
        ``a`` becomes ``new_a @ old_a^-1 @ old_k``; the others are unchanged.
    """
    kf_poses = np.asarray(kf_poses, np.float64)
    out = kf_poses.copy()
    for k, a in enumerate(np.asarray(anchors, np.int64)):
        if k in corrected:
            out[k] = corrected[k]
        elif int(a) in corrected:
            out[k] = corrected[int(a)] @ invert_pose(kf_poses[a]) @ kf_poses[k]
    return out
