"""Replica (Straub et al., "The Replica Dataset: A Digital Replica of Indoor Spaces", arXiv 2019) as rendered
and distributed by NICE-SLAM (Zhu et al., CVPR 2022), and the output of ``slc2 synth`` (same layout).

Layout: ``results/frameXXXXXX.jpg``, ``results/depthXXXXXX.png`` (uint16, 6553.5 units per metre),
``traj.txt`` (one c2w per line, 16 numbers row-major, OpenCV axes). Optional: ``semantic/`` masks (one per
frame, see :func:`slc2.data.imageio.read_labels`), ``scene.json`` (written by ``slc2 synth``: intrinsics,
class names, bounds, mesh), ``cam_params.json`` (Co-SLAM style ``{"camera": {w, h, fx, fy, cx, cy, scale}}``,
here or one folder up).

Frames are numbered by their file names (``traj.txt`` line ``i`` is frame ``i``): a missing depth or colour
file keeps its frame's place and timestamp and is reported by the bad-frame policy, never renumbered.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from .dataset import FrameFiles, RGBDDataset, check_intrinsics, frame_numbers, list_masks, majority_suffix
from .errors import DatasetError
from .frame import DatasetInfo

#: NICE-SLAM's Replica camera (1200x680).
REPLICA_K = np.array([[600.0, 0.0, 599.5], [0.0, 600.0, 339.5], [0.0, 0.0, 1.0]])
REPLICA_DEPTH_SCALE = 6553.5
_ANY = re.compile(r"^(depth|frame)(\d+)\.(?:png|jpg)$")


def _load_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DatasetError(path, f"not readable JSON ({exc})") from None


def _k_from(d: dict, path: Path, prefix: str) -> np.ndarray:
    """K from the ``fx``, ``fy``, ``cx``, ``cy`` of ``d`` (the ``prefix`` object of ``path``), checked; errors
    name the key as the file holds it (``camera.fx``)."""
    if not isinstance(d, dict):
        raise DatasetError(path, f"{prefix.rstrip('.')}: expected an object with fx, fy, cx, cy, got {d!r}")
    vals = {}
    for key in ("fx", "fy", "cx", "cy"):
        if key not in d:
            raise DatasetError(path, f"{prefix}{key}: missing (the intrinsics need fx, fy, cx, cy)")
        v = d[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise DatasetError(path, f"{prefix}{key}: expected a number, got {v!r}")
        vals[key] = float(v)
    K = np.array([[vals["fx"], 0.0, vals["cx"]], [0.0, vals["fy"], vals["cy"]], [0, 0, 1.0]])
    return check_intrinsics(K, path, {k: prefix + k for k in vals})


def read_traj(path: Path) -> list[np.ndarray | str]:
    """``traj.txt`` as one 4x4 c2w per line, or the problem of that line as a string."""
    if not path.is_file():
        raise DatasetError(path, "file not found")
    out: list[np.ndarray | str] = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            vals = np.array(line.split(), dtype=np.float64)
        except ValueError:
            out.append(f"line {n} is not numbers")
            continue
        out.append(vals.reshape(4, 4) if vals.size == 16 else f"line {n} has {vals.size} numbers, expected 16")
    return out


class ReplicaDataset(RGBDDataset):
    """A NICE-SLAM Replica scene folder (or a ``slc2 synth`` output).

    Args:
        root: the scene folder (holding ``results/`` and ``traj.txt``).
        K: override the intrinsics (3x3). Default: ``scene.json``, else ``cam_params.json``, else NICE-SLAM's
            1200x680 Replica camera (refused for other image sizes).
        depth_scale: raw depth units per metre; default from ``scene.json``/``cam_params.json``, else 6553.5.
        fps: frame rate for timestamps (``source_index / fps``).
        **options: shared options of :class:`RGBDDataset`.
    """

    @staticmethod
    def detect(root: Path) -> bool:
        res = root / "results"
        return res.is_dir() and any(res.glob("depth*.png")) and (root / "traj.txt").exists()

    def __init__(self, root: str | Path, K: np.ndarray | None = None, depth_scale: float | None = None,
                 fps: float = 30.0, **options):
        root = Path(root)
        res = root / "results"
        if not res.is_dir():
            raise DatasetError(res, "folder not found (Replica layout needs results/)")
        found: dict[int, str] = {}
        colours = []
        for p in res.iterdir():
            if m := _ANY.match(p.name):
                found[int(m.group(2))] = m.group(2)
                if m.group(1) == "frame":
                    colours.append(p)
        numbered = frame_numbers(found)
        ext = majority_suffix(colours, (".jpg", ".png"))
        traj_path = root / "traj.txt"
        traj = read_traj(traj_path)
        if numbered and len(traj) != len(numbered):
            raise DatasetError(traj_path, f"has {len(traj)} poses but results/ numbers {len(numbered)} frames "
                               f"({numbered[0]} to {numbered[-1]})")

        meta: dict = {}
        info = DatasetInfo(name=f"replica/{root.name}", root=root)
        scene_json = root / "scene.json"
        cam_file = next((p for p in (root / "cam_params.json", root.parent / "cam_params.json") if p.is_file()), None)
        if scene_json.is_file():
            meta = _load_json(scene_json)
            info.name = f"synth/{root.name}"
            info.class_names = [str(c) for c in meta.get("class_names", [])]
            if meta.get("bounds") is not None:
                info.bounds = np.asarray(meta["bounds"], dtype=np.float64).reshape(2, 3)
            if meta.get("mesh"):
                mesh = root / meta["mesh"]
                if not mesh.is_file():
                    raise DatasetError(mesh, "mesh named in scene.json not found")
                info.mesh_path = mesh
            info.extra = meta
            if K is None:
                K = _k_from(meta.get("intrinsics", {}), scene_json, "intrinsics.")
            if depth_scale is None and "depth_scale" in meta:
                depth_scale = float(meta["depth_scale"])
        elif cam_file is not None:
            cam = _load_json(cam_file).get("camera", {})
            if K is None:
                K = _k_from(cam, cam_file, "camera.")
            if depth_scale is None and "scale" in cam:
                depth_scale = float(cam["scale"])
        if depth_scale is None:
            depth_scale = REPLICA_DEPTH_SCALE

        sem_dir = root / "semantic"
        masks = list_masks(sem_dir) if sem_dir.is_dir() and options.get("semantics") is None else None
        if masks is not None and len(masks) != len(numbered):
            raise DatasetError(sem_dir, f"has {len(masks)} masks but results/ has {len(numbered)} frames")

        files = []
        for i, num in enumerate(numbered):
            pose = traj[i]
            color = res / f"frame{num}{ext}"
            other = res / f"frame{num}{'.png' if ext == '.jpg' else '.jpg'}"
            files.append(FrameFiles(
                color=other if not color.is_file() and other.is_file() else color,
                depth=res / f"depth{num}.png", timestamp=i / float(fps),
                pose=pose if isinstance(pose, np.ndarray) else None,
                pose_error=pose if isinstance(pose, str) else None,
                pose_source=f"{traj_path} line {i + 1}",
                labels=None if masks is None else masks[i],
            ))
        if K is None:
            from .imageio import image_size

            first = next((f.depth for f in files if f.depth.is_file()), None)
            if first is not None and image_size(first) != (680, 1200):
                h, w = image_size(first)
                raise DatasetError(root, f"images are {w}x{h}, not NICE-SLAM's 1200x680, and there is no intrinsics "
                                   "file: add cam_params.json with {\"camera\": {\"w\", \"h\", \"fx\", \"fy\", "
                                   "\"cx\", \"cy\", \"scale\"}} to this folder or its parent")
            K = REPLICA_K
        super().__init__(info, files, K, depth_scale=depth_scale, **options)
