"""The one frame interface every reader returns and the SLAM core consumes."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class Frame:
    """One RGB-D frame.

    Attributes:
        index: position in the (strided) sequence, 0-based.
        timestamp: seconds (dataset time where the format has it, else ``index / fps``).
        rgb: ``uint8 [H, W, 3]`` colour.
        depth: ``float32 [H, W]`` metres, 0 where invalid (never NaN).
        K: ``float64 [3, 3]`` intrinsics of ``rgb``/``depth`` (after any downscaling).
        semantics: ``int32 [H, W]`` class ids, -1 unknown; None where the dataset has no labels.
        pose: ground-truth ``float64 [4, 4]`` camera-to-world (OpenCV axes), or None where unknown/invalid.
            For evaluation only: the SLAM core never reads it.
        source_index: index of the frame in the dataset's full file list (before start, stride and skipped
            frames), e.g. the ``XXXXXX`` of a 7-Scenes file name. Numbered readers count from their lowest
            file number and keep a place for every number up to the highest, so a frame with missing files
            never shifts the ones after it; -1 where not from a file list.
    """

    index: int
    timestamp: float
    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    semantics: np.ndarray | None = None
    pose: np.ndarray | None = None
    source_index: int = -1

    @property
    def size(self) -> tuple[int, int]:
        """``(height, width)``."""
        return int(self.depth.shape[0]), int(self.depth.shape[1])


@dataclass
class DatasetInfo:
    """Metadata of a sequence.

    Attributes:
        name: dataset kind and scene, e.g. ``"7scenes/redkitchen"``.
        root: the folder read.
        class_names: semantic class names indexed by id (empty without labels).
        bounds: scene bounds ``float64 [2, 3]`` (min, max corner) in metres, or None if unknown.
        mesh_path: ground-truth mesh, or None.
        depth_scale: raw depth units per metre as stored on disk (informational).
        skipped: ``(index, reason)`` of frames dropped by the bad-frame policy, for the run report
            (``index`` is the source index, see :attr:`Frame.source_index`).
        invalid_poses: ``(index, reason)`` of frames kept with ``pose=None`` because their ground-truth pose
            was not finite or not rigid.
        extra: format-specific metadata (e.g. the synthetic world's ``scene.json``).
        frames_available: frames of the whole sequence on disk, before ``start``/``max_frames``/``stride``
            (None where the reader does not know).
    """

    name: str
    root: Path
    class_names: list[str] = field(default_factory=list)
    bounds: np.ndarray | None = None
    mesh_path: Path | None = None
    depth_scale: float = 1.0
    skipped: list[tuple[int, str]] = field(default_factory=list)
    invalid_poses: list[tuple[int, str]] = field(default_factory=list)
    extra: dict = field(default_factory=dict)
    frames_available: int | None = None
