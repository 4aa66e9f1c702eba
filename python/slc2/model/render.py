"""SDF volume rendering along rays (Co-SLAM's ``sdf2weights`` and ``render_rays``; Wang et al., CVPR 2023).

Small pure functions in the style of nerfacc's ``volrend.py``: rays are rows, samples are columns.
"""

from __future__ import annotations

import torch

__all__ = ["sdf_to_weights", "render_along_rays"]


def sdf_to_weights(sdf: torch.Tensor, t: torch.Tensor, sharpness: float, truncation: float) -> torch.Tensor:
    """Rendering weights from SDF samples.

    ``w = sigmoid(s / sharpness) * sigmoid(-s / sharpness)``, zeroed beyond ``truncation`` metres past the
    first entry into a surface (positive to non-positive SDF), so surfaces behind the first one do not
    bleed through; normalised per ray.

    Args:
        sdf: ``[R, S]`` SDF at the samples, truncation units.
        t: ``[R, S]`` sorted sample depths, metres.
        sharpness: the sigmoid's scale in truncation units (Co-SLAM: 0.1).
        truncation: metres.

    Returns:
        ``[R, S]`` weights summing to 1 per ray (0 for a ray whose weights all vanish).
    """
    w = torch.sigmoid(sdf / sharpness) * torch.sigmoid(-sdf / sharpness)
    # The first entry into a surface (free space to non-positive). Co-SLAM tests ``s_k * s_k+1 < 0``, which
    # misses a sample that lands exactly on the surface (s = 0) and also fires on exits.
    crossing = (sdf[:, :-1] > 0) & (sdf[:, 1:] <= 0)
    # argmax of a bool row is the first crossing; a ray without a crossing gets index 0.
    first = torch.argmax(crossing.to(torch.uint8), dim=1, keepdim=True)
    has = crossing.any(dim=1, keepdim=True)
    t_first = torch.gather(t, 1, first)
    keep = torch.where(has, t < t_first + truncation, torch.ones_like(t, dtype=torch.bool))
    w = w * keep
    return w / (w.sum(dim=1, keepdim=True) + 1e-8)


def render_along_rays(weights: torch.Tensor, t: torch.Tensor, values: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Expected values along rays.

    Args:
        weights: ``[R, S]``.
        t: ``[R, S]`` sample depths.
        values: per-sample quantities ``[R, S, C]`` (e.g. ``"rgb"``, ``"logits"``).

    Returns:
        ``{"depth": [R], "depth_var": [R], name: [R, C] for each value}``.
    """
    depth = (weights * t).sum(dim=1)
    out = {"depth": depth, "depth_var": (weights * (t - depth[:, None]) ** 2).sum(dim=1)}
    for name, v in values.items():
        out[name] = (weights[..., None] * v).sum(dim=1)
    return out
