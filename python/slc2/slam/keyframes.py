"""The keyframe ray store: a random share of each keyframe's pixels, kept for global bundle adjustment.

Growth: ``store_fraction * H * W`` rays per keyframe (pixel (2 floats), rgb (3), depth (1), label (1 int64),
keyframe id (1 int64): 40 bytes a ray). With ``store_max_rays`` set, adding a keyframe past the cap thins
every keyframe's rays uniformly (each keeps the same share), so old places stay represented.
"""

from __future__ import annotations

import torch

from .batch import RayBatch
from .frames import FrameTensors


class KeyframeStore:
    """Rays of all keyframes, with their keyframe ids.

    Args:
        fraction: share of a keyframe's valid-depth pixels stored.
        max_rays: cap on stored rays (0: none).
    """

    def __init__(self, fraction: float, max_rays: int = 0) -> None:
        self.fraction = float(fraction)
        self.max_rays = int(max_rays)
        self.pixels = torch.empty(0, 2)
        self.rgb = torch.empty(0, 3)
        self.depth = torch.empty(0)
        self.labels = torch.empty(0, dtype=torch.int64)
        self.kf = torch.empty(0, dtype=torch.int64)
        self.has_labels = False

    def __len__(self) -> int:
        return int(self.depth.shape[0])

    def add(self, frame: FrameTensors, kf_id: int, gen: torch.Generator) -> None:
        """Store a random ``fraction`` of the frame's valid-depth pixels as keyframe ``kf_id``."""
        valid = torch.nonzero(frame.depth.reshape(-1).cpu() > 0)[:, 0]
        n = max(1, int(round(self.fraction * valid.numel())))
        pick = valid[torch.randperm(valid.numel(), generator=gen)[:n]]
        w = frame.depth.shape[1]
        v, u = pick // w, pick % w
        self.pixels = torch.cat([self.pixels, torch.stack([u, v], 1).to(torch.float32)])
        self.rgb = torch.cat([self.rgb, frame.rgb.cpu()[v, u]])
        self.depth = torch.cat([self.depth, frame.depth.cpu()[v, u]])
        lab = frame.labels.cpu()[v, u] if frame.labels is not None else torch.full((n,), -1, dtype=torch.int64)
        self.has_labels = self.has_labels or frame.labels is not None
        self.labels = torch.cat([self.labels, lab])
        self.kf = torch.cat([self.kf, torch.full((n,), kf_id, dtype=torch.int64)])
        if self.max_rays and len(self) > self.max_rays:
            keep = torch.randperm(len(self), generator=gen)[: self.max_rays].sort().values
            for name in ("pixels", "rgb", "depth", "labels", "kf"):
                setattr(self, name, getattr(self, name)[keep])

    def sample(self, n: int, gen: torch.Generator, device="cpu") -> tuple[RayBatch, torch.Tensor]:
        """``n`` stored rays drawn uniformly (with replacement): the batch (on ``device``) and its keyframe
        ids ``[n]``. The store itself stays in CPU memory."""
        idx = torch.randint(0, len(self), (n,), generator=gen)
        labels = self.labels[idx].to(device) if self.has_labels else None
        batch = RayBatch(self.pixels[idx].to(device), self.rgb[idx].to(device), self.depth[idx].to(device), labels)
        return batch, self.kf[idx].to(device)

    def state_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("pixels", "rgb", "depth", "labels", "kf")} | {
            "has_labels": self.has_labels, "fraction": self.fraction, "max_rays": self.max_rays,
        }

    def load_state_dict(self, s: dict) -> None:
        for k in ("pixels", "rgb", "depth", "labels", "kf"):
            setattr(self, k, s[k])
        self.has_labels, self.fraction, self.max_rays = bool(s["has_labels"]), float(s["fraction"]), int(s["max_rays"])

    @property
    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in (self.pixels, self.rgb, self.depth, self.labels, self.kf))


class KeyframeHierarchy:
    """Covisible and place frames among the keyframes, and each keyframe's anchor (SLC2-SLAM's hierarchy).

    Chosen by depth overlap under the *estimated* poses (``slc2.geometry.overlap.frame_overlap``): a keyframe
    is covisible when its overlap with the last covisible frame is below ``tau_covis``, a place frame when its
    overlap with every place frame is below ``tau_place`` (a place frame is always covisible too; the first
    keyframe is both). Each keyframe's anchor is itself when covisible, else the last covisible frame; a loop
    correction moves a keyframe rigidly with its anchor (``slc2.loop.closer.propagate``).
    """

    def __init__(self, tau_covis: float, tau_place: float, depth_tol: float, step: int) -> None:
        self.tau_covis, self.tau_place, self.depth_tol, self.step = tau_covis, tau_place, depth_tol, step
        self.covisible: list[int] = []
        self.places: list[int] = []
        self.anchors: list[int] = []

    def classify(self, kf: int, view, view_of) -> tuple[bool, bool, float]:
        """Decide keyframe ``kf`` (the next one, ``len(anchors)``) from its ``DepthView`` and ``view_of(k)``
        (the view of keyframe ``k``); returns ``(covisible, place, overlap with the last covisible frame)``.
        Records nothing: :meth:`add` does."""
        from ..geometry.overlap import frame_overlap

        if kf != len(self.anchors):
            raise ValueError(f"KeyframeHierarchy: keyframe {kf} out of order (expected {len(self.anchors)})")
        if not self.covisible:
            return True, True, 0.0
        ov = frame_overlap(view, view_of(self.covisible[-1]), self.depth_tol)
        place = all(frame_overlap(view, view_of(p), self.depth_tol) < self.tau_place for p in self.places)
        return (ov < self.tau_covis) or place, place, ov

    def add(self, kf: int, covisible: bool, place: bool) -> None:
        if covisible:
            self.covisible.append(kf)
        if place:
            self.places.append(kf)
        self.anchors.append(kf if covisible else self.covisible[-1])

    def state_dict(self) -> dict:
        return {"covisible": list(self.covisible), "places": list(self.places), "anchors": list(self.anchors)}

    def load_state_dict(self, s: dict) -> None:
        self.covisible, self.places, self.anchors = list(s["covisible"]), list(s["places"]), list(s["anchors"])
