"""Tracking by inverse rendering (Co-SLAM): optimise one frame's pose against the frozen map."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.profiler import record_function

from ..geometry.lie import se3_exp_matrix
from ..model.field import SceneField
from ..model.losses import LossWeights, slam_losses
from ..ops.raysample import DepthSampling
from .batch import RayBatch, render_batch
from .config import TrackingConfig
from .frames import FrameTensors


def gradient_weights(frame: FrameTensors) -> torch.Tensor:
    """``[H, W]`` float32 sampling weights: colour gradient magnitude (grey level, central differences) plus
    depth gradient magnitude over depth (relative, so near and far edges count alike); 0 where the depth or a
    neighbour's depth is invalid."""
    grey = frame.rgb.mean(-1).cpu()
    d = frame.depth.cpu()
    gw = torch.zeros_like(grey)
    ok = (d[1:-1, 1:-1] > 0) & (d[1:-1, 2:] > 0) & (d[1:-1, :-2] > 0) & (d[2:, 1:-1] > 0) & (d[:-2, 1:-1] > 0)
    gc = (grey[1:-1, 2:] - grey[1:-1, :-2]).abs() + (grey[2:, 1:-1] - grey[:-2, 1:-1]).abs()
    gd = ((d[1:-1, 2:] - d[1:-1, :-2]).abs() + (d[2:, 1:-1] - d[:-2, 1:-1]).abs()) / d[1:-1, 1:-1].clamp_min(1e-3)
    gw[1:-1, 1:-1] = torch.where(ok, gc + gd.clamp_max(1.0), torch.zeros_like(gc))
    return gw


def sample_pixels(frame: FrameTensors, n: int, border: int, gen: torch.Generator,
                  edge_fraction: float = 0.0) -> RayBatch:
    """``n`` random pixels at least ``border`` pixels from the image edge (with replacement): a share
    ``edge_fraction`` drawn in proportion to :func:`gradient_weights`, the rest uniformly."""
    h, w = frame.depth.shape
    b = min(border, (h - 1) // 2, (w - 1) // 2)
    n_edge = int(round(n * edge_fraction))
    # Drawn on the CPU generator the run owns (one stream on every device), then moved.
    v = torch.randint(b, h - b, (n - n_edge,), generator=gen)
    u = torch.randint(b, w - b, (n - n_edge,), generator=gen)
    if n_edge:
        wgt = gradient_weights(frame)[b:h - b, b:w - b]
        if float(wgt.sum()) > 0:
            flat = torch.multinomial(wgt.reshape(-1), n_edge, replacement=True, generator=gen)
            v = torch.cat([v, flat // (w - 2 * b) + b])
            u = torch.cat([u, flat % (w - 2 * b) + b])
        else:  # a featureless frame: uniform
            v = torch.cat([v, torch.randint(b, h - b, (n_edge,), generator=gen)])
            u = torch.cat([u, torch.randint(b, w - b, (n_edge,), generator=gen)])
    v, u = v.to(frame.depth.device), u.to(frame.depth.device)
    return RayBatch(
        pixels=torch.stack([u, v], dim=1).to(torch.float32),
        rgb=frame.rgb[v, u],
        depth=frame.depth[v, u],
        labels=None if frame.labels is None else frame.labels[v, u],
    )


def depth_inliers(rendered: torch.Tensor, measured: torch.Tensor, factor: float) -> torch.Tensor:
    """``[R]`` bool: rays whose ``|rendered - measured|`` depth is at most ``factor`` times the median over the
    rays with valid depth (``measured > 0``); rays without depth are kept (they carry only colour)."""
    valid = measured > 0
    err = (rendered - measured).abs()
    if not bool(valid.any()):
        return torch.ones_like(valid)
    limit = factor * err[valid].median().clamp_min(1e-4)  # 0.1 mm floor: a perfect map keeps its rays
    return ~valid | (err <= limit)


def _subset(batch: RayBatch, keep: torch.Tensor) -> RayBatch:
    return RayBatch(pixels=batch.pixels[keep], rgb=batch.rgb[keep], depth=batch.depth[keep],
                    labels=None if batch.labels is None else batch.labels[keep])


@dataclass
class TrackResult:
    c2w: torch.Tensor  # [4, 4] best pose
    loss: float  # its loss
    first_loss: float  # loss at the initial guess
    iters: int


class _Frozen:
    """Freeze the field's parameters for tracking (dL/dpose only: no table gradient at all)."""

    def __init__(self, field: torch.nn.Module) -> None:
        self.params = [p for p in field.parameters() if p.requires_grad]

    def __enter__(self):
        for p in self.params:
            p.requires_grad_(False)

    def __exit__(self, *exc):
        for p in self.params:
            p.requires_grad_(True)


def track_frame(
    field: SceneField,
    frame: FrameTensors,
    init_c2w: torch.Tensor,
    cfg: TrackingConfig,
    sampling: DepthSampling,
    weights: LossWeights,
    sharpness: float,
    truncation: float,
    gen: torch.Generator,
    loss_ref: float | None = None,
) -> TrackResult:
    """Adam on a camera-frame twist ``xi``: ``c2w = init_c2w @ Exp(xi)``; keeps the lowest-loss pose.

    Runs ``cfg.iters`` iterations, then up to ``cfg.extra_iters`` more while the best loss is still above
    ``cfg.high_loss_factor * loss_ref`` (``loss_ref``: the recent frames' typical best loss; the frame moved
    further than the constant-velocity guess predicted). Without ``loss_ref`` no extra iterations are run.
    """
    init_c2w = init_c2w.to(frame.depth.device)
    rho = torch.zeros(3, device=init_c2w.device, requires_grad=True)
    phi = torch.zeros(3, device=init_c2w.device, requires_grad=True)
    opt = torch.optim.Adam([{"params": [rho], "lr": cfg.lr_trans}, {"params": [phi], "lr": cfg.lr_rot}])
    best_loss, best_pose, first = float("inf"), init_c2w.clone(), None
    history: list[float] = []  # best loss after each iteration
    # One pixel set for the whole frame (as Co-SLAM): losses of different iterations stay comparable, so the
    # lowest one picks the best pose rather than the luckiest draw.
    with record_function("slc2/pixels"):
        batch = sample_pixels(frame, cfg.rays, cfg.border, gen, cfg.edge_fraction)
    it = 0
    with _Frozen(field):
        while True:
            if it >= cfg.iters and (it >= cfg.iters + cfg.extra_iters or loss_ref is None
                                    or best_loss <= cfg.high_loss_factor * loss_ref):
                break
            w = cfg.converge_window
            if cfg.converge_tol > 0 and len(history) > w and history[-1] > history[-1 - w] * (1 - cfg.converge_tol):
                if loss_ref is None or best_loss <= cfg.high_loss_factor * loss_ref:
                    break  # converged (and not a frame that needs its extra iterations)
            with record_function("slc2/pose"):
                c2w = init_c2w @ se3_exp_matrix(torch.cat([rho, phi]))
            rendered, sdf, t = render_batch(field, batch, frame.K, c2w, sampling, sharpness, truncation,
                                            semantics=False)
            if it == 0 and cfg.outlier_factor > 0:
                keep = depth_inliers(rendered["depth"].detach(), batch.depth, cfg.outlier_factor)
                if not bool(keep.all()):
                    # Scored on the kept rays from the first iteration on, so every iteration's loss compares.
                    batch = _subset(batch, keep)
                    rendered = {k: v[keep] for k, v in rendered.items()}
                    sdf, t = sdf[keep], t[keep]
            with record_function("slc2/loss"):
                loss, _ = slam_losses(rendered, sdf, t, batch.targets(), weights, truncation)
            value = float(loss.detach())
            if first is None:
                first = value
            if value < best_loss:
                best_loss, best_pose = value, c2w.detach().clone()
            with record_function("slc2/optim"):
                opt.zero_grad(set_to_none=True)
            loss.backward()
            with record_function("slc2/optim"):
                opt.step()
            it += 1
            history.append(best_loss)
            if cfg.iters == 0:
                break
    return TrackResult(best_pose.cpu(), best_loss, first if first is not None else float("nan"), it)
