"""Batched SO(3) / SE(3) helpers in torch (differentiable, small-angle safe).

The quaternion <-> matrix conversions are written here once; :mod:`slc2.geometry.se3` gives numpy arrays
the same functions (for I/O). This module is for tensors inside optimisers. Conventions (see :mod:`slc2.geometry`): quaternions ``(x, y, z, w)``; a 7-vector
pose is ``(tx, ty, tz, qx, qy, qz, qw)``; twists are ``(rho, phi)`` with the translation part first, as in
g2o information matrices and PyPose's ``se3``.

Every function takes arbitrary leading batch dimensions ``[...]``.
"""

from __future__ import annotations

import torch

# Below this angle (radians) the Taylor expansions are used: their truncation error is ~theta^4 there.
_SMALL = 1e-4


def skew(v: torch.Tensor) -> torch.Tensor:
    """Cross-product matrices ``[..., 3, 3]`` of vectors ``[..., 3]``: ``skew(a) @ b == a x b``."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(v.shape[:-1] + (3, 3))


def quat_normalize(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternions ``[..., 4]``; raises ``ValueError`` on a zero or non-finite quaternion."""
    n = q.norm(dim=-1, keepdim=True)
    if not bool(torch.isfinite(n).all()) or bool((n < 1e-12).any()):
        raise ValueError("quat_normalize: zero-norm or non-finite quaternion")
    return q / n


def quat_conj(q: torch.Tensor) -> torch.Tensor:
    """Conjugate (the inverse of a unit quaternion) ``[..., 4]``."""
    return torch.cat([-q[..., :3], q[..., 3:]], dim=-1)


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``a (x) b`` of quaternions ``[..., 4]`` (the rotation ``R(a) R(b)``)."""
    av, aw = a[..., :3], a[..., 3:]
    bv, bw = b[..., :3], b[..., 3:]
    v = aw * bv + bw * av + torch.linalg.cross(av, bv, dim=-1)
    w = aw * bw - (av * bv).sum(-1, keepdim=True)
    return torch.cat([v, w], dim=-1)


def quat_rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate vectors ``[..., 3]`` by unit quaternions ``[..., 4]``: ``R(q) v``."""
    u, w = q[..., :3], q[..., 3:]
    t = 2.0 * torch.linalg.cross(u, v, dim=-1)
    return v + w * t + torch.linalg.cross(u, t, dim=-1)


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternions ``[..., 4]`` (x, y, z, w) to rotation matrices ``[..., 3, 3]``."""
    x, y, z, w = q.unbind(-1)
    r = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    )
    return r.reshape(q.shape[:-1] + (3, 3))


def rotmat_to_quat(r: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``[..., 3, 3]`` to unit quaternions ``[..., 4]`` with ``w >= 0``.

    Shepperd's method, vectorised: each of the four candidate formulas is evaluated and the one with the
    largest pivot is kept, so it is stable near 180 degrees.
    """
    m = r
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    piv = torch.stack([tr, m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]], dim=-1)
    s0 = 2.0 * torch.sqrt((tr + 1.0).clamp_min(1e-300))
    s1 = 2.0 * torch.sqrt((1.0 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2]).clamp_min(1e-300))
    s2 = 2.0 * torch.sqrt((1.0 + m[..., 1, 1] - m[..., 0, 0] - m[..., 2, 2]).clamp_min(1e-300))
    s3 = 2.0 * torch.sqrt((1.0 + m[..., 2, 2] - m[..., 0, 0] - m[..., 1, 1]).clamp_min(1e-300))
    cands = torch.stack(
        [
            torch.stack([(m[..., 2, 1] - m[..., 1, 2]) / s0, (m[..., 0, 2] - m[..., 2, 0]) / s0,
                         (m[..., 1, 0] - m[..., 0, 1]) / s0, 0.25 * s0], -1),
            torch.stack([0.25 * s1, (m[..., 0, 1] + m[..., 1, 0]) / s1, (m[..., 0, 2] + m[..., 2, 0]) / s1,
                         (m[..., 2, 1] - m[..., 1, 2]) / s1], -1),
            torch.stack([(m[..., 0, 1] + m[..., 1, 0]) / s2, 0.25 * s2, (m[..., 1, 2] + m[..., 2, 1]) / s2,
                         (m[..., 0, 2] - m[..., 2, 0]) / s2], -1),
            torch.stack([(m[..., 0, 2] + m[..., 2, 0]) / s3, (m[..., 1, 2] + m[..., 2, 1]) / s3, 0.25 * s3,
                         (m[..., 1, 0] - m[..., 0, 1]) / s3], -1),
        ],
        dim=-2,
    )
    k = piv.argmax(-1)
    q = torch.gather(cands, -2, k[..., None, None].expand(k.shape + (1, 4))).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., 3:] < 0, -q, q)


def quat_exp(phi: torch.Tensor) -> torch.Tensor:
    """Rotation vectors ``[..., 3]`` (axis * angle) to unit quaternions ``[..., 4]``."""
    th2 = (phi * phi).sum(-1, keepdim=True)
    th = torch.sqrt(th2.clamp_min(_SMALL**2))
    small = th2 < _SMALL**2
    # sin(th/2)/th and cos(th/2), with their Taylor series near zero.
    k = torch.where(small, 0.5 - th2 / 48.0, torch.sin(0.5 * th) / th)
    w = torch.where(small, 1.0 - th2 / 8.0, torch.cos(0.5 * th))
    return torch.cat([k * phi, w], dim=-1)


def quat_log(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternions ``[..., 4]`` to rotation vectors ``[..., 3]`` with angle in ``[0, pi]``."""
    q = torch.where(q[..., 3:] < 0, -q, q)
    v, w = q[..., :3], q[..., 3:]
    n2 = (v * v).sum(-1, keepdim=True)
    n = torch.sqrt(n2.clamp_min(_SMALL**2))
    small = n2 < _SMALL**2
    # angle = 2 atan2(|v|, w); factor = angle / |v|, -> 2 / w (1 - |v|^2 / (3 w^2)) near zero.
    f = torch.where(small, 2.0 / w * (1.0 - n2 / (3.0 * w * w)), 2.0 * torch.atan2(n, w) / n)
    return f * v


def so3_exp(phi: torch.Tensor) -> torch.Tensor:
    """Rotation vectors ``[..., 3]`` to rotation matrices ``[..., 3, 3]``."""
    return quat_to_rotmat(quat_exp(phi))


def so3_log(r: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``[..., 3, 3]`` to rotation vectors ``[..., 3]``."""
    return quat_log(rotmat_to_quat(r))


def so3_left_jacobian(phi: torch.Tensor) -> torch.Tensor:
    """Left Jacobian ``V(phi)`` ``[..., 3, 3]`` of SO(3): ``t = V(phi) rho`` maps a twist to a translation."""
    th2 = (phi * phi).sum(-1)[..., None, None]
    th = torch.sqrt(th2.clamp_min(_SMALL**2))
    small = th2 < _SMALL**2
    a = torch.where(small, 0.5 - th2 / 24.0, (1.0 - torch.cos(th)) / th2.clamp_min(_SMALL**2))
    b = torch.where(small, 1.0 / 6.0 - th2 / 120.0, (th - torch.sin(th)) / (th2 * th).clamp_min(_SMALL**3))
    k = skew(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device).expand(k.shape)
    return eye + a * k + b * (k @ k)


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """Twists ``[..., 6]`` (rho, phi) to 7-vector poses ``[..., 7]``."""
    rho, phi = xi[..., :3], xi[..., 3:]
    t = (so3_left_jacobian(phi) @ rho[..., None])[..., 0]
    return torch.cat([t, quat_exp(phi)], dim=-1)


def se3_log(pose: torch.Tensor) -> torch.Tensor:
    """7-vector poses ``[..., 7]`` to twists ``[..., 6]`` (rho, phi)."""
    phi = quat_log(pose[..., 3:])
    rho = torch.linalg.solve(so3_left_jacobian(phi), pose[..., :3, None])[..., 0]
    return torch.cat([rho, phi], dim=-1)


def log_to_quat_error(xi: torch.Tensor) -> torch.Tensor:
    """The quaternion-form error ``[t ; 2 sin(theta/2) a]`` ``[..., 6]`` of the pose ``Exp(xi)``, xi ``[..., 6]``.

    This is the pose-graph residual of :mod:`slc2.ops.posegraph` written as a smooth function of the
    ``Log`` coordinates, so that optimisers working in ``se3`` (PyPose) minimise the same cost.
    """
    rho, phi = xi[..., :3], xi[..., 3:]
    t = (so3_left_jacobian(phi) @ rho[..., None])[..., 0]
    q = quat_exp(phi)
    q = torch.where(q[..., 3:] < 0, -q, q)  # |phi| > pi: the same rotation with theta in [0, pi]
    return torch.cat([t, 2.0 * q[..., :3]], dim=-1)


def pose7_to_matrix(pose: torch.Tensor) -> torch.Tensor:
    """7-vector poses ``[..., 7]`` to 4x4 matrices ``[..., 4, 4]``."""
    out = torch.zeros(pose.shape[:-1] + (4, 4), dtype=pose.dtype, device=pose.device)
    out[..., :3, :3] = quat_to_rotmat(pose[..., 3:])
    out[..., :3, 3] = pose[..., :3]
    out[..., 3, 3] = 1.0
    return out


def matrix_to_pose7(m: torch.Tensor) -> torch.Tensor:
    """4x4 (or 3x4) rigid poses ``[..., 4, 4]`` to 7-vectors ``[..., 7]`` (w >= 0)."""
    return torch.cat([m[..., :3, 3], rotmat_to_quat(m[..., :3, :3])], dim=-1)


def pose7_compose(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a * b`` of 7-vector poses ``[..., 7]``."""
    return torch.cat([a[..., :3] + quat_rotate(a[..., 3:], b[..., :3]), quat_mul(a[..., 3:], b[..., 3:])], -1)


def pose7_inverse(a: torch.Tensor) -> torch.Tensor:
    """Inverse of 7-vector poses ``[..., 7]`` (unit quaternions)."""
    qc = quat_conj(a[..., 3:])
    return torch.cat([-quat_rotate(qc, a[..., :3]), qc], dim=-1)


def se3_exp_matrix(xi: torch.Tensor) -> torch.Tensor:
    """Twists ``[..., 6]`` (rho, phi) to homogeneous matrices ``[..., 4, 4]`` (``Exp`` of SE(3)).

    Closed form: ``R = I + a K + b K^2``, ``t = (I + b K + c K^2) rho`` with ``K = skew(phi)``,
    ``a = sin(th)/th``, ``b = (1 - cos(th))/th^2``, ``c = (th - sin(th))/th^3`` (Taylor series near 0). Written
    with few ops because tracking calls it every iteration. The SLAM perturbs a pose on the right,
    ``c2w = c2w0 @ se3_exp_matrix(xi)``, so ``xi`` is a motion in the camera frame (metres, radians).
    """
    rho, phi = xi[..., :3], xi[..., 3:]
    th2 = (phi * phi).sum(-1, keepdim=True)[..., None]
    small = th2 < _SMALL**2
    th2s = th2.clamp_min(_SMALL**2)
    th = th2s.sqrt()
    sin, cos = torch.sin(th), torch.cos(th)
    a = torch.where(small, 1.0 - th2 / 6.0, sin / th)
    b = torch.where(small, 0.5 - th2 / 24.0, (1.0 - cos) / th2s)
    c = torch.where(small, 1.0 / 6.0 - th2 / 120.0, (th - sin) / (th2s * th))
    k = skew(phi)
    k2 = k @ k
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device)
    rot = eye + a * k + b * k2
    t = (eye + b * k + c * k2) @ rho[..., None]
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=xi.dtype, device=xi.device).expand(xi.shape[:-1] + (1, 4))
    return torch.cat([torch.cat([rot, t], dim=-1), bottom], dim=-2)
