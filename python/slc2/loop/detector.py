"""Loop detection from the map's shared latent codes: a place database, VLAD retrieval, validation.

Each place frame keeps only its sampled pixels as camera-frame points (and their labels). The map keeps
learning, so place descriptors are recomputed from those points, moved by the places' *current* estimated
poses and read from the hash grid's no-grad path (``grid.read``; points outside the map's bounds are dropped):
lookups only, no rendering. All of them when the codebook is updated (a new place frame), and at every query
the ``shortlist`` places nearest by those cached descriptors, which are then re-ranked by their fresh ones
(:func:`shortlist_and_retrieve`). Retrieval leaves out places within ``exclude_recent`` frames of the query; a candidate is then validated under the estimated
poses: depth overlap (``slc2.geometry.overlap``) and per-point semantic agreement (the share of query samples
with a candidate sample within ``semantic_radius`` whose labels agree; the paper's code compares the *sets*
of class ids instead, which any two rooms with a wall and a floor pass).

Ground truth never enters: every pose here is the SLAM's estimate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..geometry.camera import backproject_depth
from ..geometry.overlap import frame_overlap, make_view
from .config import LoopConfig
from .sampling import stratified_sample
from .vlad import codebook, vlad_batch

__all__ = ["FrameSamples", "sample_frame", "PlaceDatabase", "read_codes", "transform", "semantic_agreement",
           "validate"]


@dataclass
class FrameSamples:
    """A frame's sampled pixels.

    Attributes:
        pixels: ``int64 [M, 2]`` (u, v). points: ``float32 [M, 3]`` camera-frame surface points.
        labels: ``int64 [M]`` semantic region of each sample.
    """

    pixels: np.ndarray
    points: torch.Tensor
    labels: torch.Tensor


def sample_frame(depth: np.ndarray, K: np.ndarray, labels: np.ndarray, cfg: LoopConfig, seed: int) -> FrameSamples:
    """Stratified samples of the valid-depth pixels of ``depth [H, W]`` by ``labels [H, W]`` (one region for
    the ``random`` source: pass zeros), back-projected to the camera frame."""
    valid = np.isfinite(depth) & (depth > 0)
    px = stratified_sample(labels, valid, cfg.samples, cfg.min_per_region, seed)
    cam = backproject_depth(np.where(valid, depth, 0).astype(np.float64), np.asarray(K, np.float64))
    u, v = px[:, 0], px[:, 1]
    return FrameSamples(px, torch.from_numpy(cam[v, u].astype(np.float32)),
                        torch.from_numpy(np.asarray(labels)[v, u].astype(np.int64)))


def transform(points: torch.Tensor, poses: torch.Tensor) -> torch.Tensor:
    """Camera points ``[N, 3]`` to world by per-point poses ``[N, 4, 4]`` (or one ``[4, 4]``)."""
    if poses.dim() == 2:
        return points @ poses[:3, :3].T + poses[:3, 3]
    return torch.einsum("nij,nj->ni", poses[:, :3, :3], points) + poses[:, :3, 3]


def read_codes(field, world: torch.Tensor, levels: tuple = ()) -> tuple[torch.Tensor, torch.Tensor]:
    """Hash-grid codes ``[N, L*F]`` at world points ``[N, 3]`` and the in-bounds mask ``[N]`` (no gradient)."""
    dev = field.lo.device
    codes, ok = field.grid.read(field.normalise(world.to(dev)), list(levels) if levels else None)
    return codes.cpu(), ok.cpu()


def render_labels(field, world: torch.Tensor) -> torch.Tensor:
    """SemNet's argmax ``int64 [N]`` at world points (the ``rendered`` source)."""
    with torch.no_grad():
        out = field(world.to(field.lo.device))
    return out["logits"].argmax(-1).cpu()


class PlaceDatabase:
    """Place frames' sample points (camera frame), labels and keyframe ids, and the VLAD codebook."""

    def __init__(self) -> None:
        self.kf: list[int] = []  # keyframe index of each place
        self.frames: list[int] = []  # dataset frame index of each place
        self.points = torch.empty(0, 3)
        self.labels = torch.empty(0, dtype=torch.int64)
        self.group = torch.empty(0, dtype=torch.int64)
        self.centres: torch.Tensor | None = None
        self.cached: torch.Tensor | None = None  # [P, K*D] every place's VLAD at the last codebook update
        self.kmeans_iters_run: list[int] = []

    def __len__(self) -> int:
        return len(self.kf)

    def add(self, kf: int, frame: int, samples: FrameSamples) -> None:
        self.points = torch.cat([self.points, samples.points.float()])
        self.labels = torch.cat([self.labels, samples.labels])
        self.group = torch.cat([self.group, torch.full((len(samples.points),), len(self.kf), dtype=torch.int64)])
        self.kf.append(int(kf))
        self.frames.append(int(frame))

    def world(self, kf_poses: torch.Tensor) -> torch.Tensor:
        """``[N, 3]`` every place sample in the world under the current keyframe poses ``[K, 4, 4]``."""
        kf = torch.as_tensor(self.kf, dtype=torch.int64)[self.group]
        return transform(self.points, kf_poses.float()[kf])

    def update_codebook(self, field, kf_poses: torch.Tensor, cfg: LoopConfig, seed: int) -> int:
        """k-means on the current codes of every place sample, warm-started; returns the iterations run."""
        codes, ok = read_codes(field, self.world(kf_poses), cfg.levels)
        if not bool(ok.any()):
            return 0
        train = codes[ok]
        if len(train) > cfg.kmeans_points:  # a fixed-seed subset: k-means cost stays bounded as places grow
            g = torch.Generator().manual_seed(int(seed))
            train = train[torch.randperm(len(train), generator=g)[: cfg.kmeans_points]]
        self.centres, it = codebook(train, cfg.codebook_size, cfg.kmeans_iters, self.centres, seed)
        self.kmeans_iters_run.append(it)
        self.cached = vlad_batch(codes[ok], self.group[ok], self.centres, len(self))
        return it

    def descriptors(self, field, kf_poses: torch.Tensor, cfg: LoopConfig, places=None) -> torch.Tensor:
        """``[P', K*D]`` VLAD of the place frames ``places`` (indices; None: all) from the current map."""
        idx = torch.arange(len(self)) if places is None else torch.as_tensor(places, dtype=torch.int64)
        sel = torch.isin(self.group, idx)
        kf = torch.as_tensor(self.kf, dtype=torch.int64)[self.group[sel]]
        codes, ok = read_codes(field, transform(self.points[sel], kf_poses.float()[kf]), cfg.levels)
        remap = torch.full((len(self),), -1, dtype=torch.int64)
        remap[idx] = torch.arange(len(idx))
        return vlad_batch(codes[ok], remap[self.group[sel][ok]], self.centres, len(idx))

    def state_dict(self) -> dict:
        return {"kf": list(self.kf), "frames": list(self.frames), "points": self.points, "labels": self.labels,
                "group": self.group, "centres": self.centres if self.centres is not None else torch.empty(0),
                "cached": self.cached if self.cached is not None else torch.empty(0),
                "kmeans_iters_run": list(self.kmeans_iters_run)}

    def load_state_dict(self, s: dict) -> None:
        self.kf, self.frames = list(s["kf"]), list(s["frames"])
        self.points, self.labels, self.group = s["points"], s["labels"], s["group"]
        self.centres = s["centres"] if s["centres"].numel() else None
        self.cached = s["cached"] if s["cached"].numel() else None
        self.kmeans_iters_run = list(s["kmeans_iters_run"])


def query_descriptor(field, samples: FrameSamples, pose: torch.Tensor, centres: torch.Tensor,
                     cfg: LoopConfig) -> torch.Tensor:
    """``[K*D]`` VLAD of a query frame's samples at its estimated pose."""
    codes, ok = read_codes(field, transform(samples.points, pose.float()), cfg.levels)
    return vlad_batch(codes[ok], torch.zeros(int(ok.sum()), dtype=torch.int64), centres, 1)[0]


def shortlist_and_retrieve(field, db: "PlaceDatabase", query: torch.Tensor, kf_poses: torch.Tensor,
                           query_frame: int, cfg: LoopConfig,
                           allowed: torch.Tensor | None = None) -> list[tuple[int, float]]:
    """Top-k places for a query descriptor: a shortlist of ``shortlist`` places by the descriptors cached at
    the last codebook update, whose descriptors are then recomputed from the current map and re-ranked
    (:func:`retrieve`). Recomputing every place at every query costs ~P x M grid reads and VLAD assignments
    (measured 320 ms for 100 places under load, benchmarks/history/loop-closure.md); the shortlist bounds it.
    ``allowed``: ``bool [P]`` places that may be retrieved at all (default all)."""
    if db.cached is None or len(db) == 0:
        return []
    first = retrieve(query, db.cached, db.frames, query_frame, cfg, k=cfg.shortlist, allowed=allowed)
    if not first:
        return []
    idx = [i for i, _ in first]
    fresh = db.descriptors(field, kf_poses, cfg, idx)
    second = retrieve(query, fresh, [db.frames[i] for i in idx], query_frame, cfg,
                      allowed=None if allowed is None else allowed[idx])
    return [(idx[j], d) for j, d in second]


def retrieve(query: torch.Tensor, places: torch.Tensor, place_frames: list[int], query_frame: int,
             cfg: LoopConfig, k: int | None = None, allowed: torch.Tensor | None = None) -> list[tuple[int, float]]:
    """The ``k`` (default ``top_k``) nearest places ``(index, distance)`` by descriptor distance, nearest
    first, leaving out places within ``exclude_recent`` frames of ``query_frame``, those farther than
    ``max_distance`` and those not ``allowed`` (``bool [P]``, default all)."""
    if places.shape[0] == 0:
        return []
    d = torch.linalg.vector_norm(places - query[None], dim=1)
    old = torch.as_tensor(place_frames) <= query_frame - cfg.exclude_recent
    if allowed is not None:
        old = old & torch.as_tensor(allowed, dtype=torch.bool)
    d = torch.where(old & (d <= cfg.max_distance), d, torch.full_like(d, float("inf")))
    k = min(cfg.top_k if k is None else k, int(torch.isfinite(d).sum()))
    if k == 0:
        return []
    val, idx = torch.topk(d, k, largest=False)
    return [(int(i), float(v)) for i, v in zip(idx, val)]


def semantic_agreement(q_world: torch.Tensor, q_labels: torch.Tensor, p_world: torch.Tensor,
                       p_labels: torch.Tensor, radius: float) -> tuple[float, int]:
    """Share of query samples ``[Nq, 3]`` whose nearest candidate sample ``[Np, 3]`` lies within ``radius``
    and carries the same label, among those that have one; and how many had one (0: share 0)."""
    if len(q_world) == 0 or len(p_world) == 0:
        return 0.0, 0
    d = torch.cdist(q_world.float(), p_world.float())
    dmin, j = d.min(1)
    near = dmin <= radius
    n = int(near.sum())
    if n == 0:
        return 0.0, 0
    return float((q_labels[near] == p_labels[j[near]]).float().mean()), n


def validate(q_depth: np.ndarray, p_depth: np.ndarray, K: np.ndarray, q_pose: np.ndarray, p_pose: np.ndarray,
             q_world: torch.Tensor, q_labels: torch.Tensor, p_world: torch.Tensor, p_labels: torch.Tensor,
             cfg: LoopConfig) -> dict:
    """Overlap and semantic agreement of a query and a candidate under their estimated poses.

    Returns ``{"overlap", "semantic", "semantic_points", "ok", "rejected"}`` (``rejected`` names the first
    failed test, or is None)."""
    ov = frame_overlap(make_view(q_depth, K, q_pose, step=cfg.overlap_step),
                       make_view(p_depth, K, p_pose, step=cfg.overlap_step), cfg.validate_depth_tol)
    sem, n = semantic_agreement(q_world, q_labels, p_world, p_labels, cfg.semantic_radius)
    reason = None
    if ov < cfg.min_overlap:
        reason = f"overlap {ov:.3f} < {cfg.min_overlap}"
    elif sem < cfg.min_semantic:
        reason = f"semantic agreement {sem:.3f} < {cfg.min_semantic}"
    return {"overlap": ov, "semantic": sem, "semantic_points": n, "ok": reason is None, "rejected": reason}
