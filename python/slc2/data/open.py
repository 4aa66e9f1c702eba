"""Opening a dataset folder: its layout detected, the reader of that kind built with the options checked.

The readers (one module each) import the base class from :mod:`slc2.data.dataset`; this module sits above
them, so nothing imports in a circle.
"""

from __future__ import annotations

import inspect
from pathlib import Path

from .dataset import RGBDDataset
from .errors import DatasetError
from .folder import FolderDataset
from .replica import ReplicaDataset
from .scannet import ScanNetDataset
from .sevenscenes import SevenScenesDataset
from .tum import TUMDataset

__all__ = ["KNOWN_LAYOUTS", "detect_kind", "open_dataset"]


def _readers() -> dict[str, type]:
    return {
        "replica": ReplicaDataset,
        "scannet": ScanNetDataset,
        "tum": TUMDataset,
        "7scenes": SevenScenesDataset,
        "folder": FolderDataset,
    }


KNOWN_LAYOUTS = {
    "replica": "results/frameXXXXXX.jpg + results/depthXXXXXX.png + traj.txt (NICE-SLAM Replica, slc2 synth)",
    "scannet": "color/*.jpg + depth/*.png + pose/*.txt + intrinsic/intrinsic_depth.txt",
    "tum": "rgb.txt + depth.txt (+ groundtruth.txt)",
    "7scenes": "frame-XXXXXX.color.{png,jpg} + frame-XXXXXX.depth.png + frame-XXXXXX.pose.txt",
    "folder": "color/*.{png,jpg} + depth/*.png + intrinsics.{json,yaml} (slc2's own layout, slc2 convert)",
}


def _check_not_empty(root: Path) -> None:
    """DatasetError saying so when ``root`` holds nothing but hidden files (``.DS_Store``): an empty dataset
    folder (a copy not yet made, a wrong mount) is told apart from one of an unknown layout."""
    if not any(not p.name.startswith(".") for p in root.iterdir()):
        raise DatasetError(root, "dataset folder is empty (no files in it)")


def detect_kind(path: str | Path) -> str:
    """The reader name for a folder, from its layout; DatasetError saying the folder is empty, or listing the
    known layouts otherwise."""
    root = Path(path)
    if not root.exists():
        raise DatasetError(root, "dataset folder not found")
    if not root.is_dir():
        raise DatasetError(root, "not a folder")
    _check_not_empty(root)
    found = [k for k, cls in _readers().items() if cls.detect(root)]
    if len(found) == 1:
        return found[0]
    layouts = "; ".join(f"{k}: {v}" for k, v in KNOWN_LAYOUTS.items())
    if not found:
        # a scene folder holding sequence folders (7-Scenes seq-01, ...) is a common slip: name them
        inner = sorted(p.name for p in root.iterdir() if p.is_dir() and any(c.detect(p) for c in _readers().values()))
        hint = f"; these subfolders are datasets, give one of them: {', '.join(inner[:5])}" if inner else ""
        raise DatasetError(root, f"unknown dataset layout (known layouts: {layouts}){hint}")
    raise DatasetError(root, f"layout matches several kinds {found}: keep one layout's files in the folder "
                       "(Python API: open_dataset(path, kind=...))")


def open_dataset(path: str | Path, kind: str | None = None, **options) -> RGBDDataset:
    """Open an RGB-D sequence.

    Args:
        path: the dataset folder.
        kind: ``"replica"``, ``"scannet"``, ``"tum"``, ``"7scenes"`` or ``"folder"`` (slc2's own layout,
            :mod:`slc2.data.folder`); detected from the layout when None.
        **options: the shared options of :class:`RGBDDataset` (scale, stride, start, max_frames,
            on_bad_frame, on_bad_pose, check, semantics) and the reader's own (see each reader).

    Returns:
        A sequence of :class:`Frame` with ``.info`` (:class:`DatasetInfo`), ``.K``, ``.size``, ``.poses()``.

    Raises:
        DatasetError: an empty folder, unknown layout or kind, unknown option, or a bad file (named in the
            message).
    """
    root = Path(path)
    readers = _readers()
    if kind is None:
        kind = detect_kind(root)
    kind = {"7-scenes": "7scenes", "sevenscenes": "7scenes", "tum-rgbd": "tum"}.get(kind.lower(), kind.lower())
    if kind not in readers:
        raise DatasetError(root, f"unknown dataset kind {kind!r} (known: {', '.join(readers)})")
    cls = readers[kind]
    allowed = set(inspect.signature(cls.__init__).parameters) - {"self", "root", "options"}
    allowed |= set(inspect.signature(RGBDDataset.__init__).parameters) - {
        "self", "info", "files", "K", "depth_scale", "depth_invalid", "color_to_depth_size", "label_map"
    }
    unknown = sorted(set(options) - allowed)
    if unknown:
        raise DatasetError(root, f"unknown option(s) {unknown} for kind {kind!r} (known: {sorted(allowed)})")
    if not root.is_dir():
        raise DatasetError(root, "dataset folder not found")
    _check_not_empty(root)
    return cls(root, **options)
