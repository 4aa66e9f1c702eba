"""A fused loop-edge target (``loop.edge_target: fused``): the place's keyframes in a TSDF, cut to the query's view.

One raw Kinect frame is a noisy ICP target. The keyframes around the place frame fused into a TSDF under their
estimated poses (KinectFusion, Newcombe et al., ISMAR 2011; Open3D's ``t.geometry.VoxelBlockGrid``) give a
denoised surface; its zero-crossing points inside the query's view frustum are the target. On 7-Scenes that
edge is closer to the ground truth offline (2.7 against 3.3 cm for the raw frame with the same ICP), but in the
SLAM it did not lower ATE and costs ~1.5 s a hypothesis, so it is not the default (benchmarks/history/loop-closure.md,
"Loop closure", fifth session).

Open3D's raycast is not used: its range-map buffer is process state, and consecutive identical calls return
different pixels, which would break the bit-exact resume. The extracted surface points are sorted, so the
result does not depend on the hash map's order.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ..geometry.camera import project_points, transform_points

__all__ = ["fuse_window", "fused_surface"]


def fuse_window(frames: Sequence[int], place: int, query_frame: int, window: int, exclude_recent: int) -> list[int]:
    """Positions in ``frames`` (the keyframes' frame indices, increasing) to fuse for a loop edge: within
    ``window`` keyframes of position ``place`` and at least ``exclude_recent`` frames before ``query_frame``
    (the place's visit, not the query's own approach to it); ``place`` itself always."""
    last = query_frame - exclude_recent
    lo, hi = max(0, place - window), min(len(frames) - 1, place + window)
    return [k for k in range(lo, hi + 1) if k == place or frames[k] <= last]


def fused_surface(depths: Sequence[np.ndarray], poses: np.ndarray, K: np.ndarray, view_pose: np.ndarray,
                  voxel: float = 0.01, trunc_voxels: float = 8.0, depth_max: float = 3.0,
                  min_views: int = 2) -> np.ndarray:
    """Surface points ``float64 [M, 3]`` of a TSDF fused from ``depths``, in the camera frame of ``view_pose``,
    those that project into its image (same ``K`` and size) with depth in ``(0, depth_max]``.

    Args:
        depths: ``N`` depth images ``float [H, W]`` in metres (0 invalid), all of one size.
        poses: ``[N, 4, 4]`` their camera-to-world poses (OpenCV axes).
        K: ``[3, 3]`` intrinsics of the images (pixel centres at integer coordinates).
        view_pose: ``[4, 4]`` camera-to-world pose whose frustum cuts the surface.
        voxel: TSDF voxel edge (m). trunc_voxels: truncation in voxels. depth_max: depth beyond this (m) is
            neither fused nor kept. min_views: voxels seen by fewer of the images are not surface (2: a
            surface needs two views, so one image's noise alone is not kept; one image gives no points).
    """
    import open3d as o3d
    import open3d.core as o3c

    poses = np.asarray(poses, np.float64)
    if len(depths) == 0 or poses.shape != (len(depths), 4, 4):
        raise ValueError(f"fused_surface: {len(depths)} depth images but poses of shape {poses.shape}")
    h, w = np.asarray(depths[0]).shape
    K = np.asarray(K, np.float64)
    # Open3D's integration reads the pixel a voxel projects into by truncation; slc2 (OpenCV) puts pixel
    # centres at integers, so the principal point moves by half a pixel (else the surface sits ~1 cm off at
    # 80x60: tests/test_loop_units.py fuses an analytic box).
    k_fuse = K.copy()
    k_fuse[:2, 2] += 0.5
    dev = o3c.Device("CPU:0")
    intr = o3c.Tensor(k_fuse)
    # Blocks of 16^3 voxels; a window of keyframes touches a few hundred at 1 cm and the map grows past this.
    vbg = o3d.t.geometry.VoxelBlockGrid(("tsdf", "weight"), (o3c.float32, o3c.float32), ((1), (1)), voxel, 16,
                                        2000, dev)
    for d, pose in zip(depths, poses):
        d = np.asarray(d, np.float32)
        if d.shape != (h, w):
            raise ValueError(f"fused_surface: depth images of shapes {(h, w)} and {d.shape}")
        img = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(d)))
        ext = o3c.Tensor(np.linalg.inv(pose))
        blocks = vbg.compute_unique_block_coordinates(img, intr, ext, 1.0, depth_max, trunc_voxels)
        vbg.integrate(blocks, img, intr, ext, 1.0, depth_max, trunc_voxels)
    # A voxel's weight counts the images that saw it; Open3D keeps weights above the threshold.
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):  # its buffer-growth notes
        try:
            world = vbg.extract_point_cloud(min_views - 0.5).point.positions.numpy().astype(np.float64)
        except RuntimeError:  # Open3D raises instead of returning an empty cloud when no voxel qualifies
            return np.zeros((0, 3))
    world = world[np.lexsort(world.T[::-1])]
    cam = transform_points(world, np.linalg.inv(np.asarray(view_pose, np.float64)))
    uv, z = project_points(cam, K)
    keep = ((z > 0) & (z <= depth_max) & (uv[:, 0] > -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] > -0.5)
            & (uv[:, 1] < h - 0.5))
    return cam[keep]
