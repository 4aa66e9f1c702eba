"""Touched-row Adam for a :class:`~slc2.ops.hashgrid.HashGrid` table (mapping's optimiser step).

A mapping batch (~2048 rays x 43 samples) touches a small part of a 2^16-2^19-row table, yet a dense Adam
step (and the ``zero_grad`` before the next backward) sweeps all of ``[E, F]`` several times. The native
CPU backward marks the rows it writes (``HashGrid.touched``, a byte per row, free because each level has
one writer), and :class:`TableAdam` updates exactly those rows and zeroes their gradient and mark, in the
spirit of gsplat's selective Adam. On every row it updates it computes what ``torch.optim.Adam`` computes
(``lr``, ``betas``, ``eps``, no weight decay, no amsgrad); rows not touched since the last step keep their
values *and* their moments (dense Adam would keep moving them with the decaying momentum). The step count
``t`` of the bias corrections is shared by all rows, one per :meth:`TableAdam.step`.

Implementations: the native CPU kernel (``_native.hashgrid_adam_rows``) and the torch twin
:func:`adam_rows_torch` (dense ``torch.where`` over the mask: no host sync, used on CUDA, for the torch
backend, and as the parity reference). Which one is faster than ``torch.optim.Adam(fused=True)`` on real
mapping batches is measured by ``benchmarks/bench_hashgrid.py`` (``adam`` cases; benchmarks/history/kernels.md).
"""

from __future__ import annotations

import math

import torch

from .. import _backend
from .hashgrid import HashGrid

__all__ = ["TableAdam", "adam_rows_torch"]


def _step_scalars(step: int, lr: float, beta1: float, beta2: float) -> tuple[float, float]:
    """``(lr / (1 - beta1^t), sqrt(1 - beta2^t))`` in double, as torch computes them on the host."""
    bc1 = 1.0 - beta1**step
    bc2 = 1.0 - beta2**step
    return lr / bc1, math.sqrt(bc2)


@torch.no_grad()
def adam_rows_torch(
    params: torch.Tensor,
    grad: torch.Tensor,
    exp_avg: torch.Tensor,
    exp_avg_sq: torch.Tensor,
    touched: torch.Tensor,
    step: int,
    lr: float,
    beta1: float,
    beta2: float,
    eps: float,
) -> None:
    """The twin of the native kernel, in place: Adam on rows ``touched != 0`` of ``params`` ``[E, F]``.

    ``grad``, ``exp_avg``, ``exp_avg_sq`` ``[E, F]``, ``touched`` ``[E]`` uint8; afterwards the touched rows of
    ``grad`` and ``touched`` are zero. Same per-element formula as torch's Adam (lerp, addcmul, addcdiv).
    """
    step_size, bc2_sqrt = _step_scalars(step, lr, beta1, beta2)
    mask = (touched != 0)[:, None]
    m = exp_avg.lerp(grad, 1.0 - beta1)
    v = exp_avg_sq.mul(beta2).addcmul_(grad, grad, value=1.0 - beta2)
    denom = (v.sqrt() / bc2_sqrt).add_(eps)
    p = params.addcdiv(m, denom, value=-step_size)
    params.copy_(torch.where(mask, p, params))
    exp_avg.copy_(torch.where(mask, m, exp_avg))
    exp_avg_sq.copy_(torch.where(mask, v, exp_avg_sq))
    grad.masked_fill_(mask, 0.0)
    touched.zero_()


class TableAdam:
    """Adam over the rows of ``grid.params`` that the backward passes since the last step touched.

    Usage (mapping)::

        opt = TableAdam(grid, lr=1e-2)
        for it in range(iters):
            loss = render_loss(grid(points))     # adds into grid.params.grad, marks grid.touched
            loss.backward()
            opt.step()                           # updates touched rows, zeroes their grad and marks

    There is no ``zero_grad``: :meth:`step` leaves ``grid.params.grad`` all zero again. A gradient that
    reached ``params.grad`` without marks (the torch backend, or ``accumulate_grad=False``) is picked up by
    marking every row with a non-zero gradient first.

    Args:
        grid: the hash grid whose table is optimised (float32 table for the native kernel).
        lr, betas, eps: as ``torch.optim.Adam``.
        backend: ``"cpu"`` (native kernel), ``"torch"`` (twin), or None for the native kernel on CPU
            tables where it is built and the twin elsewhere.
    """

    def __init__(self, grid: HashGrid, lr: float = 1e-3, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8, backend: str | None = None) -> None:
        if not isinstance(grid, HashGrid):
            raise TypeError(f"grid: expected a HashGrid, got {type(grid).__name__}")
        for name, v, lo, hi in (("lr", lr, 0.0, math.inf), ("eps", eps, 0.0, math.inf),
                                ("betas[0]", betas[0], 0.0, 1.0), ("betas[1]", betas[1], 0.0, 1.0)):
            if not (isinstance(v, (int, float)) and lo <= v < hi):
                raise ValueError(f"TableAdam.{name}: expected a number in [{lo}, {hi}), got {v!r}")
        if backend not in (None, "cpu", "torch"):
            raise ValueError(f"TableAdam.backend: expected None, 'cpu' or 'torch', got {backend!r}")
        self.grid = grid
        self.lr, self.betas, self.eps = float(lr), (float(betas[0]), float(betas[1])), float(eps)
        self.backend = backend
        self.steps = 0
        p = grid.params
        self.exp_avg = torch.zeros_like(p, memory_format=torch.contiguous_format)
        self.exp_avg_sq = torch.zeros_like(p, memory_format=torch.contiguous_format)
        self.last_rows = 0  # rows updated by the last step (native kernel), for the benchmarks

    def _impl(self) -> str:
        p = self.grid.params
        native_ok = p.device.type == "cpu" and p.dtype == torch.float32 and _backend.has_native("hashgrid")
        if self.backend == "cpu" and not native_ok:
            raise ValueError("TableAdam.backend: 'cpu' needs the native hashgrid kernels and a float32 CPU table")
        if self.backend is None:
            return "cpu" if native_ok else "torch"
        return self.backend

    @torch.no_grad()
    def step(self) -> None:
        """One Adam step on the touched rows (no-op without a gradient)."""
        p, grad, touched = self.grid.params, self.grid.params.grad, self.grid.touched
        if grad is None:
            return
        if not self.grid.accumulate_grad or self._impl() == "torch" or self.grid.backend == "torch":
            touched |= grad.ne(0).any(dim=1).to(torch.uint8)
        self.steps += 1
        b1, b2 = self.betas
        if self._impl() == "cpu":
            self.last_rows = _backend.native_module().hashgrid_adam_rows(
                p.detach().numpy(), grad.numpy(), self.exp_avg.numpy(), self.exp_avg_sq.numpy(), touched.numpy(),
                self.steps, self.lr, b1, b2, self.eps, _backend.num_threads(),
            )
        else:
            adam_rows_torch(p.detach(), grad, self.exp_avg, self.exp_avg_sq, touched, self.steps, self.lr, b1, b2,
                            self.eps)
