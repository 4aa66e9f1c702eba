"""What the SLAM sees of a dataset: images, depth, intrinsics, optional masks; never ground-truth poses.

:class:`SLAMView` wraps any :class:`slc2.data.RGBDDataset` and returns frames with ``pose=None``; the only
exception is frame 0 under ``align_first_gt`` (the run then starts in the ground-truth frame). The GT-leak
test runs the whole system on a dataset whose every GT access raises.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..data.frame import Frame


class SLAMView:
    """A GT-free view of a dataset.

    Args:
        dataset: the sequence (anything with ``__len__``, ``__getitem__`` -> Frame, ``K``, ``size``, ``info``).
        align_first_gt: expose frame 0's ground-truth pose (and only it).
    """

    def __init__(self, dataset, align_first_gt: bool = False) -> None:
        self._ds = dataset
        self.align_first_gt = bool(align_first_gt)

    def __len__(self) -> int:
        return len(self._ds)

    @property
    def K(self) -> np.ndarray:
        return self._ds.K

    @property
    def size(self) -> tuple[int, int]:
        return self._ds.size

    @property
    def class_names(self) -> list[str]:
        return list(self._ds.info.class_names)

    @property
    def bounds(self) -> np.ndarray | None:
        return self._ds.info.bounds

    def timestamps(self) -> np.ndarray:
        return self._ds.timestamps()

    def source_index(self, i: int) -> int:
        return self._ds.source_index(i)

    def first_pose(self) -> np.ndarray | None:
        """Frame 0's GT pose under ``align_first_gt``, else None."""
        if not self.align_first_gt:
            return None
        pose = self._ds[0].pose
        if pose is None or not np.isfinite(np.asarray(pose, np.float64)).all():
            return None
        return np.asarray(pose, np.float64)

    def __getitem__(self, i: int) -> Frame:
        f = self._ds[i]
        # A new Frame from the sensor fields only: the GT pose is never even read.
        return Frame(index=f.index, timestamp=f.timestamp, rgb=f.rgb, depth=f.depth, K=f.K,
                     semantics=f.semantics, pose=None, source_index=f.source_index)


@dataclass
class FrameTensors:
    """One frame as tensors for the SLAM.

    Attributes:
        rgb: ``[H, W, 3]`` float32 in [0, 1]. depth: ``[H, W]`` float32 metres (0 invalid).
        labels: ``[H, W]`` int64 (-1 unknown) or None. K: ``[3, 3]`` float32.
    """

    index: int
    rgb: torch.Tensor
    depth: torch.Tensor
    labels: torch.Tensor | None
    K: torch.Tensor


class FrameError(ValueError):
    """A frame the SLAM cannot use (names the frame and the reason)."""


def to_tensors(frame, device: str = "cpu", far: float = 1e3) -> FrameTensors:
    """Validate a :class:`slc2.data.Frame` once and convert it (the kernels do not re-check per call).

    Depth beyond ``far`` (the sampling range) is set invalid, as Co-SLAM does: no sample can reach it, so it
    would only bias the depth and free-space terms."""
    depth = np.asarray(frame.depth, np.float32)
    if not np.isfinite(depth).all() or (depth < 0).any():
        raise FrameError(f"frame {frame.index}: depth has NaN, inf or negative values")
    beyond = depth > far
    if beyond.any() and not ((depth > 0) & ~beyond).any():
        # every reading is too far: depth in other units than the dataset's depth_scale says, most likely
        raise FrameError(f"frame {frame.index}: no valid depth within {far:g} m: its readings lie at "
                         f"{float(depth[beyond].min()):.4g}-{float(depth.max()):.4g} m (median "
                         f"{float(np.median(depth[beyond])):.4g} m); is the dataset's depth_scale right?")
    depth = np.where(beyond, np.float32(0.0), depth)
    if not (depth > 0).any():
        raise FrameError(f"frame {frame.index}: no valid depth (within {far:g} m)")
    rgb = torch.from_numpy(np.asarray(frame.rgb, np.float32) / 255.0)
    labels = None
    if frame.semantics is not None:
        labels = torch.from_numpy(np.asarray(frame.semantics, np.int64))
    return FrameTensors(
        index=int(frame.index),
        rgb=rgb.to(device),
        depth=torch.from_numpy(depth).to(device),
        labels=None if labels is None else labels.to(device),
        K=torch.as_tensor(np.asarray(frame.K), dtype=torch.float32, device=device),
    )
