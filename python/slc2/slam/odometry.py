"""Frame-to-frame RGB-D odometry as the tracking's initial guess (``tracking.init: odometry``).

Tracking by inverse rendering starts from a guess and descends the map's loss; the constant-velocity guess
(Co-SLAM's) is as good as the last two poses, and where the map does not hold what the camera sees yet (a
doorway into a new room, a turn towards walls seen only from behind) the descent has little to pull it back.
Dense RGB-D odometry between the previous frame and this one (Steinbruecker et al., ICCV Workshops 2011;
the photometric + geometric "hybrid" term of Park et al., ICCV 2017, as Open3D implements it) needs no map, so it
holds exactly there: on the multi-room scenario's frames 600-1000 its 10-frame relative error is 0.2-2.9 cm
against the map-based tracker's 2-37 cm (issue 27, history/drift.md). Only images and depth are read.
"""

from __future__ import annotations

import numpy as np
import torch

from .frames import FrameTensors

#: Gauss-Newton iterations per pyramid level, coarse to fine (the default of Open3D's tensor odometry; its
#: legacy one, used here, runs 20 / 10 / 5: on the multi-room scenario 10 / 5 / 3 is as accurate).
PYRAMID_ITERS = (10, 5, 3)
#: The coarsest pyramid level keeps at least this many pixels across: a 20-pixel-wide level of an 80-pixel
#: image misleads the finer ones (80 x 60 test scene: ATE 3.1 cm with three levels, 1.3 cm with two).
MIN_LEVEL_WIDTH = 40


def pyramid_iters(width: int) -> tuple[int, ...]:
    """The iterations per level for an image ``width`` pixels wide: as many levels of :data:`PYRAMID_ITERS`
    (each half the size of the one below) as keep the coarsest at least :data:`MIN_LEVEL_WIDTH` wide, at least
    one."""
    levels = 1
    while levels < len(PYRAMID_ITERS) and width >> levels >= MIN_LEVEL_WIDTH:
        levels += 1
    return PYRAMID_ITERS[:levels]


def _rgbd(frame: FrameTensors, depth_max: float):
    import open3d as o3d

    rgb = (frame.rgb.detach().cpu().numpy().clip(0, 1) * 255).round().astype(np.uint8)
    depth = frame.depth.detach().cpu().numpy().astype(np.float32)
    return o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(np.ascontiguousarray(rgb)), o3d.geometry.Image(np.ascontiguousarray(depth)),
        depth_scale=1.0, depth_trunc=depth_max, convert_rgb_to_intensity=True)


def relative_motion(prev: FrameTensors, cur: FrameTensors, depth_max: float = 4.5,
                    max_depth_diff: float = 0.03) -> torch.Tensor | None:
    """The motion ``T [4, 4]`` (float32) from ``prev``'s camera to ``cur``'s (``c2w_cur = c2w_prev @ T``) by
    dense RGB-D odometry (Open3D's hybrid photometric + geometric term over an image pyramid,
    :func:`pyramid_iters`); None where it fails (too few correspondences, a non-finite result).

    Args:
        prev, cur: consecutive frames with the same intrinsics ``cur.K``.
        depth_max: depth beyond this (m) is not used (a Kinect-class sensor's error grows with the square of depth).
        max_depth_diff: correspondences whose depths differ by more than this (m) are rejected.
    """
    import open3d as o3d

    h, w = cur.depth.shape
    K = cur.K.detach().cpu().double().numpy()
    intr = o3d.camera.PinholeCameraIntrinsic(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    levels = o3d.utility.IntVector(list(pyramid_iters(w)))
    opt = o3d.pipelines.odometry.OdometryOption(levels, max_depth_diff, 0.0, depth_max)
    # Open3D's parallel reductions sum in another order on every call (results 1e-7 apart); on one thread the
    # result is the same each time, so a run, and a resumed run, is reproducible bit for bit. (Its tensor
    # odometry, 4x faster, differs between calls even on one thread.)
    threads = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(1)
    try:
        # Open3D aligns source to target: T maps the current camera's points into the previous camera's frame.
        ok, T, info = o3d.pipelines.odometry.compute_rgbd_odometry(
            _rgbd(cur, depth_max), _rgbd(prev, depth_max), intr, np.eye(4),
            o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm(), opt)
    finally:
        o3d.utility.set_max_threads(threads)
    # Without correspondences Open3D reports success with the identity and a zero information matrix.
    if not ok or not np.isfinite(T).all() or not np.linalg.eigvalsh(np.asarray(info)).min() > 0:
        return None
    return torch.as_tensor(T, dtype=torch.float32)
