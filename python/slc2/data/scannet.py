"""ScanNet (Dai et al., "ScanNet: Richly-annotated 3D Reconstructions of Indoor Scenes", CVPR 2017), as
exported by its SensReader: ``color/N.jpg`` (1296x968), ``depth/N.png`` (uint16 mm, 640x480), ``pose/N.txt``
(4x4 c2w, OpenCV axes; some are ``-inf`` where tracking failed), ``intrinsic/intrinsic_depth.txt`` (4x4).

Colour is resized to the depth size and the depth intrinsics are used for both. Optional ``label-filt/N.png``
masks (ScanNet raw label ids, 0 unannotated) are mapped to NYU40 ids (Silberman et al., ECCV 2012) with
``scannetv2-labels.combined.tsv`` when it is in the scene folder or one of its two parents (or given as
``label_map=``); without it the raw ids are returned. Id 0 (unannotated) becomes -1 either way.
"""

from __future__ import annotations

import csv
import re
from pathlib import Path

import numpy as np

from .dataset import MATRIX_KEYS, FrameFiles, RGBDDataset, check_intrinsics, frame_numbers, read_matrix, read_pose_file
from .errors import DatasetError
from .frame import DatasetInfo

NYU40_CLASSES = [
    "unlabeled", "wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window", "bookshelf",
    "picture", "counter", "blinds", "desk", "shelves", "curtain", "dresser", "pillow", "mirror", "floor mat",
    "clothes", "ceiling", "books", "refridgerator", "television", "paper", "towel", "shower curtain", "box",
    "whiteboard", "person", "night stand", "toilet", "sink", "lamp", "bathtub", "bag", "otherstructure",
    "otherfurniture", "otherprop",
]
TSV_NAME = "scannetv2-labels.combined.tsv"
_NUM = re.compile(r"^(\d+)\.(?:png|jpg|txt)$")


def read_label_tsv(path: Path) -> np.ndarray:
    """Lookup table ``int32 [max_id + 1]``: ScanNet raw label id -> NYU40 id, -1 for unlabeled/unknown."""
    if not path.is_file():
        raise DatasetError(path, "file not found")
    try:
        with path.open(newline="") as fh:
            rows = list(csv.DictReader(fh, delimiter="\t"))
    except (OSError, csv.Error, UnicodeDecodeError) as exc:
        raise DatasetError(path, f"not a readable TSV ({exc})") from None
    if not rows or "id" not in rows[0] or "nyu40id" not in rows[0]:
        raise DatasetError(path, "needs the columns 'id' and 'nyu40id'")
    pairs = []
    for n, r in enumerate(rows, 2):
        try:
            pairs.append((int(r["id"]), int(r["nyu40id"])))
        except (TypeError, ValueError):
            raise DatasetError(path, f"line {n}: id/nyu40id are not integers") from None
    lut = np.full(max(p[0] for p in pairs) + 1, -1, dtype=np.int32)
    for raw, nyu in pairs:
        lut[raw] = nyu if 1 <= nyu <= 40 else -1
    return lut


class ScanNetDataset(RGBDDataset):
    """A ScanNet scene folder exported by SensReader.

    Args:
        root: the scene folder (holding ``color/``, ``depth/``, ``pose/``, ``intrinsic/``).
        K: override the intrinsics (3x3, of the depth camera).
        label_map: path of ``scannetv2-labels.combined.tsv`` (default: searched next to the scene).
        fps: frame rate for timestamps (``source_index / fps``).
        **options: shared options of :class:`RGBDDataset`.
    """

    @staticmethod
    def detect(root: Path) -> bool:
        return all((root / d).is_dir() for d in ("color", "depth", "pose")) and (root / "intrinsic").is_dir()

    def __init__(self, root: str | Path, K: np.ndarray | None = None, label_map: str | Path | None = None,
                 fps: float = 30.0, **options):
        root = Path(root)
        for d in ("color", "depth", "pose"):
            if not (root / d).is_dir():
                raise DatasetError(root / d, "folder not found (ScanNet layout)")
        if K is None:
            kfile = root / "intrinsic" / "intrinsic_depth.txt"
            K = check_intrinsics(read_matrix(kfile, 4, 4)[:3, :3], kfile, MATRIX_KEYS, matrix=True)
        # Numbers from every per-frame folder, so a frame missing one file keeps its place (and timestamp).
        found = {int(m.group(1)): m.group(1) for d in ("color", "depth", "pose") for p in (root / d).iterdir()
                 if (m := _NUM.match(p.name))}
        numbered = frame_numbers(found)
        lab_dir = root / "label-filt"
        use_labels = lab_dir.is_dir() and options.get("semantics") is None
        lut = None
        info = DatasetInfo(name=f"scannet/{root.name}", root=root)
        if use_labels:
            tsv = Path(label_map) if label_map is not None else next(
                (p / TSV_NAME for p in (root, root.parent, root.parent.parent) if (p / TSV_NAME).is_file()), None
            )
            if tsv is not None:
                lut = read_label_tsv(tsv)
                info.class_names = list(NYU40_CLASSES)
            else:
                lut = np.arange(65536, dtype=np.int32)
            lut[0] = -1
        files = []
        for i, num in enumerate(numbered):
            pose_path = root / "pose" / f"{num}.txt"
            pose, err = read_pose_file(pose_path)
            files.append(FrameFiles(
                color=root / "color" / f"{num}.jpg", depth=root / "depth" / f"{num}.png", timestamp=i / float(fps),
                pose=pose,
                pose_source=str(pose_path), pose_error=err,
                labels=(lab_dir / f"{num}.png") if use_labels else None,
            ))
        super().__init__(info, files, K, depth_scale=1000.0, color_to_depth_size=True, label_map=lut, **options)
