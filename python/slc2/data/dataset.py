"""The sequence every reader returns, and :func:`open_dataset`, which picks the reader from the folder layout.

A reader only lists files (:class:`FrameFiles`) and knows its intrinsics and depth units; this base class does
the rest the same way for every format: validation at open time, lazy loading, downscaling, stride, attached
semantic masks and the bad-frame policy.

Bad-frame policy (``on_bad_frame``):

* ``"error"`` (default): the first bad frame raises :class:`DatasetError` naming the file and the problem.
* ``"skip"``: a frame whose files are missing, unreadable (header) or of the wrong size is dropped when the
  dataset is opened, with a warning; ``info.skipped`` lists ``(source_index, reason)`` for the run report.
  Corruption found only when pixels are decoded (a truncated file with a valid header) is handled lazily:
  iteration skips the frame (warning, added to ``info.skipped``), while ``ds[i]`` raises DatasetError,
  because random access must not silently return another frame than asked for.

Ground-truth poses (``on_bad_pose``): a pose that is not finite or not rigid is

* ``"invalid"`` (default): kept as ``pose=None`` and listed in ``info.invalid_poses`` (ScanNet has such poses,
  and tracking does not need them),
* ``"skip"``: the frame is dropped as above, or ``"error"``: raises DatasetError.

An empty sequence (no frames listed, or none left after the policy) always raises DatasetError.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import imageio
from .errors import DatasetError
from .frame import DatasetInfo, Frame

_POLICIES = ("error", "skip")
_POSE_POLICIES = ("invalid", "skip", "error")
_CHECKS = ("exists", "header")
_MASK_SUFFIXES = (".png", ".npy")


@dataclass
class FrameFiles:
    """Where one frame lives on disk, as listed by a reader.

    Attributes:
        color: colour image path.
        depth: depth image path.
        timestamp: seconds.
        pose: ``float64 [4, 4]`` c2w in OpenCV axes as read (validated by the base class), or None.
        pose_source: file (and line) the pose came from, for error messages.
        labels: the reader's own semantic mask, or None.
        pose_error: why the reader could not read the pose (missing or garbled file), handled like a
            non-finite pose by ``on_bad_pose``.
    """

    color: Path
    depth: Path
    timestamp: float
    pose: np.ndarray | None = None
    pose_source: str = ""
    labels: Path | None = None
    pose_error: str | None = None


def pose_problem(pose: np.ndarray | None) -> str | None:
    """Why ``pose`` is not a usable c2w (``None`` means it is fine; a missing pose is not a problem)."""
    if pose is None:
        return None
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4):
        return f"pose has shape {pose.shape}, expected (4, 4)"
    if not np.all(np.isfinite(pose)):
        return "pose has non-finite values (NaN or inf)"
    if np.abs(pose[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > 1e-6:
        return "pose last row is not [0 0 0 1]"
    rot = pose[:3, :3]
    # KinectFusion and mocap poses are orthonormal to ~1e-5; 1e-3 only rejects real garbage.
    if np.abs(rot.T @ rot - np.eye(3)).max() > 1e-3 or np.linalg.det(rot) < 0:
        return "pose rotation is not orthonormal"
    return None


def read_pose_file(path: Path) -> tuple[np.ndarray | None, str | None]:
    """A 4x4 pose from a text file as ``(pose, None)``, or ``(None, why)`` if missing or garbled."""
    try:
        return read_matrix(path, 4, 4), None
    except DatasetError as exc:
        return None, exc.problem


def read_matrix(path: Path, rows: int, cols: int = 0) -> np.ndarray:
    """A whitespace-separated ``rows x cols`` matrix from a text file (``cols=0``: any width, one value row)."""
    if not path.is_file():
        raise DatasetError(path, "file not found")
    try:
        vals = np.array(path.read_text().split(), dtype=np.float64)
    except ValueError:
        raise DatasetError(path, "contains text that is not a number") from None
    n = rows * cols if cols else vals.size
    if vals.size != n or vals.size == 0:
        raise DatasetError(path, f"expected {rows}x{cols} numbers, found {vals.size}")
    return vals.reshape(rows, -1)


#: Where each intrinsic sits in a 3x3 matrix file (7-Scenes ``camera-intrinsics.txt``, ScanNet
#: ``intrinsic_depth.txt``), as error messages name it.
MATRIX_KEYS = {"fx": "fx (row 1, column 1)", "fy": "fy (row 2, column 2)", "cx": "cx (row 1, column 3)",
               "cy": "cy (row 2, column 3)"}


def intrinsics_problem(K, keys: dict[str, str] | None = None, matrix: bool = False) -> str | None:
    """What is wrong with the intrinsics ``K [3, 3]``, naming the key (None when they are usable).

    ``fx``, ``fy`` must be finite and > 0, ``cx``, ``cy`` finite and >= 0 (a principal point left of or above
    the image is a unit or transposition slip), the skew finite. ``keys`` maps ``fx``/``fy``/``cx``/``cy`` to
    the names the file uses (``camera.fx``); ``matrix``: the file is a matrix, whose last row must read
    ``0 0 1`` (a transposed matrix has cx, cy there).
    """
    keys = keys or {}
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        return f"intrinsics have shape {list(K.shape)}, expected 3x3"
    for key, v, low in (("fx", K[0, 0], None), ("fy", K[1, 1], None), ("cx", K[0, 2], 0.0), ("cy", K[1, 2], 0.0)):
        name = keys.get(key, key)
        if not np.isfinite(v):
            return f"{name}: must be a finite number, got {v}"
        if low is None and v <= 0:
            return f"{name}: must be > 0, got {v:g}"
        if low is not None and v < low:
            return f"{name}: must be >= 0 (pixels from the image's left/top edge), got {v:g}"
    if matrix and np.abs(K[2] - np.array([0.0, 0.0, 1.0])).max() > 1e-6:
        return f"row 3 must be 0 0 1, got {' '.join(f'{v:g}' for v in K[2])} (is the matrix transposed?)"
    if not np.all(np.isfinite(K)):
        return f"intrinsics have non-finite values {K.tolist()}"
    return None


def check_intrinsics(K, path: str | Path, keys: dict[str, str] | None = None, matrix: bool = False) -> np.ndarray:
    """``K`` as float64 when :func:`intrinsics_problem` finds nothing, else DatasetError naming ``path`` and
    the key (``camera-intrinsics.txt: fx (row 1, column 1): must be > 0, got 0``)."""
    problem = intrinsics_problem(K, keys, matrix)
    if problem is not None:
        raise DatasetError(path, problem)
    return np.asarray(K, dtype=np.float64)


def scaled_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics after resizing an image by ``(sx, sy)``, with pixel centres at integer coordinates.

    ``cx' = (cx + 0.5) * sx - 0.5`` keeps the same scene point under the same spot of the resized image, which
    is what area-averaging resizes (cv2.INTER_AREA) produce.
    """
    out = np.array(K, dtype=np.float64, copy=True)
    out[0, 0] *= sx
    out[0, 1] *= sx
    out[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    out[1, 1] *= sy
    out[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return out


def _resize_nearest(img: np.ndarray, h: int, w: int) -> np.ndarray:
    """Nearest-neighbour resize sampling at pixel centres (depth and labels must not blend across edges)."""
    src_h, src_w = img.shape[:2]
    ys = np.minimum(((np.arange(h) + 0.5) * (src_h / h)).astype(np.int64), src_h - 1)
    xs = np.minimum(((np.arange(w) + 0.5) * (src_w / w)).astype(np.int64), src_w - 1)
    return img[ys[:, None], xs[None, :]]


def _resize_area(img: np.ndarray, h: int, w: int) -> np.ndarray:
    import cv2

    if img.shape[0] == h and img.shape[1] == w:
        return img
    interp = cv2.INTER_AREA if h <= img.shape[0] else cv2.INTER_LINEAR
    return cv2.resize(img, (w, h), interpolation=interp)


def natural_key(path: Path) -> tuple:
    """Sort key that orders ``frame2`` before ``frame10``."""
    return tuple(int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.name))


def frame_numbers(names: dict[int, str]) -> list[str]:
    """Every frame number from the lowest to the highest found, as zero-padded text like the files'.

    Why: a frame whose files are all missing must still take its place (its index and timestamp), or every
    later frame is renumbered and pairs with the wrong ground truth; the base class then reports the gap as a
    missing file (``on_bad_frame="error"``) or skips and counts it (``"skip"``).

    Args:
        names: number -> its text as found in a file name (``{0: "000000", 2: "000002"}``).
    Returns:
        ``["000000", "000001", "000002"]``.
    """
    if not names:
        return []
    width = len(names[min(names)])
    return [names.get(n, f"{n:0{width}d}") for n in range(min(names), max(names) + 1)]


def majority_suffix(paths: list[Path], choices: tuple[str, ...]) -> str:
    """The suffix among ``choices`` that most existing ``paths`` end with (the first choice on a tie or none),
    so a missing file is named with the extension its sequence uses."""
    counts = [sum(1 for p in paths if p.name.endswith(c)) for c in choices]
    return choices[counts.index(max(counts))]


def list_masks(folder: Path) -> list[Path]:
    """The semantic masks of a folder (``*.png`` or ``*.npy``), in natural order."""
    if not folder.is_dir():
        raise DatasetError(folder, "semantic mask folder not found")
    files = sorted((p for p in folder.iterdir() if p.suffix.lower() in _MASK_SUFFIXES), key=natural_key)
    if not files:
        raise DatasetError(folder, "semantic mask folder has no .png or .npy files")
    return files


class RGBDDataset(Sequence):
    """A lazily loaded RGB-D sequence of :class:`Frame`.

    Readers subclass it, list their files and call ``super().__init__``. Frame ``i`` is decoded only when
    ``ds[i]`` is asked for, so memory does not grow with the sequence length.

    Args (shared by every reader; ``open_dataset`` forwards them):
        scale: resize factor in ``(0, 1]`` applied to colour, depth, semantics and ``K`` consistently
            (colour area-averaged, depth and labels nearest so no depth is invented at edges).
        stride: keep every ``stride``-th frame.
        start: first source frame kept (before the stride).
        max_frames: keep at most this many frames (after the stride), or None for all.
        on_bad_frame: ``"error"`` or ``"skip"``, see the module docstring.
        on_bad_pose: ``"invalid"``, ``"skip"`` or ``"error"``, see the module docstring.
        check: ``"header"`` (default: every file's existence and image size are checked at open time, about
            0.3 ms per file) or ``"exists"`` (existence only, sizes are checked when frames load).
        semantics: folder of precomputed masks (``*.png`` ids with 255/65535 unknown, or ``*.npy`` with -1),
            one per source frame in natural file-name order; replaces the reader's own labels.
    """

    def __init__(
        self,
        info: DatasetInfo,
        files: list[FrameFiles],
        K: np.ndarray,
        *,
        depth_scale: float,
        depth_invalid: tuple[int, ...] = (),
        color_to_depth_size: bool = False,
        label_map: np.ndarray | None = None,
        scale: float = 1.0,
        stride: int = 1,
        start: int = 0,
        max_frames: int | None = None,
        on_bad_frame: str = "error",
        on_bad_pose: str = "invalid",
        check: str = "header",
        semantics: str | Path | None = None,
    ):
        root = Path(info.root)
        if on_bad_frame not in _POLICIES:
            raise DatasetError(root, f"on_bad_frame must be one of {_POLICIES}, got {on_bad_frame!r}")
        if on_bad_pose not in _POSE_POLICIES:
            raise DatasetError(root, f"on_bad_pose must be one of {_POSE_POLICIES}, got {on_bad_pose!r}")
        if check not in _CHECKS:
            raise DatasetError(root, f"check must be one of {_CHECKS}, got {check!r}")
        if not (0.0 < float(scale) <= 1.0):
            raise DatasetError(root, f"scale must be in (0, 1], got {scale}")
        if int(stride) < 1 or int(start) < 0 or (max_frames is not None and int(max_frames) < 1):
            raise DatasetError(
                root, f"need stride >= 1, start >= 0, max_frames >= 1 (got {stride}, {start}, {max_frames})"
            )
        if not files:
            raise DatasetError(root, "empty sequence: no frames found")
        # The readers check their intrinsics file first (naming it); this catches K given in the Python API.
        problem = intrinsics_problem(K)
        if problem is not None:
            raise DatasetError(root, f"invalid intrinsics: {problem}")
        K = np.asarray(K, dtype=np.float64)

        self.info = info
        self.info.depth_scale = float(depth_scale)
        self._depth_scale = float(depth_scale)
        self._depth_invalid = tuple(int(v) for v in depth_invalid)
        self._color_to_depth = bool(color_to_depth_size)
        self._label_map = label_map
        self._policy = on_bad_frame
        self._scale = float(scale)

        if semantics is not None:
            masks = list_masks(Path(semantics))
            if len(masks) != len(files):
                raise DatasetError(
                    Path(semantics), f"has {len(masks)} semantic masks but the sequence has {len(files)} frames"
                )
            for f, m in zip(files, masks):
                f.labels = m
            self._label_map = None  # attached masks hold final class ids

        if int(start) >= len(files):
            raise DatasetError(root, f"frame range starts at {start}, but the sequence has {len(files)} frames "
                                     f"(0 to {len(files) - 1})")
        src = list(range(int(start), len(files), int(stride)))
        self.info.frames_available = len(files)
        kept: list[int] = []
        self._size_native: tuple[int, int] | None = None
        for i in src:
            if max_frames is not None and len(kept) >= int(max_frames):
                break
            problem = self._check_files(files[i], check)
            if problem is not None:
                if on_bad_frame == "error":
                    raise DatasetError(*problem)
                self._skip(i, f"{problem[0]}: {problem[1]}")
                continue
            pp = files[i].pose_error or pose_problem(files[i].pose)
            if pp is not None:
                where = files[i].pose_source or str(root)
                if on_bad_pose == "error":
                    raise DatasetError(where, pp)
                if on_bad_pose == "skip":
                    self._skip(i, f"{where}: {pp}")
                    continue
                files[i].pose = None
                self.info.invalid_poses.append((i, f"{where}: {pp}"))
            kept.append(i)
        if not kept:
            raise DatasetError(root, "empty sequence: no usable frames after the bad-frame policy")
        self._files = files
        self._kept = kept
        if self._size_native is None:
            self._size_native = imageio.image_size(files[kept[0]].depth)
        h, w = self._size_native
        self._out_h = max(1, int(round(h * self._scale)))
        self._out_w = max(1, int(round(w * self._scale)))
        self._K_native = K
        self._K = scaled_intrinsics(K, self._out_w / w, self._out_h / h)

    # ---------------------------------------------------------------- validation
    def _check_files(self, f: FrameFiles, check: str) -> tuple[Path, str] | None:
        paths = [f.color, f.depth] + ([f.labels] if f.labels is not None else [])
        for p in paths:
            if not Path(p).is_file():
                return Path(p), "file not found"
        if check == "exists":
            return None
        try:
            dsize = imageio.image_size(f.depth)
            csize = imageio.image_size(f.color)
        except DatasetError as exc:
            return exc.path, exc.problem
        if self._size_native is None:
            self._size_native = dsize
        if dsize != self._size_native:
            sh, sw = self._size_native
            return Path(f.depth), f"depth is {dsize[1]}x{dsize[0]}, the sequence is {sw}x{sh}"
        if csize != dsize and not self._color_to_depth:
            return Path(f.color), f"colour is {csize[1]}x{csize[0]} but depth {f.depth.name} is {dsize[1]}x{dsize[0]}"
        return None

    def _skip(self, source_index: int, reason: str) -> None:
        warnings.warn(f"skipping frame {source_index}: {reason}", stacklevel=3)
        self.info.skipped.append((source_index, reason))

    # ---------------------------------------------------------------- sequence protocol
    def __len__(self) -> int:
        return len(self._kept)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        n = len(self)
        i = int(i)
        if i < -n or i >= n:
            raise IndexError(f"frame {i} out of range for a sequence of {n}")
        i %= n
        return self._load(i)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            try:
                yield self._load(i)
            except DatasetError as exc:
                if self._policy == "error":
                    raise
                self._skip(self._kept[i], str(exc))

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.info.name!r}, {len(self)} frames, {self._out_w}x{self._out_h})"

    # ---------------------------------------------------------------- metadata without decoding images
    @property
    def K(self) -> np.ndarray:
        """``float64 [3, 3]`` intrinsics of the returned frames (after ``scale``)."""
        return self._K.copy()

    @property
    def size(self) -> tuple[int, int]:
        """``(height, width)`` of the returned frames."""
        return self._out_h, self._out_w

    def source_index(self, i: int) -> int:
        """Index of frame ``i`` in the reader's full file list (before start, stride and skipping)."""
        return self._kept[i]

    def poses(self) -> np.ndarray:
        """Ground-truth c2w of every frame, ``float64 [N, 4, 4]``, NaN where unknown or invalid."""
        out = np.full((len(self), 4, 4), np.nan)
        for j, i in enumerate(self._kept):
            if self._files[i].pose is not None:
                out[j] = self._files[i].pose
        return out

    def timestamps(self) -> np.ndarray:
        """``float64 [N]`` seconds."""
        return np.array([self._files[i].timestamp for i in self._kept], dtype=np.float64)

    def files(self, i: int) -> FrameFiles:
        """The files behind frame ``i``."""
        return self._files[self._kept[i]]

    # ---------------------------------------------------------------- decoding
    def _depth_metres(self, raw: np.ndarray, path: Path) -> np.ndarray:
        if raw.dtype == np.uint16:
            invalid = raw == 0
            for v in self._depth_invalid:
                invalid |= raw == v
            depth = raw.astype(np.float32) / np.float32(self._depth_scale)
        else:
            depth = raw.astype(np.float32) / np.float32(self._depth_scale)
            invalid = ~np.isfinite(depth) | (depth <= 0)
        depth[invalid] = 0.0
        return depth

    def _load(self, i: int) -> Frame:
        f = self._files[self._kept[i]]
        h, w = self._size_native
        raw = imageio.read_depth_raw(f.depth)
        if raw.shape != (h, w):
            raise DatasetError(f.depth, f"depth is {raw.shape[1]}x{raw.shape[0]}, the sequence is {w}x{h}")
        depth = self._depth_metres(raw, f.depth)
        rgb = imageio.read_color(f.color)
        if rgb.shape[:2] != (h, w):
            if not self._color_to_depth:
                raise DatasetError(f.color, f"colour is {rgb.shape[1]}x{rgb.shape[0]} but depth is {w}x{h}")
            rgb = _resize_area(rgb, h, w)
        sem = None
        if f.labels is not None:
            sem = imageio.read_labels(f.labels)
            if sem.shape != (h, w):
                if abs(sem.shape[1] / sem.shape[0] - w / h) > 0.01 * (w / h):
                    raise DatasetError(f.labels, f"mask is {sem.shape[1]}x{sem.shape[0]}, frames are {w}x{h}")
                sem = _resize_nearest(sem, h, w)
            if self._label_map is not None:
                lut = self._label_map
                valid = (sem >= 0) & (sem < lut.size)
                sem = np.where(valid, lut[np.clip(sem, 0, lut.size - 1)], -1).astype(np.int32)
        oh, ow = self._out_h, self._out_w
        if (oh, ow) != (h, w):
            rgb = _resize_area(rgb, oh, ow)
            depth = _resize_nearest(depth, oh, ow)
            if sem is not None:
                sem = _resize_nearest(sem, oh, ow)
        return Frame(
            index=i,
            timestamp=float(f.timestamp),
            rgb=np.ascontiguousarray(rgb),
            depth=np.ascontiguousarray(depth, dtype=np.float32),
            K=self._K.copy(),
            semantics=None if sem is None else np.ascontiguousarray(sem, dtype=np.int32),
            pose=None if f.pose is None else np.array(f.pose, dtype=np.float64),
            source_index=self._kept[i],
        )
