"""Mapping: Co-SLAM's global bundle adjustment over the keyframe ray store plus the current frame."""

from __future__ import annotations

import torch
from torch.profiler import record_function

from ..geometry.lie import se3_exp_matrix
from ..model.field import SceneField
from ..model.losses import LossWeights
from ..ops.table_adam import TableAdam
from ..ops.raysample import DepthSampling
from .batch import RayBatch, batch_loss
from .config import MappingConfig
from .frames import FrameTensors
from .keyframes import KeyframeStore
from .tracker import sample_pixels


class MapOptimizer:
    """Adam for the map, persisting across BA calls: the hash table through ``torch.optim.Adam``
    (``mapping.table_optimizer: dense``, the default) or :class:`TableAdam` (``touched``: only the rows the
    batch touched; the native backward accumulates the table gradient in place), the decoders through
    ``torch.optim.Adam``; Co-SLAM's betas (0.9, 0.99)."""

    BETAS = (0.9, 0.99)

    def __init__(self, field: SceneField, cfg: MappingConfig) -> None:
        self.dense = cfg.table_optimizer == "dense"
        if self.dense:
            self.table = torch.optim.Adam([field.grid.params], lr=cfg.lr_grid, betas=self.BETAS)
        else:
            self.table = TableAdam(field.grid, lr=cfg.lr_grid, betas=self.BETAS)
        self.decoders = torch.optim.Adam(field.decoder_parameters(), lr=cfg.lr_decoder, betas=self.BETAS)

    def zero_grad(self) -> None:
        # TableAdam re-zeroes the table's gradient in its own step.
        self.decoders.zero_grad(set_to_none=True)
        if self.dense:
            self.table.zero_grad(set_to_none=False)

    def step(self) -> None:
        self.table.step()
        self.decoders.step()

    def state_dict(self) -> dict:
        if self.dense:
            return {"decoders": self.decoders.state_dict(), "table": self.table.state_dict()}
        t = self.table
        return {"decoders": self.decoders.state_dict(), "table_steps": t.steps, "table_exp_avg": t.exp_avg,
                "table_exp_avg_sq": t.exp_avg_sq}

    def load_state_dict(self, s: dict) -> None:
        self.decoders.load_state_dict(s["decoders"])
        if self.dense:
            self.table.load_state_dict(s["table"])
            return
        self.table.steps = int(s["table_steps"])
        self.table.exp_avg.copy_(s["table_exp_avg"])
        self.table.exp_avg_sq.copy_(s["table_exp_avg_sq"])


def make_map_optimizer(field: SceneField, cfg: MappingConfig) -> MapOptimizer:
    """The map's optimiser (see :class:`MapOptimizer`)."""
    return MapOptimizer(field, cfg)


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
    opt: MapOptimizer,
    store: KeyframeStore,
    kf_poses: torch.Tensor,
    K: torch.Tensor,
    current: FrameTensors | None,
    current_c2w: torch.Tensor | None,
    iters: int,
    cfg: MappingConfig,
    sampling: DepthSampling,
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
    if pose_opt is not None:
        pose_opt.zero_grad(set_to_none=True)
    fixed = torch.ones(n_kf, 1, device=device)
    fixed[0] = 0.0
    n_cur = min(cfg.current_rays, cfg.rays) if current is not None else 0
    last = float("nan")
    for it in range(iters):
        with record_function("slc2/pixels"):
            batch, kf_ids = store.sample(cfg.rays - n_cur, gen, device) if len(store) else (None, None)
            cb = sample_pixels(current, n_cur, 0, gen) if n_cur else None
        with record_function("slc2/pose"):
            poses = kf_poses @ se3_exp_matrix(xi * fixed) if pose_opt is not None else kf_poses
            parts, c2ws = [], []
            if batch is not None:
                parts.append(batch)
                c2ws.append(poses[kf_ids])
            if cb is not None:
                parts.append(cb)
                c2ws.append(current_c2w.expand(n_cur, 4, 4))
            c2w = torch.cat(c2ws)
        with record_function("slc2/pixels"):
            merged = RayBatch(
                torch.cat([p.pixels for p in parts]),
                torch.cat([p.rgb for p in parts]),
                torch.cat([p.depth for p in parts]),
                None if any(p.labels is None for p in parts) else torch.cat([p.labels for p in parts]),
            )
        loss, _ = batch_loss(field, merged, K, c2w, sampling, weights, sharpness, truncation,
                             semantics=merged.labels is not None, seed=seed_base + it)
        if cfg.smooth_points and weights.smooth > 0:
            with record_function("slc2/loss"):
                loss = loss + weights.smooth * smoothness_loss(field, cfg.smooth_points, gen)
        with record_function("slc2/optim"):
            opt.zero_grad()
        loss.backward()
        with record_function("slc2/optim"):
            opt.step()
            # Co-SLAM accumulates the pose gradients over `pose_every` iterations before one pose step.
            if pose_opt is not None and (it + 1) % cfg.pose_every == 0:
                pose_opt.step()
                pose_opt.zero_grad(set_to_none=True)
        last = float(loss.detach())
    if pose_opt is not None:
        with torch.no_grad():
            kf_poses = kf_poses @ se3_exp_matrix(xi * fixed)
    return kf_poses.detach().cpu(), last
