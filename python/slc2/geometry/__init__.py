"""Geometry conventions, written once and used everywhere in slc2.

* Poses are camera-to-world 4x4 matrices (``c2w``), metres: ``x_world = c2w[:3, :3] @ x_cam + c2w[:3, 3]``.
* Camera axes follow OpenCV: x right, y down, z forward. Datasets in other conventions (e.g. OpenGL's
  y up / z backward) are converted in their reader, never downstream.
* Quaternions are stored ``(x, y, z, w)`` as g2o, Eigen and TUM files do; ``w >= 0`` on output.
* A ray direction in the camera frame has ``z = 1``, so the ray parameter ``t`` is z-depth.
* Scene points enter the hash grid normalised to ``[0, 1]^3`` by the scene bounds.
"""

from .se3 import (
    invert_pose,
    pose_from_tq,
    pose_to_tq,
    quat_to_rotmat,
    rotmat_to_quat,
    rotation_angle_deg,
)

__all__ = [
    "invert_pose",
    "pose_from_tq",
    "pose_to_tq",
    "quat_to_rotmat",
    "rotmat_to_quat",
    "rotation_angle_deg",
]
