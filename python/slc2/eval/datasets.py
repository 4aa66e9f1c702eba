"""What the evaluation needs from a dataset folder, read through :func:`slc2.data.open_dataset`:
the ground-truth trajectory, the cameras (for mesh culling) and the keyframes of the loop protocol."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ..data.trajectory import Trajectory


@dataclass
class Camera:
    """A pinhole camera: ``K [3, 3]``, ``c2w [4, 4]`` and image ``(height, width)``."""

    K: np.ndarray
    c2w: np.ndarray
    size: tuple[int, int]


def dataset_trajectory(path: str | Path) -> Trajectory:
    """The ground-truth trajectory of a dataset (timestamps as its reader defines them; NaN where unknown).

    Only file names and pose files are read, no images."""
    from ..data import open_dataset

    ds = open_dataset(path, check="exists")
    return Trajectory(ds.timestamps(), ds.poses(), source=str(path))


def dataset_cameras(path: str | Path, stride: int = 1) -> list[Camera]:
    """Every ``stride``-th camera of a dataset with a valid ground-truth pose (no images are decoded)."""
    from ..data import open_dataset

    ds = open_dataset(path, stride=stride, check="exists")
    poses = ds.poses()
    cams = [Camera(ds.K, p, ds.size) for p in poses if np.isfinite(p).all()]
    if not cams:
        raise ValueError(f"{path}: no frame with a valid ground-truth pose to cull with")
    return cams


def load_keyframes(
    path: str | Path,
    every: int,
    stride: int = 1,
    max_frames: int | None = None,
    progress: Callable[[str], None] | None = None,
    check: Callable[[list], None] | None = None,
) -> list:
    """Frames ``0, every, 2 every, ...`` of the sequence read with ``stride``/``max_frames``.

    ``check``, when given, is called with the keyframes as objects with ``index`` and ``source_index`` only,
    before any image is read (e.g. to refuse keyframes a method cannot describe, without a progress line first).

    The folder is opened (and checked) before the first progress line. A keyframe without a valid ground-truth
    pose raises ValueError naming its pose file (or line) and its own frame number in the dataset, e.g.
    ``frame-000050.pose.txt: frame 50 (keyframe 5) ...`` with ``stride=2``: the loop protocol needs every
    keyframe's pose, and neither judging nor skipping it would be fair."""
    from ..data import open_dataset

    from .loops import keyframe_positions

    ds = open_dataset(path, stride=stride, max_frames=max_frames)
    pos = keyframe_positions(len(ds), every)
    why = dict(ds.info.invalid_poses)
    for n, i in enumerate(pos):
        f = ds.files(int(i))
        if f.pose is None:
            src = ds.source_index(int(i))
            reason = why.get(src, "no pose").split(": ")[-1]
            raise ValueError(f"{f.pose_source or path}: frame {src} (keyframe {n}) has no valid ground-truth pose "
                             f"({reason}); the loop protocol needs one for every keyframe")
    if check is not None:
        from types import SimpleNamespace

        check([SimpleNamespace(index=int(i), source_index=int(ds.source_index(int(i)))) for i in pos])
    if progress:
        progress(f"reading {len(pos)} keyframes (every {every}) of {path} ...")
    frames = []
    for n, i in enumerate(pos):
        frames.append(ds[int(i)])
        if progress and (n + 1) % 50 == 0:
            progress(f"  read {n + 1}/{len(pos)} keyframes")
    return frames
