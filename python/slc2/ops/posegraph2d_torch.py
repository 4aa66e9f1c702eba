"""SE(2) pose-graph residuals in torch (g2o's ``EDGE_SE2`` error), the planar twin of
:func:`slc2.ops.posegraph_torch.edge_residuals`.

For an edge ``i -> j`` with measurement ``z = (p_z, theta_z)`` and information ``Omega = U^T U``::

    e = [ R(theta_z)^T (R(theta_i)^T (p_j - p_i) - p_z) ; wrap(theta_j - theta_i - theta_z) ],   r = U e

``wrap`` maps to ``[-pi, pi)``. Poses are ``(x, y, theta)``; a step adds ``dx`` to all three (the angle is
unbounded, the residual wraps it), so the Jacobians below are the plain derivatives.
"""

from __future__ import annotations

import math

import torch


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
