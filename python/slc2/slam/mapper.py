"""Mapping: Co-SLAM's global bundle adjustment over the keyframe ray store plus the current frame."""

from __future__ import annotations

import torch

from ..geometry.lie import se3_exp_matrix
from ..model.field import SceneField
from ..model.losses import LossWeights
from .batch import RayBatch, batch_loss
from .config import MappingConfig, SamplingConfig
from .frames import FrameTensors
from .keyframes import KeyframeStore
from .tracker import sample_pixels


def make_map_optimizer(field: SceneField, cfg: MappingConfig) -> torch.optim.Adam:
    """Adam over the hash table and the decoders (their own learning rates); persists across BA calls."""
    return torch.optim.Adam(
        [{"params": [field.grid.params], "lr": cfg.lr_grid}, {"params": field.decoder_parameters(), "lr": cfg.lr_decoder}],
        betas=(0.9, 0.99),
    )


def smoothness_loss(field: SceneField, n: int, gen: torch.Generator) -> torch.Tensor:
    """Co-SLAM's feature smoothness: squared differences of the hash codes at random points and their
    neighbours one finest voxel away along each axis."""
    u = (torch.rand(n, 3, generator=gen) * 0.98 + 0.01).to(field.lo.device)
    step = (field.cfg.voxel_size / field.extent).to(u)
    f0 = field.grid(u)
    loss = u.new_zeros(())
    for axis in range(3):
        du = torch.zeros(3, dtype=u.dtype, device=u.device)
        du[axis] = step[axis]
        loss = loss + ((field.grid((u + du).clamp(0, 1)) - f0) ** 2).mean()
    return loss


def bundle_adjust(
    field: SceneField,
    opt: torch.optim.Adam,
    store: KeyframeStore,
    kf_poses: torch.Tensor,
    K: torch.Tensor,
    current: FrameTensors | None,
    current_c2w: torch.Tensor | None,
    iters: int,
    cfg: MappingConfig,
    sampling: SamplingConfig,
    weights: LossWeights,
    sharpness: float,
    truncation: float,
    gen: torch.Generator,
    seed_base: int,
    optimize_poses: bool,
) -> tuple[torch.Tensor, float]:
    """``iters`` iterations of joint map (and keyframe pose) optimisation.

    Args:
        kf_poses: ``[K, 4, 4]`` keyframe c2w; keyframe 0 stays fixed.
        K: ``[3, 3]`` intrinsics shared by the sequence.
        current, current_c2w: the current frame and its (fixed) pose, or None.
        seed_base: jitter seeds are ``seed_base + iteration`` (the run owns the counter).

    Returns:
        ``(kf_poses [K, 4, 4] updated, on the CPU, last loss)``.
    """
    device = field.lo.device
    kf_poses = kf_poses.to(device)
    K = K.to(device)
    if current_c2w is not None:
        current_c2w = current_c2w.to(device)
    n_kf = kf_poses.shape[0]
    xi = torch.zeros(n_kf, 6, device=device, requires_grad=optimize_poses and n_kf > 1)
    pose_opt = torch.optim.Adam([xi], lr=cfg.lr_pose) if xi.requires_grad else None
    fixed = torch.ones(n_kf, 1, device=device)
    fixed[0] = 0.0
    n_cur = min(cfg.current_rays, cfg.rays) if current is not None else 0
    last = float("nan")
    for it in range(iters):
        batch, kf_ids = store.sample(cfg.rays - n_cur, gen, device) if len(store) else (None, None)
        poses = kf_poses @ se3_exp_matrix(xi * fixed) if pose_opt is not None else kf_poses
        parts, c2ws = [], []
        if batch is not None:
            parts.append(batch)
            c2ws.append(poses[kf_ids])
        if n_cur:
            cb = sample_pixels(current, n_cur, 0, gen)
            parts.append(cb)
            c2ws.append(current_c2w.expand(n_cur, 4, 4))
        merged = RayBatch(
            torch.cat([p.pixels for p in parts]),
            torch.cat([p.rgb for p in parts]),
            torch.cat([p.depth for p in parts]),
            None if any(p.labels is None for p in parts) else torch.cat([p.labels for p in parts]),
        )
        loss, _ = batch_loss(field, merged, K, torch.cat(c2ws), sampling, weights, sharpness, truncation,
                             semantics=merged.labels is not None, seed=seed_base + it)
        if cfg.smooth_points and weights.smooth > 0:
            loss = loss + weights.smooth * smoothness_loss(field, cfg.smooth_points, gen)
        opt.zero_grad(set_to_none=True)
        if pose_opt is not None:
            pose_opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if pose_opt is not None:
            pose_opt.step()
        last = float(loss.detach())
    if pose_opt is not None:
        with torch.no_grad():
            kf_poses = kf_poses @ se3_exp_matrix(xi * fixed)
    return kf_poses.detach().cpu(), last
