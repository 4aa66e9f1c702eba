"""Microsoft 7-Scenes (Shotton et al., "Scene Coordinate Regression Forests for Camera Relocalization in RGB-D
Images", CVPR 2013; Glocker et al., "Real-Time RGB-D Camera Relocalization", ISMAR 2013).

Layout of one sequence folder: ``frame-XXXXXX.color.png`` (or ``.jpg``), ``frame-XXXXXX.depth.png`` (uint16 mm,
0 and 65535 mean no measurement), ``frame-XXXXXX.pose.txt`` (4x4 c2w, metres, OpenCV axes), and optionally
``camera-intrinsics.txt`` (3x3; without it the published intrinsics are used, with a warning). The colour and
depth cameras are not registered to each other; both use the same intrinsics, as the dataset prescribes.

Frames are numbered by their file names: a number missing in the middle (say every file of frame 50 removed)
keeps its place, so later frames keep their index and timestamp (``index / fps``); it is then a missing file
for the bad-frame policy.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np

from .dataset import (MATRIX_KEYS, FrameFiles, RGBDDataset, check_intrinsics, frame_numbers, majority_suffix,
                      read_matrix, read_pose_file)
from .errors import DatasetError
from .frame import DatasetInfo

#: Intrinsics published with the dataset (both cameras).
SEVENSCENES_K = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])
_DEPTH = re.compile(r"^frame-(\d+)\.depth\.png$")
_ANY = re.compile(r"^frame-(\d+)\.(color\.png|color\.jpg|depth\.png|pose\.txt)$")


class SevenScenesDataset(RGBDDataset):
    """One 7-Scenes sequence folder.

    Args:
        root: the folder holding ``frame-*.depth.png``.
        K: override the intrinsics (3x3); default ``camera-intrinsics.txt`` if present, else fx=fy=585,
            cx=320, cy=240.
        fps: frame rate used for timestamps (the format has none): ``timestamp = source_index / fps``.
        **options: shared options of :class:`RGBDDataset`.
    """

    @staticmethod
    def detect(root: Path) -> bool:
        return any(_DEPTH.match(p.name) for p in root.glob("frame-*.depth.png"))

    def __init__(self, root: str | Path, K: np.ndarray | None = None, fps: float = 30.0, **options):
        root = Path(root)
        if not root.is_dir():
            raise DatasetError(root, "dataset folder not found")
        found: dict[int, str] = {}
        colours = []
        for p in root.iterdir():
            m = _ANY.match(p.name)
            if m:
                found[int(m.group(1))] = m.group(1)
                if m.group(2).startswith("color"):
                    colours.append(p)
        ext = majority_suffix(colours, (".color.png", ".color.jpg"))
        files = []
        for i, num in enumerate(frame_numbers(found)):
            color = root / f"frame-{num}{ext}"
            other = root / f"frame-{num}{'.color.jpg' if ext == '.color.png' else '.color.png'}"
            if not color.is_file() and other.is_file():
                color = other
            pose_path = root / f"frame-{num}.pose.txt"
            pose, err = read_pose_file(pose_path)
            files.append(
                FrameFiles(color=color, depth=root / f"frame-{num}.depth.png", timestamp=i / float(fps), pose=pose,
                           pose_source=str(pose_path), pose_error=err)
            )
        if K is None:
            kfile = root / "camera-intrinsics.txt"
            if kfile.is_file():
                K = check_intrinsics(read_matrix(kfile, 3, 3), kfile, MATRIX_KEYS, matrix=True)
            else:
                warnings.warn(f"{kfile} not found: using the published 7-Scenes intrinsics fx=fy=585, cx=320, "
                              "cy=240", stacklevel=2)
                K = SEVENSCENES_K
        scene = root.name if not root.name.startswith("seq-") else f"{root.parent.name}/{root.name}"
        info = DatasetInfo(name=f"7scenes/{scene}", root=root)
        super().__init__(info, files, K, depth_scale=1000.0, depth_invalid=(65535,), **options)
