"""VLAD descriptors of a frame's latent codes (Jegou et al., CVPR 2010; as SLC2-SLAM aggregates the hash-grid
codes of the sampled surface points).

``codebook``: k-means (Lloyd) on the place frames' codes, warm-started from the previous codebook when place
frames are added, run until no assignment changes or ``iters`` iterations (the cap; the paper's code runs 2).
``vlad``: per cluster the sum of residuals ``x - c_k`` of the codes assigned to it, then intra-normalisation
(each cluster's block to unit L2), signed square root, and a final L2 normalisation.

torch throughout (the codes come from the grid as tensors); float32.
"""

from __future__ import annotations

import torch

__all__ = ["codebook", "assign", "vlad", "vlad_batch"]


def assign(x: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
    """Nearest centre ``int64 [N]`` of each code ``x [N, D]`` among ``centres [K, D]`` (ties: lowest index)."""
    d = (x * x).sum(1, keepdim=True) - 2.0 * x @ centres.T + (centres * centres).sum(1)[None]
    return d.argmin(1)


def codebook(x: torch.Tensor, k: int, iters: int = 10, init: torch.Tensor | None = None,
             seed: int = 0) -> tuple[torch.Tensor, int]:
    """Lloyd's k-means of ``x [N, D]`` into ``k`` centres.

    Args:
        x: codes. k: centres (when ``N < k`` the codes themselves are the first ``N`` centres and the rest
            repeat them). iters: iteration cap. init: ``[k, D]`` warm start (else ``k`` distinct codes drawn
            with ``seed``). seed: the initial draw.

    Returns:
        ``centres [k, D]`` and the update passes run (a pass that would change no assignment is not run;
        a warm start at a fixed point runs 1). An empty cluster keeps its previous centre.
    """
    x = x.float()
    n = x.shape[0]
    if n == 0:
        raise ValueError("codebook: no codes")
    if init is not None:
        c = init.float().clone()
    else:
        g = torch.Generator().manual_seed(int(seed))
        idx = torch.randperm(n, generator=g)[:k]
        if idx.numel() < k:
            idx = idx.repeat((k + idx.numel() - 1) // idx.numel())[:k]
        c = x[idx].clone()
    prev = None
    done = 0
    for done in range(1, int(iters) + 1):
        a = assign(x, c)
        if prev is not None and torch.equal(a, prev):
            done -= 1  # this pass changed nothing: converged on the previous one
            break
        sums = torch.zeros_like(c).index_add_(0, a, x)
        cnt = torch.bincount(a, minlength=k).to(x.dtype)
        nz = cnt > 0
        c[nz] = sums[nz] / cnt[nz, None]
        prev = a
    return c, done


def vlad(x: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
    """The VLAD vector ``[K * D]`` of codes ``x [N, D]`` (see the module docstring); zeros for no codes."""
    return vlad_batch(x, torch.zeros(x.shape[0], dtype=torch.int64), centres, 1)[0]


def vlad_batch(x: torch.Tensor, group: torch.Tensor, centres: torch.Tensor, n_groups: int) -> torch.Tensor:
    """VLAD vectors ``[G, K * D]`` of several frames at once: ``x [N, D]`` codes, ``group [N]`` frame index of
    each code in ``[0, G)``."""
    x = x.float()
    k, d = centres.shape
    a = assign(x, centres)
    res = x - centres[a]
    out = torch.zeros(n_groups * k, d, dtype=x.dtype, device=x.device)
    out.index_add_(0, group * k + a, res)
    out = out.view(n_groups, k, d)
    out = out / out.norm(dim=2, keepdim=True).clamp_min(1e-12)  # intra-normalisation
    out = out.sign() * out.abs().sqrt()  # signed square root
    out = out.reshape(n_groups, k * d)
    return out / out.norm(dim=1, keepdim=True).clamp_min(1e-12)
