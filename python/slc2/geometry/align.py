"""Aligning poses: the closed-form least-squares similarity (Umeyama, "Least-squares estimation of
transformation parameters between two point patterns", TPAMI 1991; Horn's method for the rigid case),
projection onto SO(3), and applying a similarity to poses. Poses are camera-to-world ``[N, 4, 4]`` float64.
"""

from __future__ import annotations

import numpy as np

__all__ = ["apply_sim3", "project_to_so3", "umeyama"]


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
