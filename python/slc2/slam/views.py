"""Rendered-versus-input images at a few keyframes, saved with a run (``views.npz``) for the report and viewer.

The map is rendered at the keyframe's estimated pose with the same depth-guided sampling the SLAM trains with
(Co-SLAM's visualisation does the same), so the images show what the map holds along each observed ray.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .._atomic import atomic_path
from ..ops.raysample import DepthSampling
from .batch import RayBatch, render_batch

__all__ = ["render_view", "keyframe_views", "save_views", "load_views"]


def _grid(h: int, w: int, max_width: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel rows and columns sampled every ``ceil(w / max_width)`` pixels (the rendered image's pixels)."""
    step = max(1, -(-w // max_width))
    return np.arange(0, h, step), np.arange(0, w, step)


@torch.no_grad()
def render_view(field, K: torch.Tensor, c2w: torch.Tensor, depth: np.ndarray, sampling: DepthSampling,
                sharpness: float, truncation: float, max_width: int = 160, chunk: int = 8192) -> dict[str, np.ndarray]:
    """Render the map on a pixel grid of one view.

    Args:
        field: the scene field. K: ``[3, 3]``. c2w: ``[4, 4]`` camera-to-world.
        depth: ``float32 [H, W]`` input depth (guides the surface samples; 0 where invalid).
        max_width: the rendered image is at most this wide (every ``ceil(W / max_width)``-th pixel).

    Returns:
        ``rgb uint8 [h, w, 3]``, ``depth float32 [h, w]`` and, with SemNet, ``labels int16 [h, w]``, plus
        ``rows``/``cols``, the source pixels sampled.
    """
    h, w = depth.shape
    rows, cols = _grid(h, w, max_width)
    vv, uu = np.meshgrid(rows, cols, indexing="ij")
    device = field.lo.device
    pix = torch.from_numpy(np.stack([uu.ravel(), vv.ravel()], 1).astype(np.float32)).to(device)
    d = torch.from_numpy(np.ascontiguousarray(depth[vv.ravel(), uu.ravel()], np.float32)).to(device)
    K = K.to(device)
    c2w = c2w.to(device).float()
    parts: dict[str, list] = {"rgb": [], "depth": [], "labels": []}
    for s in range(0, len(pix), chunk):
        batch = RayBatch(pixels=pix[s:s + chunk], rgb=torch.zeros(0), depth=d[s:s + chunk])
        out, _, _ = render_batch(field, batch, K, c2w, sampling, sharpness, truncation, semantics=True, seed=None)
        parts["rgb"].append(out["rgb"].cpu())
        parts["depth"].append(out["depth"].cpu())
        if "logits" in out:
            parts["labels"].append(out["logits"].argmax(-1).cpu())
    shape = (len(rows), len(cols))
    res = {
        "rgb": np.rint(torch.cat(parts["rgb"]).clamp(0, 1).numpy() * 255).astype(np.uint8).reshape(*shape, 3),
        "depth": torch.cat(parts["depth"]).numpy().astype(np.float32).reshape(shape),
        "rows": rows, "cols": cols,
    }
    if parts["labels"]:
        res["labels"] = torch.cat(parts["labels"]).numpy().astype(np.int16).reshape(shape)
    return res


def pick_keyframes(n_keyframes: int, count: int) -> list[int]:
    """Up to ``count`` keyframe ids spread evenly from the first to the last."""
    if n_keyframes <= 0 or count <= 0:
        return []
    return sorted({int(round(x)) for x in np.linspace(0, n_keyframes - 1, min(count, n_keyframes))})


def render_keyframe(slam, k: int, frame, max_width: int = 160) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Keyframe ``k`` of a run rendered at its estimated pose (:func:`render_at`)."""
    return render_at(slam, slam.kf_poses[k], frame, max_width)


def render_at(slam, c2w, frame, max_width: int = 160) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """A run's map rendered at pose ``c2w [4, 4]``, guided by ``frame``'s depth (depth beyond
    ``sampling.far`` counts as invalid, as the SLAM saw it); returns ``(that depth, render_view's dict)``."""
    cfg = slam.cfg
    depth = np.asarray(frame.depth, np.float32)
    depth = np.where(depth > cfg.sampling.far, np.float32(0), depth)
    c2w = torch.as_tensor(np.asarray(c2w, np.float32)) if not torch.is_tensor(c2w) else c2w
    return depth, render_view(slam.field, slam.K, c2w, depth, cfg.sampling, cfg.sharpness, cfg.truncation,
                              max_width=max_width)


def keyframe_views(slam, count: int = 4, max_width: int = 160) -> dict[str, np.ndarray]:
    """Input and rendered colour, depth and (with masks) semantics at ``count`` keyframes of a finished run.

    Returns arrays stacked over the chosen keyframes ``[N, h, w(, 3)]``: ``frames`` (dataset indices),
    ``rgb_input``/``rgb_render`` uint8, ``depth_input``/``depth_render`` float32 metres (input 0 = invalid)
    and, where both exist, ``labels_input``/``labels_render`` int16 (-1 unknown).
    """
    keys = pick_keyframes(len(slam.kf_frames), count)
    rows: dict[str, list] = {}
    for k in keys:
        d = slam.kf_frames[k]
        frame = slam.view[d]
        depth, r = render_keyframe(slam, k, frame, max_width)
        sel = np.ix_(r["rows"], r["cols"])
        got = {"frames": np.int64(d), "rgb_input": np.asarray(frame.rgb)[sel], "rgb_render": r["rgb"],
               "depth_input": depth[sel], "depth_render": r["depth"]}
        if frame.semantics is not None and "labels" in r:
            got["labels_input"] = np.asarray(frame.semantics)[sel].astype(np.int16)
            got["labels_render"] = r["labels"]
        for name, v in got.items():
            rows.setdefault(name, []).append(v)
    return {name: np.stack(v) for name, v in rows.items() if len(v) == len(keys)}


def save_views(path: str | Path, views: dict[str, np.ndarray]) -> None:
    """Write the views as a compressed ``.npz`` atomically (nothing is written for an empty set)."""
    if not views:
        return
    with atomic_path(path, suffix=".npz") as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **views)


def load_views(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays of a ``views.npz`` (no pickles)."""
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}
