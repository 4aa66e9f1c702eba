"""Sparse Levenberg-Marquardt for SE(3) pose graphs in torch: the fallback of the Ceres core.

Residuals and their analytic 6x6 Jacobians are computed batched over edges in torch; the block-sparse
normal equations ``(H + lambda D) dx = -g`` (6x6 blocks, one per node and one per edge) are assembled with
``index_add_`` and solved by a sparse LU of the symmetric matrix (SuperLU with a symmetric minimum-degree
ordering and no pivoting, i.e. a Cholesky-like factorisation; CHOLMOD is not available here), or by a dense
torch Cholesky up to ``DENSE_MAX_UNKNOWNS`` unknowns, so small graphs never pay scipy's import. Planar graphs
use the same loop with 3x3 blocks and the SE(2) residual at the end of this module.

Residual (the same as the Ceres core, ``csrc/posegraph/posegraph.h``): for an edge ``i -> j`` with
measurement ``Z`` and information ``Omega = U^T U``::

    T_err = Z^-1 T_i^-1 T_j,   e = [ t(T_err) ; 2 vec(q(T_err)) ]  (q(T_err) with w >= 0),   r = U e

Cost ``0.5 * sum rho(|r|^2)`` with ``rho`` the identity, or a robust loss on loop edges.

Parameterisation of a step ``dx = (dp, dtheta)`` per free node: ``p <- p + dp`` (world frame),
``q <- q (x) Exp(dtheta)`` (body frame). The optimum does not depend on this choice.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from ..geometry.lie import quat_conj, quat_exp, quat_mul, quat_rotate, quat_to_rotmat, skew


@dataclass
class LMOptions:
    """Stopping rules follow Ceres' (see ``ceres::Solver::Options``) so both backends stop alike.

    Attributes:
        max_iters: most LM steps (accepted or rejected).
        function_tolerance: stop when an accepted step lowers the cost by less than this fraction.
        gradient_tolerance: stop when the largest gradient entry is below this.
        parameter_tolerance: stop when ``|dx| <= tol * (|x| + tol)``.
        initial_lambda: first damping, relative to ``diag(H)`` (Ceres' 1 / initial_trust_region_radius).
        robust: ``None``, ``"huber"`` or ``"cauchy"``, applied to loop edges only.
        robust_scale: the loss's scale ``a`` in whitened residual units.
        verbose: print one line per iteration to stderr.
        threads: torch intra-op threads during the solve (restored after; None leaves torch's setting).
            The per-edge tensors are small, so one thread is faster than several on a loaded machine.
    """

    max_iters: int = 100
    function_tolerance: float = 1e-6
    gradient_tolerance: float = 1e-10
    parameter_tolerance: float = 1e-8
    initial_lambda: float = 1e-4
    robust: str | None = None
    robust_scale: float = 1.0
    verbose: bool = False
    threads: int | None = 1


@dataclass
class LMResult:
    """poses ``[N, 7]`` float64 numpy; costs as defined in the module docstring."""

    poses: np.ndarray
    initial_cost: float
    final_cost: float
    iterations: int
    seconds: float
    termination: str
    message: str


def edge_residuals(
    poses: torch.Tensor,
    edge_i: torch.Tensor,
    edge_j: torch.Tensor,
    measurements: torch.Tensor,
    sqrt_info: torch.Tensor,
    jacobians: bool = False,
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
    """Whitened residuals of every edge and, optionally, their Jacobians.

    Args:
        poses: ``[N, 7]`` unit-quaternion poses.
        edge_i, edge_j: ``[M]`` int64 node indices.
        measurements: ``[M, 7]`` unit-quaternion relative poses ``Z_ij``.
        sqrt_info: ``[M, 6, 6]`` upper factors ``U`` with ``Omega = U^T U``.
        jacobians: also return ``dr/dx_i`` and ``dr/dx_j``.

    Returns:
        ``r [M, 6]`` and ``J_i, J_j [M, 6, 6]`` (columns ``(dp, dtheta)`` of the step above) or ``None``.
    """
    pi, qi = poses[edge_i, :3], poses[edge_i, 3:]
    pj, qj = poses[edge_j, :3], poses[edge_j, 3:]
    pz, qz = measurements[:, :3], measurements[:, 3:]
    qic, qzc = quat_conj(qi), quat_conj(qz)
    a = quat_rotate(qic, pj - pi)  # R_i^T (p_j - p_i)
    t_err = quat_rotate(qzc, a - pz)
    qe = quat_mul(quat_mul(qzc, qic), qj)
    qe = torch.where(qe[:, 3:] < 0, -qe, qe)
    e = torch.cat([t_err, 2.0 * qe[:, :3]], dim=-1)
    r = (sqrt_info @ e[:, :, None])[:, :, 0]
    if not jacobians:
        return r, None, None

    m = e.shape[0]
    rzt = quat_to_rotmat(qzc)
    rzri = rzt @ quat_to_rotmat(qic)
    ue, we = qe[:, :3], qe[:, 3:, None]
    eye = torch.eye(3, dtype=poses.dtype, device=poses.device).expand(m, 3, 3)
    ji = torch.zeros(m, 6, 6, dtype=poses.dtype, device=poses.device)
    jj = torch.zeros_like(ji)
    ji[:, :3, :3] = -rzri
    ji[:, :3, 3:] = rzt @ skew(a)
    ji[:, 3:, 3:] = -(we * eye - skew(ue)) @ rzt
    jj[:, :3, :3] = rzri
    jj[:, 3:, 3:] = we * eye + skew(ue)
    return r, sqrt_info @ ji, sqrt_info @ jj


def retract(poses: torch.Tensor, free: torch.Tensor, dx: torch.Tensor) -> torch.Tensor:
    """Apply steps ``dx [F, 6]`` to the nodes ``free [F]`` of ``poses [N, 7]`` (new tensor)."""
    out = poses.clone()
    out[free, :3] = poses[free, :3] + dx[:, :3]
    q = quat_mul(poses[free, 3:], quat_exp(dx[:, 3:]))
    out[free, 3:] = q / q.norm(dim=-1, keepdim=True)
    return out


def robust_rho(s: torch.Tensor, kind: str | None, scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``rho(s)`` and ``rho'(s)`` of squared norms ``s [M]`` (Ceres' HuberLoss / CauchyLoss definitions)."""
    if kind is None:
        return s, torch.ones_like(s)
    a2 = scale * scale
    if kind == "huber":
        root = torch.sqrt(s.clamp_min(1e-300))
        inlier = s <= a2
        return torch.where(inlier, s, 2.0 * scale * root - a2), torch.where(inlier, torch.ones_like(s), scale / root)
    if kind == "cauchy":
        return a2 * torch.log1p(s / a2), 1.0 / (1.0 + s / a2)
    raise ValueError(f"robust: unknown loss {kind!r} (none, huber, cauchy)")


def graph_cost(
    poses: torch.Tensor,
    edge_i: torch.Tensor,
    edge_j: torch.Tensor,
    measurements: torch.Tensor,
    sqrt_info: torch.Tensor,
    loop_mask: torch.Tensor,
    robust: str | None = None,
    robust_scale: float = 1.0,
) -> float:
    """``0.5 * sum rho(|r|^2)`` at ``poses [N, 7]`` (``loop_mask [M]`` bool selects the robust edges)."""
    r, _, _ = edge_residuals(poses, edge_i, edge_j, measurements, sqrt_info)
    return _cost_of(r, loop_mask, robust, robust_scale)[0]


def _cost_of(r, loop_mask, robust, scale):
    s = (r * r).sum(-1)
    rho, drho = robust_rho(s, robust, scale)
    rho = torch.where(loop_mask, rho, s)
    w = torch.where(loop_mask, drho, torch.ones_like(s))
    return 0.5 * float(rho.sum()), w


# Up to this many unknowns the normal equations are solved densely (torch): small graphs (the SLAM's, at
# every loop closure) then never import scipy, whose first import costs more than the whole solve.
DENSE_MAX_UNKNOWNS = 1200


def _block_positions(b: int, vi: np.ndarray, vj: np.ndarray):
    """Rows and columns of every entry of the ``b x b`` blocks (i, i), (j, j), (i, j), (j, i) of H, in the
    order :meth:`_Normal.values` concatenates them, and the edge subsets they come from."""
    mi = np.flatnonzero(vi >= 0)
    mj = np.flatnonzero(vj >= 0)
    both = np.flatnonzero((vi >= 0) & (vj >= 0))
    a, c = np.meshgrid(np.arange(b), np.arange(b), indexing="ij")
    a, c = a.ravel(), c.ravel()

    def block(r_nodes, c_nodes):
        return (b * r_nodes[:, None] + a).ravel(), (b * c_nodes[:, None] + c).ravel()

    parts = [block(vi[mi], vi[mi]), block(vj[mj], vj[mj]), block(vi[both], vj[both]), block(vj[both], vi[both])]
    rows = np.concatenate([p[0] for p in parts])
    cols = np.concatenate([p[1] for p in parts])
    return rows, cols, mi, mj, both


class _Normal:
    """The block pattern of H (fixed for a graph), its assembly and the damped solve.

    Every edge contributes the blocks (i, i), (j, j), (i, j), (j, i) of its free nodes. Their positions in the
    value array (scipy CSC, or a dense row-major matrix for small graphs) are found once, so each assembly is
    one ``bincount`` (duplicates summed).
    """

    def __init__(self, num_free: int, vi: np.ndarray, vj: np.ndarray, block: int = 6):
        size = block * num_free
        rows, cols, self.mi, self.mj, self.both = _block_positions(block, vi, vj)
        diag = np.arange(size)
        self.size = size
        self.dense = size <= DENSE_MAX_UNKNOWNS
        if self.dense:
            self.dest = rows.astype(np.int64) * size + cols
            self.diag_pos = diag * size + diag
            self.nnz = size * size
            return
        import scipy.sparse as sp

        rows_d = np.concatenate([rows, diag])  # the diagonal keeps every column non-empty
        cols_d = np.concatenate([cols, diag])
        pat = sp.csc_matrix((np.ones(rows_d.size), (rows_d, cols_d)), shape=(size, size))
        pat.sum_duplicates()
        pat.sort_indices()
        self.indices, self.indptr = pat.indices, pat.indptr
        col_of = np.repeat(np.arange(size), np.diff(pat.indptr))
        keys = col_of.astype(np.int64) * size + pat.indices
        self.dest = np.searchsorted(keys, cols.astype(np.int64) * size + rows)
        self.diag_pos = np.searchsorted(keys, diag.astype(np.int64) * size + diag)
        self.nnz = keys.size

    def values(self, hii: torch.Tensor, hjj: torch.Tensor, hij: torch.Tensor) -> np.ndarray:
        """Values of H from the per-edge blocks ``hii [Mi,b,b]``, ``hjj [Mj,b,b]``, ``hij [Mb,b,b]``."""
        data = np.concatenate(
            [
                hii.reshape(-1).numpy(),
                hjj.reshape(-1).numpy(),
                hij.reshape(-1).numpy(),
                hij.transpose(1, 2).reshape(-1).numpy(),
            ]
        )
        return np.bincount(self.dest, weights=data, minlength=self.nnz)

    def solve(self, values: np.ndarray, rhs: np.ndarray) -> np.ndarray | None:
        """``H^-1 rhs`` (``rhs [S]`` or ``[S, K]``) for H given by ``values``; None where the factorisation fails."""
        if self.dense:
            # torch, not numpy: numpy's OpenBLAS threads spin on a loaded machine (0.7 s for smallGrid3D);
            # torch's follow LMOptions.threads.
            lower, info = torch.linalg.cholesky_ex(torch.from_numpy(values.reshape(self.size, self.size)))
            if int(info) != 0:
                return None
            b = torch.from_numpy(rhs)
            x = torch.cholesky_solve(b[:, None] if b.ndim == 1 else b, lower)
            return (x[:, 0] if b.ndim == 1 else x).numpy()
        import scipy.sparse as sp
        import scipy.sparse.linalg as spla

        a = sp.csc_matrix((values, self.indices, self.indptr), shape=(self.size, self.size))
        try:
            lu = spla.splu(a, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
        except RuntimeError:  # singular factor
            return None
        return lu.solve(rhs)


def solve_lm(
    poses: np.ndarray,
    edge_i: np.ndarray,
    edge_j: np.ndarray,
    measurements: np.ndarray,
    sqrt_info: np.ndarray,
    loop_mask: np.ndarray,
    fixed: np.ndarray,
    options: LMOptions,
) -> LMResult:
    """Levenberg-Marquardt on a validated graph (arrays as in :class:`slc2.ops.posegraph.PoseGraph`).

    Args:
        poses: ``[N, 7]`` initial poses. edge_i, edge_j: ``[M]``. measurements: ``[M, 7]``.
        sqrt_info: ``[M, 6, 6]`` upper Cholesky factors of the information matrices.
        loop_mask: ``[M]`` bool, edges the robust loss applies to. fixed: ``[F]`` node indices held constant.

    Planar graphs (:func:`edge_residuals2d`) pass ``poses [N, 3]``, ``measurements [M, 3]`` and
    ``sqrt_info [M, 3, 3]``: the same loop with 3x3 blocks.
    """
    before = torch.get_num_threads()
    if options.threads:
        torch.set_num_threads(int(options.threads))
    try:
        return _solve_lm(poses, edge_i, edge_j, measurements, sqrt_info, loop_mask, fixed, options)
    finally:
        torch.set_num_threads(before)


def _solve_lm(poses, edge_i, edge_j, measurements, sqrt_info, loop_mask, fixed, options):
    t0 = time.perf_counter()
    f64 = torch.float64
    planar = poses.shape[1] == 3
    if planar:
        residual_fn, retract_fn = edge_residuals2d, retract2d
    else:
        residual_fn, retract_fn = edge_residuals, retract
    x = torch.as_tensor(poses, dtype=f64).clone()
    z = torch.as_tensor(measurements, dtype=f64).clone()
    if not planar:
        x[:, 3:] = x[:, 3:] / x[:, 3:].norm(dim=-1, keepdim=True)
        z[:, 3:] = z[:, 3:] / z[:, 3:].norm(dim=-1, keepdim=True)
    block = 3 if planar else 6
    ei, ej = torch.as_tensor(edge_i, dtype=torch.long), torch.as_tensor(edge_j, dtype=torch.long)
    u = torch.as_tensor(sqrt_info, dtype=f64)
    loops = torch.as_tensor(loop_mask, dtype=torch.bool)
    n = x.shape[0]

    var = np.full(n, -1, dtype=np.int64)
    free_np = np.setdiff1d(np.arange(n), np.asarray(fixed, dtype=np.int64))
    var[free_np] = np.arange(free_np.size)
    free = torch.as_tensor(free_np)
    nf = free_np.size
    vi_np, vj_np = var[np.asarray(edge_i)], var[np.asarray(edge_j)]
    vi, vj = torch.as_tensor(vi_np), torch.as_tensor(vj_np)
    pattern = _Normal(nf, vi_np, vj_np, block)
    mi, mj, both = (torch.as_tensor(k) for k in (pattern.mi, pattern.mj, pattern.both))

    def linearise(xc):
        r, ji, jj = residual_fn(xc, ei, ej, z, u, jacobians=True)
        cost, w = _cost_of(r, loops, options.robust, options.robust_scale)
        # IRLS weights rho'(s): the gradient is exact, so fixed points are stationary points of the robust cost.
        wji_t = (w[:, None, None] * ji).transpose(1, 2)
        wjj_t = (w[:, None, None] * jj).transpose(1, 2)
        g = torch.zeros(nf, block, dtype=f64)
        g.index_add_(0, vi[mi], (wji_t[mi] @ r[mi, :, None])[:, :, 0])
        g.index_add_(0, vj[mj], (wjj_t[mj] @ r[mj, :, None])[:, :, 0])
        h = pattern.values(wji_t[mi] @ ji[mi], wjj_t[mj] @ jj[mj], wji_t[both] @ jj[both])
        return cost, g.reshape(-1).numpy(), h

    if edge_i.size == 0 or nf == 0:
        c = 0.0 if edge_i.size == 0 else _cost_of(residual_fn(x, ei, ej, z, u)[0], loops, options.robust,
                                                  options.robust_scale)[0]
        return LMResult(x.numpy(), c, c, 0, time.perf_counter() - t0, "CONVERGENCE", "nothing to optimise")

    with np.errstate(over="ignore", invalid="ignore"):  # overflow is detected just below
        cost, g, h = linearise(x)
    initial_cost = cost
    if not math.isfinite(cost):
        return LMResult(x.numpy(), cost, cost, 0, time.perf_counter() - t0, "FAILURE", "non-finite initial cost")
    lam, nu = options.initial_lambda, 2.0
    termination, message, it = "NO_CONVERGENCE", "maximum number of iterations reached", 0
    while it < options.max_iters:
        gmax = float(np.abs(g).max())
        if gmax <= options.gradient_tolerance:
            termination, message = "CONVERGENCE", f"gradient tolerance reached ({gmax:.3e})"
            break
        it += 1
        # Marquardt damping lambda * diag(H), the diagonal clamped as Ceres does (min/max_lm_diagonal).
        damp = lam * np.clip(h[pattern.diag_pos], 1e-6, 1e32)
        hd = h.copy()
        hd[pattern.diag_pos] += damp
        dx_np = pattern.solve(hd, -g)
        if dx_np is None or not np.all(np.isfinite(dx_np)):
            lam *= nu
            nu *= 2.0
            continue
        dx = torch.from_numpy(dx_np).reshape(nf, block)
        x_norm = float(x[free].norm())
        if float(np.linalg.norm(dx_np)) <= options.parameter_tolerance * (x_norm + options.parameter_tolerance):
            termination, message = "CONVERGENCE", "parameter tolerance reached"
            break
        # Decrease predicted by the Gauss-Newton model 0.5 |r + J dx|^2; with (H + D) dx = -g it is
        # -g.dx - 0.5 dx^T H dx = 0.5 (-g.dx + dx^T D dx).
        predicted = 0.5 * (-float(g @ dx_np) + float((damp * dx_np) @ dx_np))
        x_new = retract_fn(x, free, dx)
        r_new, _, _ = residual_fn(x_new, ei, ej, z, u)
        new_cost = _cost_of(r_new, loops, options.robust, options.robust_scale)[0]
        rho = (cost - new_cost) / predicted if predicted > 0 else -1.0
        if options.verbose:
            import sys

            print(f"  lm {it:3d} cost {cost:.6e} -> {new_cost:.6e} rho {rho:+.3f} lambda {lam:.2e}", file=sys.stderr)
        if rho > 1e-3 and math.isfinite(new_cost):
            decrease = cost - new_cost
            x = x_new
            lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            nu = 2.0
            cost, g, h = linearise(x)
            if decrease <= options.function_tolerance * (cost + decrease):
                termination, message = "CONVERGENCE", "function tolerance reached"
                break
        else:
            lam *= nu
            nu *= 2.0
            if lam > 1e32:
                termination, message = "CONVERGENCE", "damping exceeded 1e32 (no further decrease possible)"
                break
    return LMResult(x.numpy(), initial_cost, cost, it, time.perf_counter() - t0, termination, message)


# ---- SE(2) ------------------------------------------------------------------------------------------
# SE(2) pose-graph residuals in torch (g2o's ``EDGE_SE2`` error), the planar twin of
# :func:`edge_residuals`.
#
# For an edge ``i -> j`` with measurement ``z = (p_z, theta_z)`` and information ``Omega = U^T U``::
#
#     e = [ R(theta_z)^T (R(theta_i)^T (p_j - p_i) - p_z) ; wrap(theta_j - theta_i - theta_z) ],   r = U e
#
# ``wrap`` maps to ``[-pi, pi)``. Poses are ``(x, y, theta)``; a step adds ``dx`` to all three (the angle is
# unbounded, the residual wraps it), so the Jacobians below are the plain derivatives.


def wrap_angle(theta: torch.Tensor) -> torch.Tensor:
    """Angles ``[...]`` mapped to ``[-pi, pi)``."""
    return theta - 2.0 * math.pi * torch.floor((theta + math.pi) / (2.0 * math.pi))


def _rot_t(theta: torch.Tensor) -> torch.Tensor:
    """``R(theta)^T`` ``[M, 2, 2]`` of angles ``[M]``."""
    c, s = torch.cos(theta), torch.sin(theta)
    return torch.stack([torch.stack([c, s], -1), torch.stack([-s, c], -1)], -2)


def edge_residuals2d(
    poses: torch.Tensor,
    edge_i: torch.Tensor,
    edge_j: torch.Tensor,
    measurements: torch.Tensor,
    sqrt_info: torch.Tensor,
    jacobians: bool = False,
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
    """Whitened residuals ``r [M, 3]`` and, optionally, ``dr/dx_i, dr/dx_j [M, 3, 3]``.

    Args:
        poses: ``[N, 3]`` (x, y, theta). edge_i, edge_j: ``[M]`` int64.
        measurements: ``[M, 3]``. sqrt_info: ``[M, 3, 3]`` upper factors ``U``.
    """
    pi, ti = poses[edge_i, :2], poses[edge_i, 2]
    pj, tj = poses[edge_j, :2], poses[edge_j, 2]
    pz, tz = measurements[:, :2], measurements[:, 2]
    rit = _rot_t(ti)
    q = (rit @ (pj - pi)[:, :, None])[:, :, 0]
    rzt = _rot_t(tz)
    et = (rzt @ (q - pz)[:, :, None])[:, :, 0]
    e = torch.cat([et, wrap_angle(tj - ti - tz)[:, None]], -1)
    r = (sqrt_info @ e[:, :, None])[:, :, 0]
    if not jacobians:
        return r, None, None
    m = e.shape[0]
    jj = torch.zeros(m, 3, 3, dtype=poses.dtype, device=poses.device)
    jj[:, :2, :2] = rzt @ rit
    jj[:, 2, 2] = 1.0
    ji = -jj
    # d(R_i^T (p_j - p_i)) / d theta_i = (q_y, -q_x)
    dq = torch.stack([q[:, 1], -q[:, 0]], -1)
    ji[:, :2, 2] = (rzt @ dq[:, :, None])[:, :, 0]
    return r, sqrt_info @ ji, sqrt_info @ jj


def retract2d(poses: torch.Tensor, free: torch.Tensor, dx: torch.Tensor) -> torch.Tensor:
    """Apply steps ``dx [F, 3]`` to the nodes ``free [F]`` of ``poses [N, 3]`` (new tensor)."""
    out = poses.clone()
    out[free] = poses[free] + dx
    return out
