"""The classical baseline a CPU user reaches for: Open3D's tensor frame-to-model dense SLAM.

A TSDF voxel-block grid (Newcombe et al., KinectFusion, ISMAR 2011; Open3D's ``t.pipelines.slam``, Zhou et
al. 2018): each frame is tracked by point-to-plane ICP against the depth raycast from the model at the last
pose, then integrated. It sees what the SLAM sees (colour, depth, intrinsics), never a GT pose, and starts at
the identity, so its trajectory is compared with ours after the same SE(3) alignment.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

__all__ = ["DEPTH_SCALE", "Open3DSLAMOptions", "Open3DSLAMResult", "rgbd_images", "track_frame_to_model"]

DEPTH_SCALE = 1000.0  # depth units per metre handed to Open3D


def rgbd_images(depth: np.ndarray, rgb: np.ndarray):
    """Open3D tensor images ``(depth, color)`` of a frame: depth ``float [H, W]`` metres as uint16 in
    :data:`DEPTH_SCALE` units, colour ``uint8 [H, W, 3]``."""
    import open3d as o3d
    import open3d.core as o3c

    # Millimetres in uint16 with uint8 colour, as Open3D's example reads Kinect files (the integration
    # kernel takes (uint16, uint8) or (float, float) only).
    mm = np.clip(np.rint(np.asarray(depth, np.float64) * DEPTH_SCALE), 0, 65535).astype(np.uint16)
    return o3d.t.geometry.Image(o3c.Tensor(mm)), o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(rgb)))


@dataclass(frozen=True)
class Open3DSLAMOptions:
    """Open3D's dense-SLAM example settings, with the voxel size of issue 13's measurement.

    Attributes:
        voxel_size: TSDF voxel edge (m).
        block_resolution: voxels per block edge.
        block_count: blocks allocated up front (the hash map grows past it when needed).
        depth_max: depth beyond this (m) is neither tracked nor integrated.
        depth_min: the raycast's near plane (m).
        odometry_distance: ICP correspondence distance (m).
        trunc_multiplier: TSDF truncation in voxels.
    """

    voxel_size: float = 0.01
    block_resolution: int = 16
    block_count: int = 40000
    depth_max: float = 3.0
    depth_min: float = 0.1
    odometry_distance: float = 0.07
    trunc_multiplier: float = 8.0


@dataclass
class Open3DSLAMResult:
    """``poses``: ``float64 [N, 4, 4]`` c2w (frame 0 at identity); ``seconds``: wall time of tracking and
    integration; ``read_seconds``: decoding the frames (``slc2 run``'s fps counts both, so compare with
    ``N / (seconds + read_seconds)``); ``failures``: frames whose ICP raised (their pose is the previous one)."""

    poses: np.ndarray
    seconds: float
    read_seconds: float
    failures: list[int]


def track_frame_to_model(frames, K: np.ndarray, options: Open3DSLAMOptions = Open3DSLAMOptions(),
                         progress=None) -> Open3DSLAMResult:
    """Run Open3D's frame-to-model SLAM over ``frames`` (an iterable of :class:`slc2.data.Frame`).

    Args:
        frames: frames with ``rgb`` ``uint8 [H, W, 3]`` and ``depth`` ``float32 [H, W]`` metres (0 invalid),
            all of one size.
        K: ``[3, 3]`` intrinsics of those frames.
        options: see :class:`Open3DSLAMOptions`.
        progress: optional ``callable(i)`` after each frame.
    """
    import open3d as o3d
    import open3d.core as o3c

    dev = o3c.Device("CPU:0")
    intr = o3c.Tensor(np.asarray(K, np.float64))
    T = o3c.Tensor(np.eye(4))
    model = o3d.t.pipelines.slam.Model(options.voxel_size, options.block_resolution, options.block_count, T, dev)
    poses, failures = [], []
    inp = ray = None
    seconds = read_seconds = 0.0
    it = iter(frames)
    i = 0
    while True:
        t0 = time.perf_counter()
        try:
            f = next(it)
        except StopIteration:
            break
        depth, color = rgbd_images(f.depth, f.rgb)
        t1 = time.perf_counter()
        read_seconds += t1 - t0
        if inp is None:
            h, w = f.depth.shape
            inp = o3d.t.pipelines.slam.Frame(h, w, intr, dev)
            ray = o3d.t.pipelines.slam.Frame(h, w, intr, dev)
        inp.set_data_from_image("depth", depth)
        inp.set_data_from_image("color", color)
        if i > 0:
            try:
                res = model.track_frame_to_model(inp, ray, DEPTH_SCALE, options.depth_max, options.odometry_distance)
                T = T @ res.transformation
            except RuntimeError:  # too few correspondences: keep the last pose, as the example would crash
                failures.append(i)
        poses.append(T.cpu().numpy().copy())
        model.update_frame_pose(i, T)
        model.integrate(inp, DEPTH_SCALE, options.depth_max, options.trunc_multiplier)
        model.synthesize_model_frame(ray, DEPTH_SCALE, options.depth_min, options.depth_max, options.trunc_multiplier,
                                     False)
        seconds += time.perf_counter() - t1
        if progress is not None:
            progress(i)
        i += 1
    return Open3DSLAMResult(np.asarray(poses, np.float64).reshape(-1, 4, 4), seconds, read_seconds, failures)
