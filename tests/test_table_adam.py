"""Touched-row Adam: the native kernel and its torch twin against torch.optim.Adam on the rows they update."""

from __future__ import annotations

import pytest
import torch

from slc2 import _backend
from slc2.ops.hashgrid import HashGrid, HashGridConfig
from slc2.ops.table_adam import TableAdam

BACKENDS = ["torch", pytest.param("cpu", marks=pytest.mark.skipif(
    not _backend.has_native("hashgrid"), reason="native hashgrid kernels not built"))]


def _grid(seed: int) -> HashGrid:
    torch.manual_seed(seed)
    return HashGrid(HashGridConfig(n_levels=5, features_per_level=2, log2_hashmap_size=11, base_resolution=4,
                                   per_level_scale=1.7))


def _batch(step: int, n: int = 400) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(100 + step)
    return torch.rand(n, 3, generator=gen) * 0.3 + 0.35, torch.randn(n, 10, generator=gen)


@pytest.mark.parametrize("backend", BACKENDS)
def test_same_rows_every_step_equals_torch_adam(backend):
    """With one fixed point set the other rows never get a gradient, so dense Adam leaves them alone too and
    the two must agree everywhere (to rounding), moments included."""
    kw = dict(lr=3e-2, betas=(0.8, 0.95), eps=1e-7)
    ours, ref = _grid(0), _grid(0)
    opt = TableAdam(ours, backend=backend, **kw)
    ref_opt = torch.optim.Adam(ref.parameters(), foreach=False, **kw)
    x, w = _batch(0)
    start = ours.params.detach().clone()
    for _ in range(6):
        (ours(x) * w).sum().backward()
        opt.step()
        ref_opt.zero_grad()
        (ref(x) * w).sum().backward()
        ref_opt.step()
    torch.testing.assert_close(ours.params, ref.params, rtol=1e-5, atol=1e-7)
    st = ref_opt.state[ref.params]
    torch.testing.assert_close(opt.exp_avg, st["exp_avg"], rtol=1e-5, atol=1e-9)
    torch.testing.assert_close(opt.exp_avg_sq, st["exp_avg_sq"], rtol=1e-5, atol=1e-12)
    moved = (ours.params != start).any(dim=1)
    assert 0 < int(moved.sum()) < moved.numel()  # a real subset of the rows was updated
    # The step leaves the gradient zero and the marks cleared, ready for the next backward.
    assert int(ours.touched.sum()) == 0 and float(ours.params.grad.abs().max()) == 0.0


@pytest.mark.parametrize("backend", BACKENDS)
def test_changing_batches_update_only_touched_rows(backend):
    grid = _grid(1)
    opt = TableAdam(grid, lr=1e-2, backend=backend)
    for step in range(4):
        x, w = _batch(step)
        (grid(x) * w).sum().backward()
        touched = grid.touched.bool().clone() if grid.backend != "torch" else None
        before = grid.params.detach().clone()
        m_before = opt.exp_avg.clone()
        opt.step()
        changed = (grid.params != before).any(dim=1)
        if touched is not None:
            assert not bool((changed & ~touched).any()), "a row outside the touched set moved"
            assert torch.equal(opt.exp_avg[~touched], m_before[~touched])
        assert int(changed.sum()) > 0


def test_native_and_twin_agree_on_random_masks():
    if not _backend.has_native("hashgrid"):
        pytest.skip("native hashgrid kernels not built")
    from slc2.ops.table_adam import adam_rows_torch

    gen = torch.Generator().manual_seed(5)
    E, F = 5000, 4
    p0, m0, v0 = torch.randn(E, F, generator=gen), torch.randn(E, F, generator=gen), torch.rand(E, F, generator=gen)
    g0 = torch.randn(E, F, generator=gen)
    mask0 = (torch.rand(E, generator=gen) < 0.3).to(torch.uint8)
    a = [t.clone() for t in (p0, g0, m0, v0, mask0)]
    b = [t.clone() for t in (p0, g0, m0, v0, mask0)]
    n = _backend.native_module().hashgrid_adam_rows(*(t.numpy() for t in a), 7, 1e-2, 0.9, 0.99, 1e-8, 3)
    adam_rows_torch(*b, 7, 1e-2, 0.9, 0.99, 1e-8)
    assert n == int(mask0.sum())
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y, rtol=1e-6, atol=1e-7)
    untouched = mask0 == 0
    assert torch.equal(a[0][untouched], p0[untouched]) and torch.equal(a[1][untouched], g0[untouched])


def test_bad_settings_are_named():
    grid = _grid(2)
    with pytest.raises(ValueError, match=r"TableAdam.lr: expected a number in \[0.0, inf\)"):
        TableAdam(grid, lr=-1.0)
    with pytest.raises(ValueError, match=r"TableAdam.betas\[1\]"):
        TableAdam(grid, betas=(0.9, 1.0))
    with pytest.raises(TypeError, match="grid: expected a HashGrid"):
        TableAdam(torch.nn.Linear(2, 2))
