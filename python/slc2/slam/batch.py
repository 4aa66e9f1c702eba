"""One batch of rays through the map: sample, query the field, render, score. Shared by tracking and mapping."""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import torch
from torch.profiler import record_function

from ..model.field import SceneField
from ..model.losses import LossWeights, slam_losses
from ..model.render import render_along_rays, sdf_to_weights
from ..ops.raysample import DepthSampling, rays_and_samples


@dataclass
class RayBatch:
    """Targets of a batch of pixels.

    Attributes:
        pixels: ``[R, 2]`` float (u, v) pixel coordinates.
        rgb: ``[R, 3]`` in [0, 1]. depth: ``[R]`` metres (0 invalid). labels: ``[R]`` int64 (-1 unknown) or None.
    """

    pixels: torch.Tensor
    rgb: torch.Tensor
    depth: torch.Tensor
    labels: torch.Tensor | None = None

    def targets(self) -> dict[str, torch.Tensor]:
        out = {"rgb": self.rgb, "depth": self.depth}
        if self.labels is not None:
            out["labels"] = self.labels
        return out


@functools.lru_cache(maxsize=16)
def _depth_sampling(s: DepthSampling, perturb: bool) -> DepthSampling:
    return dataclasses.replace(s, perturb=perturb)


def render_batch(
    field: SceneField,
    batch: RayBatch,
    K: torch.Tensor,
    c2w: torch.Tensor,
    sampling: DepthSampling,
    sharpness: float,
    truncation: float,
    semantics: bool = True,
    seed: int | None = None,
) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
    """Render a batch of rays.

    Args:
        c2w: ``[4, 4]`` shared pose or ``[R, 4, 4]`` one per ray (differentiable).
        seed: jitter seed for perturbed sampling (an explicit integer: no host sync), or None for the
            stratum centres.

    Returns:
        ``(rendered, sdf [R, S], t [R, S])``; ``rendered`` has ``rgb``, ``depth``, ``depth_var`` and, with
        semantics, ``logits``.
    """
    with record_function("slc2/raygen"):
        rays = rays_and_samples(batch.pixels, K, c2w, batch.depth, _depth_sampling(sampling, seed is not None),
                                seed=seed)
    r, s = rays.t.shape
    out = field(rays.points.reshape(-1, 3), semantics=semantics)
    with record_function("slc2/render"):
        sdf = out["sdf"].reshape(r, s)
        w = sdf_to_weights(sdf, rays.t, sharpness, truncation)
        values = {"rgb": out["rgb"].reshape(r, s, 3)}
        if "logits" in out:
            values["logits"] = out["logits"].reshape(r, s, -1)
        return render_along_rays(w, rays.t, values), sdf, rays.t


def batch_loss(field, batch, K, c2w, sampling, weights: LossWeights, sharpness, truncation, semantics=True, seed=None):
    """:func:`render_batch` then :func:`slc2.model.losses.slam_losses`: ``(total, terms)``."""
    rendered, sdf, t = render_batch(field, batch, K, c2w, sampling, sharpness, truncation, semantics, seed)
    with record_function("slc2/loss"):
        return slam_losses(rendered, sdf, t, batch.targets(), weights, truncation)
