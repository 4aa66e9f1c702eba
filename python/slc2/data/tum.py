"""TUM RGB-D (Sturm et al., "A Benchmark for the Evaluation of RGB-D SLAM Systems", IROS 2012).

Layout: ``rgb.txt`` and ``depth.txt`` (``timestamp path`` per line, ``#`` comments), ``groundtruth.txt``
(``timestamp tx ty tz qx qy qz qw``, the colour camera's optical centre in the mocap world, OpenCV camera
axes), depth PNGs with 5000 units per metre. Colour and depth are associated one-to-one by the rule of the
benchmark's own ``associate.py`` (:func:`associate`: every colour-depth pair closer than ``max_dt`` in time,
the closest pairs first, each colour and each depth frame used once); colour frames without a depth frame are
left out of the sequence (their ``rgb.txt`` line numbers are in ``info.extra["unmatched_rgb_lines"]``). The
ground truth (100 Hz or more) is interpolated at the colour timestamp (linear translation, slerp rotation)
when both neighbours are within ``max_dt``, else the pose is None.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..geometry.se3 import pose_from_tq
from .dataset import FrameFiles, RGBDDataset
from .errors import DatasetError
from .frame import DatasetInfo

#: Colour intrinsics published for each Freiburg Kinect (distortion is ignored, as most SLAM systems do).
TUM_INTRINSICS = {
    "fr1": (517.3, 516.5, 318.6, 255.3),
    "fr2": (520.9, 521.0, 325.1, 249.7),
    "fr3": (535.4, 539.2, 320.1, 247.6),
}


def read_list(path: Path, ncols: int) -> list[tuple[float, list[str], int]]:
    """Rows of a TUM text file as ``(timestamp, fields, line number)``; DatasetError naming a bad line."""
    if not path.is_file():
        raise DatasetError(path, "file not found")
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) < ncols:
            raise DatasetError(path, f"line {n} has {len(parts)} fields, expected {ncols}")
        try:
            t = float(parts[0])
        except ValueError:
            raise DatasetError(path, f"line {n}: timestamp {parts[0]!r} is not a number") from None
        rows.append((t, parts[1:], n))
    return rows


def associate(first: np.ndarray, second: np.ndarray, max_difference: float = 0.02) -> list[tuple[int, int]]:
    """One-to-one pairs ``(i, j)`` of two timestamp lists, by the rule of the TUM benchmark's ``associate.py``.

    Every pair with ``|first[i] - second[j]| < max_difference`` is a candidate; the candidates are taken in
    order of increasing difference (ties: the earlier ``first``, then the earlier ``second`` time, as
    ``associate.py`` sorts its ``(difference, a, b)`` tuples), and a pair is accepted when neither of its
    frames is used yet. The result is ordered by ``first`` time (file order among equal times).

    Why not "each colour frame's nearest depth, in colour order": a colour frame whose nearest depth an
    earlier colour frame took is then dropped although another depth frame lies within ``max_difference``
    (on fr1/rpy that rule kept 678 of 723 colour frames, this one 694 as ``associate.py`` does).
    """
    a = np.asarray(first, dtype=np.float64)
    b = np.asarray(second, dtype=np.float64)
    if a.size == 0 or b.size == 0:
        return []
    b_order = np.argsort(b, kind="stable")
    b_sorted = b[b_order]
    cand: list[tuple[float, float, float, int, int]] = []
    for i, t in enumerate(a):
        # the depth frames within the window (exclusive, as associate.py's "<"), via the sorted times
        lo = int(np.searchsorted(b_sorted, t - max_difference, side="right"))
        hi = int(np.searchsorted(b_sorted, t + max_difference, side="left"))
        for k in range(lo, hi):
            j = int(b_order[k])
            d = abs(t - b[j])
            if d < max_difference:
                cand.append((d, t, b[j], i, j))
    cand.sort()
    used_a: set[int] = set()
    used_b: set[int] = set()
    pairs = []
    for _, _, _, i, j in cand:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    pairs.sort(key=lambda p: (a[p[0]], p[0]))
    return pairs


def camera_of(root: Path) -> str | None:
    """``"fr1"``/``"fr2"``/``"fr3"`` from a sequence folder name such as ``rgbd_dataset_freiburg1_desk``."""
    m = re.search(r"(?:freiburg|fr)([123])", root.name.lower())
    return f"fr{m.group(1)}" if m else None


def _interp_pose(gt_t: np.ndarray, gt_pose: list, t: float, max_dt: float):
    from scipy.spatial.transform import Rotation, Slerp

    j = int(np.searchsorted(gt_t, t))
    cands = [k for k in (j - 1, j) if 0 <= k < gt_t.size]
    if not cands:
        return None, None
    if 0 < j < gt_t.size and t - gt_t[j - 1] <= max_dt and gt_t[j] - t <= max_dt:
        a, b = gt_pose[j - 1], gt_pose[j]
        if a[0] is None or b[0] is None:
            return None, a[1] or b[1]
        w = (t - gt_t[j - 1]) / max(gt_t[j] - gt_t[j - 1], 1e-12)
        rots = Rotation.from_matrix(np.stack([a[0][:3, :3], b[0][:3, :3]]))
        out = np.eye(4)
        out[:3, :3] = Slerp([0.0, 1.0], rots)([w]).as_matrix()[0]
        out[:3, 3] = (1 - w) * a[0][:3, 3] + w * b[0][:3, 3]
        return out, None
    k = min(cands, key=lambda k: abs(gt_t[k] - t))
    if abs(gt_t[k] - t) <= max_dt:
        return gt_pose[k]
    return None, None


class TUMDataset(RGBDDataset):
    """A TUM RGB-D sequence folder.

    Args:
        root: the sequence folder (holding ``rgb.txt``, ``depth.txt``).
        camera: ``"fr1"``, ``"fr2"`` or ``"fr3"``; default from the folder name (``freiburgN``).
        K: override the intrinsics (3x3); takes precedence over ``camera``.
        max_dt: colour-depth pairs must be closer than this in time (``associate.py``'s ``--max_difference``,
            0.02 s), and the ground-truth neighbours of a colour frame within it, seconds.
        **options: shared options of :class:`RGBDDataset`.
    """

    @staticmethod
    def detect(root: Path) -> bool:
        return (root / "rgb.txt").is_file() and (root / "depth.txt").is_file()

    def __init__(self, root: str | Path, camera: str | None = None, K: np.ndarray | None = None,
                 max_dt: float = 0.02, **options):
        root = Path(root)
        if K is None:
            cam = camera or camera_of(root)
            if cam not in TUM_INTRINSICS:
                raise DatasetError(
                    root, f"unknown TUM camera {cam!r}: the folder name must contain freiburg1/2/3 (or fr1/2/3) to "
                    f"choose the intrinsics (Python API: camera= one of {sorted(TUM_INTRINSICS)}, or K=)"
                )
            fx, fy, cx, cy = TUM_INTRINSICS[cam]
            K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        rgb = read_list(root / "rgb.txt", 2)
        depth = read_list(root / "depth.txt", 2)
        d_t = np.array([r[0] for r in depth])
        gt_file = root / "groundtruth.txt"
        gt_t = np.zeros(0)
        gt_pose: list = []
        if gt_file.is_file():
            rows = read_list(gt_file, 8)
            rows.sort(key=lambda r: r[0])
            gt_t = np.array([r[0] for r in rows])
            for t, f, n in rows:
                try:
                    vals = np.array(f[:7], dtype=np.float64)
                except ValueError:
                    gt_pose.append((None, f"line {n} is not numbers"))
                    continue
                if not np.all(np.isfinite(vals)):
                    gt_pose.append((None, f"line {n} has non-finite values (NaN or inf)"))
                    continue
                try:
                    gt_pose.append((pose_from_tq(vals[:3], vals[3:7]), None))
                except ValueError as exc:
                    gt_pose.append((None, f"line {n}: {exc}"))
        files = []
        pairs = associate(np.array([r[0] for r in rgb]), d_t, max_dt)
        paired = {i for i, _ in pairs}
        # not part of the RGB-D sequence; counted in info.extra, not dropped unseen
        unmatched = [n for i, (_, _, n) in enumerate(rgb) if i not in paired] if d_t.size else []
        for i, j in pairs:
            t, f, n = rgb[i]
            pose, err = (None, None)
            if gt_t.size:
                pose, err = _interp_pose(gt_t, gt_pose, t, max_dt)
            files.append(FrameFiles(
                color=root / f[0], depth=root / depth[j][1][0], timestamp=t, pose=pose,
                pose_source=f"{gt_file} near t={t:.6f}", pose_error=None if err is None else err,
            ))
        if not files and rgb and depth:
            raise DatasetError(root / "rgb.txt", f"no colour frame has a depth frame within max_dt={max_dt} s")
        info = DatasetInfo(name=f"tum/{root.name}", root=root,
                           extra={"unmatched_rgb_lines": unmatched})
        super().__init__(info, files, K, depth_scale=5000.0, **options)
