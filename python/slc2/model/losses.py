"""Co-SLAM's losses (Wang et al., CVPR 2023) plus SLC2-SLAM's semantic term (Ming et al., RA-L 2025).

Each loss is a mean; :func:`slam_losses` combines them with the configured weights. Masks follow Co-SLAM's
``get_masks``: a sample is *free space* when it lies more than one truncation in front of the measured depth,
*near surface* when within one truncation of it (only on rays with valid depth); the two terms are balanced by
sample counts (``fs_weight = 1 - n_fs / n``, ``sdf_weight = 1 - n_sdf / n``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .._checks import at_least, ranged

__all__ = ["LossWeights", "sdf_losses", "slam_losses"]


@dataclass(frozen=True)
class LossWeights:
    """Weights of the loss terms (defaults: Co-SLAM's, semantic weight SLC2-SLAM's).

    ``rgb_missing`` scales the colour error of rays without valid depth (Co-SLAM's ``rgb_missing``: 0.05 in
    its configs, the ``paper`` preset's value; 1.0 treats every ray alike).
    """

    rgb: float = ranged(5.0, at_least(0))
    depth: float = ranged(0.1, at_least(0))
    sdf: float = ranged(1000.0, at_least(0))
    fs: float = ranged(10.0, at_least(0))
    sem: float = ranged(10.0, at_least(0))
    smooth: float = ranged(1e-6, at_least(0))
    rgb_missing: float = ranged(1.0, at_least(0))


def sdf_losses(sdf: torch.Tensor, t: torch.Tensor, target_depth: torch.Tensor, truncation: float):
    """Free-space and near-surface SDF losses.

    Args:
        sdf: ``[R, S]`` predicted SDF, truncation units.
        t: ``[R, S]`` sample depths, metres.
        target_depth: ``[R]`` measured depth, metres (0 = invalid).
        truncation: metres.

    Returns:
        ``(fs_loss, sdf_loss)``: free-space samples are pushed to 1 (one truncation), near-surface ones to
        ``(d - t) / truncation``.
    """
    d = target_depth[:, None]
    valid = d > 0
    front = (t < d - truncation) & valid
    near = (t >= d - truncation) & (t <= d + truncation) & valid
    n_fs = front.sum()
    n_sdf = near.sum()
    n = (n_fs + n_sdf).clamp_min(1)
    fs_w = 1.0 - n_fs / n
    sdf_w = 1.0 - n_sdf / n
    numel = sdf.numel()
    fs = ((sdf - 1.0) ** 2 * front).sum() / numel * fs_w
    near_err = (t + sdf * truncation - d) ** 2 * near
    return fs, near_err.sum() / numel * sdf_w


def slam_losses(
    rendered: dict[str, torch.Tensor],
    sdf: torch.Tensor,
    t: torch.Tensor,
    target: dict[str, torch.Tensor],
    weights: LossWeights,
    truncation: float,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Weighted sum of the rendering and SDF losses of one batch of rays.

    Args:
        rendered: :func:`slc2.model.render.render_along_rays` output (``"rgb" [R, 3]``, ``"depth" [R]``,
            optionally ``"logits" [R, C]``).
        sdf: ``[R, S]`` predicted SDF. t: ``[R, S]`` sample depths.
        target: ``"rgb" [R, 3]`` in [0, 1], ``"depth" [R]`` metres (0 invalid), optionally ``"labels" [R]``
            int64 (-1 unknown, ignored).
        weights: term weights. truncation: metres.

    Returns:
        ``(total, terms)`` with the unweighted terms (detached) for logging.
    """
    valid = target["depth"] > 0
    if weights.rgb_missing == 1.0:
        rgb = F.mse_loss(rendered["rgb"], target["rgb"])
    else:  # Co-SLAM: mse(rgb * w, target * w) with w = 1 on rays with depth, rgb_missing elsewhere
        w = torch.where(valid, 1.0, weights.rgb_missing).to(rendered["rgb"].dtype)[:, None]
        rgb = F.mse_loss(rendered["rgb"] * w, target["rgb"] * w)
    n_valid = valid.sum().clamp_min(1)
    depth = (((rendered["depth"] - target["depth"]) ** 2) * valid).sum() / n_valid
    fs, near = sdf_losses(sdf, t, target["depth"], truncation)
    total = weights.rgb * rgb + weights.depth * depth + weights.sdf * near + weights.fs * fs
    terms = {"rgb": rgb, "depth": depth, "sdf": near, "fs": fs}
    if "logits" in rendered and "labels" in target and weights.sem > 0:
        labels = target["labels"]
        known = labels >= 0
        if bool(known.any()):
            sem = F.cross_entropy(rendered["logits"][known], labels[known])
            total = total + weights.sem * sem
            terms["sem"] = sem
    return total, {k: v.detach() for k, v in terms.items()}
