"""slc2's own folder layout for an RGB-D recording (``--kind folder``), and the writer behind ``slc2 convert``.

Layout::

    intrinsics.json     (or intrinsics.yaml / .yml) fx, fy, cx, cy (pixels), width, height (pixels),
                        depth_scale (raw depth units per metre: 1000 for millimetres, 5000 for TUM);
                        optional fps (timestamps without timestamps.txt; 30), class_names (semantic ids),
                        bounds ([[xmin, ymin, zmin], [xmax, ymax, zmax]], metres), name
    color/NAME.png|jpg  8-bit colour, one per frame
    depth/NAME.png      16-bit single-channel depth, 0 = invalid, registered to colour (same size)
    timestamps.txt      optional: one time in seconds per frame, in frame order (# comments)
    semantic/NAME.png   optional: class ids (8 or 16 bit; 255 / 65535 unknown)
    poses.txt           optional ground truth: one camera-to-world pose per frame, 16 numbers row-major
                        (OpenCV camera axes), "nan" x 16 where unknown; used for metrics only
    mesh.ply            optional ground-truth mesh (metrics only)

Frames are the files of ``depth/`` in natural name order; colour and masks pair by the same name stem. Where
every stem is a number, frames are numbered by it, so a missing file keeps its frame's place (named by the
bad-frame policy) instead of renumbering the rest.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from .dataset import FrameFiles, RGBDDataset, check_intrinsics, frame_numbers, natural_key
from .errors import DatasetError
from .frame import DatasetInfo

__all__ = ["FolderDataset", "INTRINSICS_KEYS", "write_folder"]

INTRINSICS_KEYS = ("fx", "fy", "cx", "cy", "width", "height", "depth_scale")
_INTRINSICS_FILES = ("intrinsics.json", "intrinsics.yaml", "intrinsics.yml")
_COLOR_SUFFIXES = (".png", ".jpg", ".jpeg")


def intrinsics_file(root: Path) -> Path | None:
    """The folder's intrinsics file, or None."""
    return next((root / n for n in _INTRINSICS_FILES if (root / n).is_file()), None)


def read_intrinsics(path: Path) -> dict:
    """The intrinsics file as a dict, every required key present and in range (DatasetError naming it)."""
    try:
        text = path.read_text()
        if path.suffix == ".json":
            meta = json.loads(text)
        else:
            import yaml

            meta = yaml.safe_load(text)
    except (OSError, ValueError) as exc:  # JSONDecodeError is a ValueError
        raise DatasetError(path, f"not readable ({exc})") from None
    except Exception as exc:  # yaml.YAMLError and its subclasses
        from .._yaml import yaml_error_text

        raise DatasetError(path, yaml_error_text(exc)) from None
    if not isinstance(meta, dict):
        raise DatasetError(path, f"expected a mapping with keys {', '.join(INTRINSICS_KEYS)}")
    for key in INTRINSICS_KEYS:
        if key not in meta:
            raise DatasetError(path, f"missing key {key!r} (needs {', '.join(INTRINSICS_KEYS)})")
        v = meta[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise DatasetError(path, f"{key}: expected a number, got {v!r}")
        if key in ("fx", "fy", "width", "height", "depth_scale") and v <= 0:
            raise DatasetError(path, f"{key}: must be > 0, got {v}")
        if key in ("width", "height") and float(v) != int(v):
            raise DatasetError(path, f"{key}: must be a whole number of pixels, got {v}")
    fps = meta.get("fps", 30.0)
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not fps > 0:
        raise DatasetError(path, f"fps: must be a number > 0, got {fps!r}")
    names = meta.get("class_names", [])
    if not isinstance(names, list):
        raise DatasetError(path, f"class_names: expected a list of names, got {names!r}")
    if meta.get("bounds") is not None:
        b = np.asarray(meta["bounds"], dtype=np.float64) if isinstance(meta["bounds"], list) else None
        if b is None or b.shape != (2, 3) or not np.all(b[1] > b[0]):
            raise DatasetError(path, f"bounds: expected [[xmin, ymin, zmin], [xmax, ymax, zmax]], got {meta['bounds']!r}")
    return meta


def _stems(folder: Path, suffixes: tuple[str, ...]) -> dict[str, Path]:
    return {p.stem: p for p in folder.iterdir() if p.suffix.lower() in suffixes and p.is_file()}


def read_timestamps(path: Path, n: int) -> list[float]:
    """``n`` times in seconds from a one-per-line file (DatasetError naming a bad line or count)."""
    vals = []
    for k, line in enumerate(path.read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        try:
            vals.append(float(line.split()[-1]))
        except ValueError:
            raise DatasetError(path, f"line {k}: {line!r} is not a time in seconds") from None
    if len(vals) != n:
        raise DatasetError(path, f"has {len(vals)} times but depth/ has {n} frames")
    if any(b <= a for a, b in zip(vals, vals[1:])):
        raise DatasetError(path, "times must increase strictly")
    return vals


def read_poses(path: Path, n: int) -> list[tuple[np.ndarray | None, str | None]]:
    """``n`` poses (16 numbers a line; all-NaN = unknown) as ``(pose, None)`` or ``(None, problem)``."""
    rows = [ln for ln in path.read_text().splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if len(rows) != n:
        raise DatasetError(path, f"has {len(rows)} poses but depth/ has {n} frames")
    out = []
    for k, line in enumerate(rows, 1):
        try:
            vals = np.array(line.split(), dtype=np.float64)
        except ValueError:
            out.append((None, f"line {k} is not numbers"))
            continue
        if vals.size != 16:
            out.append((None, f"line {k} has {vals.size} numbers, expected 16"))
        elif np.isnan(vals).all():
            out.append((None, None))
        else:
            out.append((vals.reshape(4, 4), None))
    return out


class FolderDataset(RGBDDataset):
    """A recording in slc2's folder layout (see the module docstring).

    Args:
        root: the folder holding ``intrinsics.json|yaml``, ``color/`` and ``depth/``.
        **options: shared options of :class:`RGBDDataset`.
    """

    @staticmethod
    def detect(root: Path) -> bool:
        return (root / "color").is_dir() and (root / "depth").is_dir() and intrinsics_file(root) is not None

    def __init__(self, root: str | Path, **options):
        from .imageio import image_size

        root = Path(root)
        ipath = intrinsics_file(root)
        if ipath is None:
            raise DatasetError(root / "intrinsics.json", "file not found (the folder layout needs intrinsics.json "
                               f"or intrinsics.yaml with {', '.join(INTRINSICS_KEYS)})")
        meta = read_intrinsics(ipath)
        for sub in ("color", "depth"):
            if not (root / sub).is_dir():
                raise DatasetError(root / sub, "folder not found")
        depths = _stems(root / "depth", (".png",))
        if not depths:
            raise DatasetError(root / "depth", "no .png depth images")
        colours = _stems(root / "color", _COLOR_SUFFIXES)
        # a missing colour file is named with the extension the folder's colour files have (000003.jpg)
        suffixes = [p.suffix for p in colours.values()]
        ext = max(sorted(set(suffixes)), key=suffixes.count) if suffixes else ".png"
        numeric = all(s.isdigit() for s in depths)
        if numeric:
            names = frame_numbers({int(s): s for s in depths})
        else:
            names = sorted(depths, key=lambda s: natural_key(Path(s)))
        sem_dir = root / "semantic"
        masks = _stems(sem_dir, (".png", ".npy")) if sem_dir.is_dir() and options.get("semantics") is None else None
        n = len(names)
        stamps = (read_timestamps(root / "timestamps.txt", n) if (root / "timestamps.txt").is_file()
                  else [i / float(meta.get("fps", 30.0)) for i in range(n)])
        poses = read_poses(root / "poses.txt", n) if (root / "poses.txt").is_file() else [(None, None)] * n
        files = []
        for i, name in enumerate(names):
            pose, problem = poses[i]
            files.append(FrameFiles(
                color=colours.get(name, root / "color" / f"{name}{ext}"),
                depth=depths.get(name, root / "depth" / f"{name}.png"),
                timestamp=float(stamps[i]), pose=pose, pose_error=problem,
                pose_source=f"{root / 'poses.txt'} line {i + 1}",
                labels=None if masks is None else masks.get(name, sem_dir / f"{name}.png"),
            ))
        first = next((f.depth for f in files if f.depth.is_file()), None)
        if first is not None:
            h, w = image_size(first)
            if (h, w) != (int(meta["height"]), int(meta["width"])):
                raise DatasetError(ipath, f"width x height is {int(meta['width'])}x{int(meta['height'])} but "
                                   f"{first.name} is {w}x{h}")
        info = DatasetInfo(name=str(meta.get("name") or f"folder/{root.name}"), root=root,
                           class_names=[str(c) for c in meta.get("class_names", [])])
        if meta.get("bounds") is not None:
            info.bounds = np.asarray(meta["bounds"], np.float64)
        if (root / "mesh.ply").is_file():
            info.mesh_path = root / "mesh.ply"
        K = check_intrinsics([[float(meta["fx"]), 0.0, float(meta["cx"])], [0.0, float(meta["fy"]), float(meta["cy"])],
                              [0.0, 0.0, 1.0]], ipath)
        super().__init__(info, files, K, depth_scale=float(meta["depth_scale"]), **options)


# ------------------------------------------------------------------------------------------ writer
def write_folder(ds: RGBDDataset, out: str | Path, *, progress=None) -> Path:
    """Write ``ds`` (every frame, as loaded) into the folder layout at ``out``, atomically.

    Colour is written as PNG (lossless: the frames read back equal the source's decoded frames), depth as
    16-bit PNG of ``round(depth * depth_scale)`` with the source's scale (so a 16-bit source's raw values
    come back exactly), masks as PNG ids, ground truth in ``poses.txt``, a GT mesh copied as ``mesh.ply``.
    Everything goes into a hidden temp folder beside ``out`` that is renamed to ``out`` at the end; ``out``
    must not exist.

    Args:
        progress: called with ``(done, total)`` after each frame, or None.
    """
    from .imageio import write_depth_png, write_labels_png

    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out} already exists")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-{os.getpid()}-", dir=out.parent))
    try:
        from PIL import Image

        for sub in ("color", "depth"):
            (tmp / sub).mkdir()
        scale = float(ds.info.depth_scale) if ds.info.depth_scale and ds.info.depth_scale > 1 else 1000.0
        stamps, pose_rows, has_sem, has_pose = [], [], False, False
        width = max(6, len(str(len(ds) - 1)))
        for i in range(len(ds)):
            f = ds[i]
            name = f"{i:0{width}d}"
            Image.fromarray(f.rgb).save(tmp / "color" / f"{name}.png", format="PNG", optimize=False)
            write_depth_png(tmp / "depth" / f"{name}.png", f.depth, scale)
            if f.semantics is not None:
                if not has_sem:
                    (tmp / "semantic").mkdir()
                    has_sem = True
                write_labels_png(tmp / "semantic" / f"{name}.png", f.semantics)
            stamps.append(f"{f.timestamp!r}")
            has_pose |= f.pose is not None
            p = np.full(16, np.nan) if f.pose is None else np.asarray(f.pose, np.float64).ravel()
            pose_rows.append(" ".join(repr(float(x)) for x in p))
            if progress is not None:
                progress(i + 1, len(ds))
        K = ds.K
        h, w = ds.size
        meta = {"name": f"folder/{out.name}", "fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]),
                "cy": float(K[1, 2]), "width": int(w), "height": int(h), "depth_scale": scale,
                "source": f"{ds.info.name} ({ds.info.root})"}
        if ds.info.class_names:
            meta["class_names"] = list(ds.info.class_names)
        if ds.info.bounds is not None:
            meta["bounds"] = np.asarray(ds.info.bounds, np.float64).tolist()
        (tmp / "intrinsics.json").write_text(json.dumps(meta, indent=2) + "\n")
        (tmp / "timestamps.txt").write_text("# seconds, one per frame\n" + "\n".join(stamps) + "\n")
        if has_pose:
            (tmp / "poses.txt").write_text("\n".join(pose_rows) + "\n")
        if ds.info.mesh_path is not None and Path(ds.info.mesh_path).is_file():
            shutil.copyfile(ds.info.mesh_path, tmp / "mesh.ply")
        os.chmod(tmp, 0o755)
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
