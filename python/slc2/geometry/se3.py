"""Rigid transforms in numpy: quaternions (x, y, z, w), rotation matrices and 4x4 poses.

Batched: every function takes ``[..., 4]`` quaternions / ``[..., 3, 3]`` rotations / ``[..., 4, 4]`` poses.
"""

from __future__ import annotations

import numpy as np


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Unit quaternions ``[..., 4]`` (x, y, z, w) to rotation matrices ``[..., 3, 3]``.

    The quaternion is normalised first; a zero quaternion raises ``ValueError``. The formula is
    :func:`slc2.geometry.lie.quat_to_rotmat`'s (one home), evaluated in float64.
    """
    from . import lie

    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < 1e-12) or not np.all(np.isfinite(n)):
        raise ValueError("quat_to_rotmat: zero-norm or non-finite quaternion")
    return _numpy(lie.quat_to_rotmat, q / n)


def rotmat_to_quat(r: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` to unit quaternions ``[..., 4]`` (x, y, z, w) with ``w >= 0``.

    Shepperd's largest-pivot branch, stable near 180 degrees: :func:`slc2.geometry.lie.rotmat_to_quat`
    (one home), evaluated in float64.
    """
    from . import lie

    return _numpy(lie.rotmat_to_quat, np.asarray(r, dtype=np.float64))


def _numpy(fn, x: np.ndarray) -> np.ndarray:
    """``fn`` (a torch function of :mod:`slc2.geometry.lie`) on a float64 numpy array, as a numpy array."""
    import torch

    with torch.no_grad():
        return fn(torch.from_numpy(np.ascontiguousarray(x))).numpy()  # fn returns a new tensor: no aliasing


def pose_from_tq(t: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Translation ``[..., 3]`` and quaternion ``[..., 4]`` (x, y, z, w) to a pose ``[..., 4, 4]``."""
    t = np.asarray(t, dtype=np.float64)
    rot = quat_to_rotmat(q)
    out = np.zeros(rot.shape[:-2] + (4, 4))
    out[..., :3, :3] = rot
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def pose_to_tq(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A pose ``[..., 4, 4]`` (or ``[..., 3, 4]``) to translation ``[..., 3]`` and quaternion ``[..., 4]``."""
    pose = np.asarray(pose, dtype=np.float64)
    return pose[..., :3, 3].copy(), rotmat_to_quat(pose[..., :3, :3])


def invert_pose(pose: np.ndarray) -> np.ndarray:
    """Inverse of rigid poses ``[..., 4, 4]`` (transpose the rotation; no general matrix inverse)."""
    pose = np.asarray(pose, dtype=np.float64)
    rt = np.swapaxes(pose[..., :3, :3], -1, -2)
    out = np.zeros(pose.shape[:-2] + (4, 4))
    out[..., :3, :3] = rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, pose[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def rotation_angle_deg(r: np.ndarray) -> np.ndarray:
    """Angle (degrees) of rotations ``[..., 3, 3]``: ``atan2(sin, cos)`` with ``cos = (tr R - 1) / 2`` and
    ``sin = |vee(R - R^T)| / 2``. Unlike ``arccos`` of the trace alone it stays accurate for small angles and
    for matrices slightly off SO(3) (float32 poses, 7-Scenes' printed ground truth), where a trace above 3
    would be clipped and a 1-degree rotation read as 0."""
    r = np.asarray(r, dtype=np.float64)
    c = (np.trace(r, axis1=-2, axis2=-1) - 1.0) / 2.0
    v = np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1)
    return np.degrees(np.arctan2(np.linalg.norm(v, axis=-1) / 2.0, c))
