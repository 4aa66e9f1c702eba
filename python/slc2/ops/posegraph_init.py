"""Chordal initialisation of a pose graph: the reference (numpy / torch) twin of the native one in
``csrc/posegraph/posegraph_init.cpp``.

Rotations first, translations next, each a linear least-squares problem (Martinec and Pajdla, "Robust
rotation and translation estimation in multiview reconstruction", CVPR 2007; Carlone et al., "Initialization
techniques for 3D SLAM: a survey on rotation estimation and its use in pose graph optimization", ICRA 2015):

1. Rotations. An edge ``i -> j`` measures ``R_ij = R_i^T R_j``, so ``R_j^T = R_ij^T R_i^T``. With
   ``X_i = R_i^T`` relaxed to any ``d x d`` matrix, minimise ``sum_ij w_ij |X_j - R_ij^T X_i|_F^2`` over the
   free nodes (fixed nodes keep theirs); its columns are independent problems with one matrix. Each
   ``X_i^T`` is then projected onto SO(d) (SVD). In 2-D one column is enough: ``X_i e_1 = (cos, -sin)``.
2. Translations, given those rotations: ``t_j = t_i + R_i t_ij``, minimise ``sum_ij v_ij |t_j - t_i -
   R_i t_ij|^2`` (the graph Laplacian, one right-hand side per axis).

Weights are isotropic summaries of the edge information: ``w_ij`` the mean diagonal of its rotation block,
``v_ij`` that of its translation block. The start this gives does not depend on the initial poses of the free
nodes, which is what removes the slow first steps of Levenberg-Marquardt from an odometry start whose rotations
have drifted (sphere2500: 6 -> 3 iterations, benchmarks/history/posegraph.md).
"""

from __future__ import annotations

import numpy as np
import torch

from .posegraph_torch import _Normal

__all__ = ["chordal_initialization"]


def _rotations_3d(quat: np.ndarray) -> np.ndarray:
    """``[N, 4]`` unit quaternions xyzw -> ``[N, 3, 3]`` rotation matrices."""
    x, y, z, w = quat.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def _quaternions(rot: np.ndarray) -> np.ndarray:
    """``[N, 3, 3]`` rotation matrices -> ``[N, 4]`` unit quaternions xyzw with ``w >= 0``."""
    # The largest of the four |components| is read from the diagonal, the rest from off-diagonal sums
    # (numerically stable for every angle).
    r = rot
    tr = np.trace(r, axis1=1, axis2=2)
    cand = np.stack([1 + 2 * r[:, 0, 0] - tr, 1 + 2 * r[:, 1, 1] - tr, 1 + 2 * r[:, 2, 2] - tr, 1 + tr], -1)
    k = np.argmax(cand, axis=1)
    q = np.empty((r.shape[0], 4))
    s = np.sqrt(np.maximum(cand[np.arange(r.shape[0]), k], 1e-300)) * 2.0  # = 4 |q_k|
    m = k == 0
    q[m] = np.stack([s[m] / 4, (r[m, 0, 1] + r[m, 1, 0]) / s[m], (r[m, 0, 2] + r[m, 2, 0]) / s[m],
                     (r[m, 2, 1] - r[m, 1, 2]) / s[m]], -1)
    m = k == 1
    q[m] = np.stack([(r[m, 0, 1] + r[m, 1, 0]) / s[m], s[m] / 4, (r[m, 1, 2] + r[m, 2, 1]) / s[m],
                     (r[m, 0, 2] - r[m, 2, 0]) / s[m]], -1)
    m = k == 2
    q[m] = np.stack([(r[m, 0, 2] + r[m, 2, 0]) / s[m], (r[m, 1, 2] + r[m, 2, 1]) / s[m], s[m] / 4,
                     (r[m, 1, 0] - r[m, 0, 1]) / s[m]], -1)
    m = k == 3
    q[m] = np.stack([(r[m, 2, 1] - r[m, 1, 2]) / s[m], (r[m, 0, 2] - r[m, 2, 0]) / s[m],
                     (r[m, 1, 0] - r[m, 0, 1]) / s[m], s[m] / 4], -1)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    return q


def _project_so(x: np.ndarray) -> np.ndarray:
    """Nearest rotations ``[N, d, d]`` (Frobenius) to the matrices ``x [N, d, d]``."""
    u, _, vt = np.linalg.svd(x)
    det = np.linalg.det(u @ vt)
    u[:, :, -1] *= np.where(det < 0, -1.0, 1.0)[:, None]
    return u @ vt


def _normal_solve(num_nodes, edge_i, edge_j, w, a, c, fixed_mask, x_fixed) -> np.ndarray:
    """Minimise ``sum_k w_k |x_j - A_k x_i - c_k|^2`` over the free nodes' ``x [b, S]``.

    Args:
        w: ``[M]`` edge weights. a: ``[M, b, b]`` (``A_k``). c: ``[M, b, S]`` offsets.
        fixed_mask: ``[N]`` bool. x_fixed: ``[N, b, S]``, read at the fixed nodes.
    Returns:
        ``[N, b, S]``: the minimiser at free nodes, ``x_fixed`` at fixed ones.
    """
    b, s = x_fixed.shape[1], x_fixed.shape[2]
    index = -np.ones(num_nodes, np.int64)
    free = np.flatnonzero(~fixed_mask)
    index[free] = np.arange(free.size)
    vi, vj = index[edge_i], index[edge_j]
    normal = _Normal(free.size, vi, vj, block=b)
    eye = np.eye(b)
    # r = x_j - A x_i - c: J_j = I, J_i = -A.  H_ii += w A^T A, H_jj += w I, H_ij += -w A^T.
    hii = w[normal.mi, None, None] * np.einsum("kba,kbc->kac", a[normal.mi], a[normal.mi])
    hjj = w[normal.mj, None, None] * np.broadcast_to(eye, (normal.mj.size, b, b))
    hij = -w[normal.both, None, None] * a[normal.both].transpose(0, 2, 1)
    values = normal.values(torch.from_numpy(np.ascontiguousarray(hii)), torch.from_numpy(np.ascontiguousarray(hjj)),
                           torch.from_numpy(np.ascontiguousarray(hij)))
    # Right-hand side -J^T r0 with the free unknowns at zero: r0 = x_j[fixed] - A x_i[fixed] - c.
    xi0 = np.where((vi >= 0)[:, None, None], 0.0, x_fixed[edge_i])
    xj0 = np.where((vj >= 0)[:, None, None], 0.0, x_fixed[edge_j])
    r0 = xj0 - a @ xi0 - c
    rhs = np.zeros((free.size, b, s))
    np.add.at(rhs, vj[normal.mj], -w[normal.mj, None, None] * r0[normal.mj])
    np.add.at(rhs, vi[normal.mi], w[normal.mi, None, None] * (a[normal.mi].transpose(0, 2, 1) @ r0[normal.mi]))
    sol = normal.solve(values, rhs.reshape(free.size * b, s))
    if sol is None:
        raise RuntimeError("chordal initialisation: the linear system is singular (a node without edges to a "
                           "fixed one?)")
    out = x_fixed.copy()
    out[free] = sol.reshape(free.size, b, s)
    return out


def chordal_initialization(poses: np.ndarray, edge_i: np.ndarray, edge_j: np.ndarray, measurements: np.ndarray,
                           information: np.ndarray, fixed: np.ndarray) -> np.ndarray:
    """Chordal start for a validated, connected graph (arrays as in :class:`slc2.ops.posegraph.PoseGraph`).

    Args:
        poses: ``[N, 7]`` (t, quat xyzw) or ``[N, 3]`` (x, y, theta) c2w poses; only the fixed ones are read.
        edge_i, edge_j: ``[M]``. measurements: ``[M, 7]`` / ``[M, 3]`` (``T_i^-1 T_j``).
        information: ``[M, 6, 6]`` / ``[M, 3, 3]`` (translation block first). fixed: ``[F]`` node indices, at least one.
    Returns:
        ``[N, 7]`` / ``[N, 3]`` poses: the fixed nodes unchanged, the others from the two linear solves.
    """
    poses = np.asarray(poses, np.float64)
    n = poses.shape[0]
    planar = poses.shape[1] == 3
    d = 2 if planar else 3
    fixed_mask = np.zeros(n, bool)
    fixed_mask[np.asarray(fixed, np.int64)] = True
    if fixed_mask.all() or edge_i.size == 0:
        return poses.copy()
    diag = np.diagonal(information, axis1=1, axis2=2)
    w_rot = diag[:, d:].mean(axis=1)
    w_t = diag[:, :d].mean(axis=1)
    if planar:
        th, th_ij = poses[:, 2], measurements[:, 2]
        rot = np.stack([np.stack([np.cos(th), -np.sin(th)], -1), np.stack([np.sin(th), np.cos(th)], -1)], -2)
        rot_ij = np.stack([np.stack([np.cos(th_ij), -np.sin(th_ij)], -1),
                           np.stack([np.sin(th_ij), np.cos(th_ij)], -1)], -2)
        x_fixed = rot.transpose(0, 2, 1)[:, :, :1]  # first column of R^T: (cos, -sin)
    else:
        rot = _rotations_3d(poses[:, 3:7] / np.linalg.norm(poses[:, 3:7], axis=1, keepdims=True))
        rot_ij = _rotations_3d(measurements[:, 3:7] / np.linalg.norm(measurements[:, 3:7], axis=1, keepdims=True))
        x_fixed = rot.transpose(0, 2, 1).copy()
    a = rot_ij.transpose(0, 2, 1)
    x = _normal_solve(n, edge_i, edge_j, w_rot, a, np.zeros((edge_i.size, d, x_fixed.shape[2])), fixed_mask,
                      x_fixed)
    out = poses.copy()
    if planar:
        theta = np.arctan2(-x[:, 1, 0], x[:, 0, 0])
        theta = np.where(fixed_mask, poses[:, 2], theta)
        new_rot = np.stack([np.stack([np.cos(theta), -np.sin(theta)], -1),
                            np.stack([np.sin(theta), np.cos(theta)], -1)], -2)
        new_rot[fixed_mask] = rot[fixed_mask]
        out[:, 2] = theta
    else:
        new_rot = _project_so(x.transpose(0, 2, 1))
        new_rot[fixed_mask] = rot[fixed_mask]
        q = _quaternions(new_rot)
        out[~fixed_mask, 3:7] = q[~fixed_mask]
    # Translations: x_j - x_i - R_i t_ij, one scalar unknown block per node and one right-hand side per axis.
    c = np.einsum("kab,kb->ka", new_rot[edge_i], measurements[:, :d])[:, None, :]  # [M, 1, d]
    t_fixed = poses[:, None, :d].copy()
    ones = np.ones((edge_i.size, 1, 1))
    t = _normal_solve(n, edge_i, edge_j, w_t, ones, c, fixed_mask, t_fixed)
    out[~fixed_mask, :d] = t[~fixed_mask, 0, :]
    return out
