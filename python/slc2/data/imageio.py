"""Reading and validating the image files of RGB-D datasets, and the writers the synthetic world uses.

Every reader raises :class:`DatasetError` naming the file for a missing, empty, truncated or wrongly typed
image. Decoding goes through Pillow because it refuses truncated files (OpenCV silently returns a partly grey
image for a cut JPEG).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from .errors import DatasetError

# Label masks store class ids directly; the largest value of the integer type means "unknown" (-1).
_LABEL_UNKNOWN = {np.uint8: 255, np.uint16: 65535}


def _open(path: Path) -> Image.Image:
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "file not found")
    if path.stat().st_size == 0:
        raise DatasetError(path, "file is empty")
    try:
        return Image.open(path)
    except Exception as exc:  # PIL raises several unrelated types for junk input
        raise DatasetError(path, f"not a readable image ({exc})") from None


def _load(path: Path) -> Image.Image:
    img = _open(path)
    try:
        img.load()
    except Exception as exc:
        raise DatasetError(path, f"corrupt or truncated image ({exc})") from None
    return img


def image_size(path: str | Path) -> tuple[int, int]:
    """``(height, width)`` from the file header only (no pixel decoding); raises DatasetError if unreadable."""
    img = _open(Path(path))
    w, h = img.size
    img.close()
    return int(h), int(w)


def read_color(path: str | Path) -> np.ndarray:
    """A colour image as ``uint8 [H, W, 3]`` RGB (grey and RGBA are converted; 16-bit colour is refused)."""
    path = Path(path)
    img = _load(path)
    if img.mode not in ("RGB", "RGBA", "L", "P", "CMYK", "YCbCr"):
        raise DatasetError(path, f"expected an 8-bit colour image, got mode {img.mode!r}")
    arr = np.asarray(img.convert("RGB"), dtype=np.uint8)
    return np.ascontiguousarray(arr)


def read_depth_raw(path: str | Path) -> np.ndarray:
    """A depth image as stored: ``uint16 [H, W]`` (16-bit PNG) or ``float32 [H, W]`` (32-bit float TIFF).

    Raises DatasetError for colour or 8-bit images: a depth map saved as 8 bits has lost its range.
    """
    path = Path(path)
    img = _load(path)
    if img.mode in ("I;16", "I;16B", "I;16L", "I"):
        arr = np.asarray(img)
        if arr.dtype != np.uint16:
            if arr.min(initial=0) < 0 or arr.max(initial=0) > 65535:
                raise DatasetError(path, "depth values outside the 16-bit range")
            arr = arr.astype(np.uint16)
        return arr
    if img.mode == "F":
        return np.asarray(img, dtype=np.float32)
    raise DatasetError(path, f"expected a single-channel 16-bit depth image, got mode {img.mode!r}")


def read_labels(path: str | Path) -> np.ndarray:
    """A label mask as ``int32 [H, W]`` class ids, -1 for unknown.

    PNG masks hold ids directly (8 or 16 bit); the largest value of the type (255 or 65535) means unknown.
    ``.npy`` masks hold integer ids with -1 for unknown.
    """
    path = Path(path)
    if path.suffix.lower() == ".npy":
        if not path.is_file():
            raise DatasetError(path, "file not found")
        try:
            arr = np.load(path, allow_pickle=False)
        except Exception as exc:
            raise DatasetError(path, f"not a readable .npy array ({exc})") from None
        if arr.ndim != 2 or not np.issubdtype(arr.dtype, np.integer):
            raise DatasetError(path, f"expected an integer [H, W] array, got {arr.dtype} {arr.shape}")
        out = arr.astype(np.int32)
        out[out < 0] = -1
        return out
    img = _load(path)
    if img.mode in ("L", "P"):
        raw = np.asarray(img if img.mode == "L" else img, dtype=np.uint8)
        unknown = 255
    elif img.mode in ("I;16", "I;16B", "I;16L", "I"):
        raw = np.asarray(img)
        unknown = 65535
    else:
        raise DatasetError(path, f"expected a single-channel label image, got mode {img.mode!r}")
    out = raw.astype(np.int32)
    out[raw == unknown] = -1
    return out


def write_color_jpg(path: str | Path, rgb: np.ndarray, quality: int = 95) -> None:
    """Write ``uint8 [H, W, 3]`` as JPEG with fixed encoder settings (same pixels give the same bytes)."""
    Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8), "RGB").save(
        path, format="JPEG", quality=quality, subsampling=0, optimize=False, progressive=False
    )


def write_depth_png(path: str | Path, depth_m: np.ndarray, scale: float) -> None:
    """Write ``float32 [H, W]`` metres as a 16-bit PNG of ``round(depth * scale)``; 0 stays invalid."""
    raw = np.clip(np.rint(np.nan_to_num(depth_m, nan=0.0) * scale), 0, 65535).astype(np.uint16)
    Image.fromarray(raw).save(path, format="PNG", optimize=False)


def write_labels_png(path: str | Path, labels: np.ndarray) -> None:
    """Write ``int [H, W]`` ids (-1 unknown) as an 8-bit PNG (16-bit where an id exceeds 254)."""
    labels = np.asarray(labels)
    if labels.max(initial=0) < 255:
        raw = np.where(labels < 0, 255, labels).astype(np.uint8)
    else:
        raw = np.where(labels < 0, 65535, labels).astype(np.uint16)
    Image.fromarray(raw).save(path, format="PNG", optimize=False)
