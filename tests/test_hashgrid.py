"""Hash-grid encoding: tcnn's convention, native kernels vs the pure-torch twin, bad input, CUDA build."""

from __future__ import annotations

import math
import os
import random
import subprocess
import sys

import numpy as np
import pytest
import torch

from slc2 import _backend
from slc2.ops.hashgrid import HashGrid, HashGridConfig, hash_encode, level_layout, level_params

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

needs_native = pytest.mark.skipif(
    not _backend.has_native("hashgrid"),
    reason=f"native hashgrid kernels not built ({_backend.native().error or 'module built without hashgrid'})",
)
needs_cuda = pytest.mark.skipif(
    not _backend.cuda_usable(), reason="needs a CUDA build of slc2._native and a CUDA device visible to torch"
)


def rel_err(a: torch.Tensor, ref: torch.Tensor) -> float:
    """max |a - ref| / max |ref| (0 when both are empty or zero)."""
    a, ref = a.detach().double().cpu(), ref.detach().double().cpu()
    if ref.numel() == 0:
        return 0.0
    scale = ref.abs().max().item()
    diff = (a - ref).abs().max().item()
    return diff / scale if scale > 0 else diff


def run_impl(x: torch.Tensor, params: torch.Tensor, cfg: HashGridConfig, backend: str, dy: torch.Tensor):
    """Forward, d/dparams and d/dx of <encode(x), dy>."""
    xr = x.detach().clone().requires_grad_(True)
    pr = params.detach().clone().requires_grad_(True)
    y = hash_encode(xr, pr, cfg, backend=backend)
    (y * dy).sum().backward()
    return y.detach(), pr.grad, xr.grad


def random_params(cfg: HashGridConfig, gen: torch.Generator, dtype=torch.float32) -> torch.Tensor:
    return torch.rand(level_layout(cfg).n_entries, cfg.features_per_level, generator=gen, dtype=dtype) * 2 - 1


# ---- the convention -------------------------------------------------------------------------------------


def test_layout_follows_tcnn_host_rules():
    cfg = HashGridConfig(n_levels=4, features_per_level=2, log2_hashmap_size=16, base_resolution=16, per_level_scale=2.0)
    lay = level_layout(cfg)
    assert lay.scale.tolist() == [15.0, 31.0, 63.0, 127.0]
    assert lay.resolution.tolist() == [16, 32, 64, 128]
    assert lay.size.tolist() == [16**3, 32**3, 2**16, 2**16]
    assert lay.hashed.tolist() == [False, False, True, True]
    assert lay.offset.tolist() == [0, 4096, 4096 + 32768, 4096 + 32768 + 65536]
    assert lay.n_entries == 4096 + 32768 + 2 * 65536
    # Non-integer scale: res = ceil(scale) + 1, dense size rounded up to a multiple of 8.
    cfg2 = HashGridConfig(n_levels=2, base_resolution=5, per_level_scale=1.5, log2_hashmap_size=12)
    lay2 = level_layout(cfg2)
    assert lay2.scale[1] == pytest.approx(5 * 1.5 - 1)
    assert lay2.resolution.tolist() == [5, 8]  # ceil(4) + 1, ceil(6.5) + 1
    assert lay2.size.tolist() == [128, 512]  # 125 -> 128; 512
    # finest_resolution derives per_level_scale as Co-SLAM does.
    cfg3 = HashGridConfig(n_levels=16, base_resolution=16, finest_resolution=2048)
    assert cfg3.level_scale_factor == pytest.approx(2 ** (7 / 15))
    assert level_layout(cfg3).scale[-1] == pytest.approx(2047, rel=1e-5)


def test_layout_of_very_fine_levels_does_not_overflow():
    # res^3 overflows int64 past res = 2^21 and uint64 past 2^21.3: such levels once got a negative or zero
    # size (Python) or passed for dense (C++, where (2^22)^3 wraps to 0). They are hashed into 2^12 rows.
    for cfg in (
        HashGridConfig(n_levels=2, base_resolution=2**22, per_level_scale=1.5, log2_hashmap_size=12),
        HashGridConfig(n_levels=1, base_resolution=2**21 + 1, log2_hashmap_size=12),
        HashGridConfig(n_levels=3, base_resolution=1000, per_level_scale=2.0, log2_hashmap_size=12),
    ):
        lay = level_layout(cfg)
        assert lay.hashed.all(), cfg
        assert lay.size.tolist() == [2**12] * cfg.n_levels
        assert lay.n_entries == cfg.n_levels * 2**12
        assert lay.resolution.tolist() == [int(math.ceil(s)) + 1 for s in lay.scale.tolist()]
        if _backend.has_native("hashgrid"):
            gen = torch.Generator().manual_seed(31)
            x = torch.rand(500, 3, generator=gen)
            params = random_params(cfg, gen)
            dy = torch.randn(500, cfg.n_output_dims, generator=gen)
            ref = run_impl(x, params, cfg, "torch", dy)
            got = run_impl(x, params, cfg, "cpu", dy)
            for what, a, b in zip(("forward", "d/dparams", "d/dx"), got, ref):
                assert rel_err(a, b) < 1e-5, f"{cfg}: {what} rel err {rel_err(a, b):.2e}"


def test_level_params_are_views_of_each_level():
    cfg = HashGridConfig(n_levels=3, log2_hashmap_size=10, base_resolution=4, per_level_scale=3.0)
    lay = level_layout(cfg)
    params = torch.arange(lay.n_entries * 2, dtype=torch.float32).reshape(-1, 2)
    for lvl in range(3):
        codes = level_params(params, cfg, lvl)
        assert codes.shape == (int(lay.size[lvl]), 2)
        assert codes[0, 0].item() == 2 * int(lay.offset[lvl])
        assert codes.data_ptr() == params[int(lay.offset[lvl])].data_ptr()
    with pytest.raises(IndexError, match="level 3"):
        level_params(params, cfg, 3)


def _reference_point(p: np.ndarray, params: np.ndarray, cfg: HashGridConfig) -> np.ndarray:
    """The module docstring's formulas, written out with Python integers for one point."""
    lay = level_layout(cfg)
    feats = []
    for lvl in range(cfg.n_levels):
        scale = np.float32(lay.scale[lvl])
        pos = [np.float32(np.float32(min(max(v, 0.0), 1.0)) * scale) + np.float32(0.5) for v in p]
        g = [int(math.floor(v)) for v in pos]
        t = [float(v) - gi for v, gi in zip(pos, g)]
        res, size = int(lay.resolution[lvl]), int(lay.size[lvl])
        acc = np.zeros(cfg.features_per_level)
        for c in range(8):
            v = [g[d] + ((c >> d) & 1) for d in range(3)]
            if res**3 > size:
                row = ((v[0] * 1) ^ ((v[1] * 2654435761) % 2**32) ^ ((v[2] * 805459861) % 2**32)) % size
            else:
                row = (v[0] + v[1] * res + v[2] * res * res) % size
            w = np.prod([t[d] if (c >> d) & 1 else 1 - t[d] for d in range(3)])
            acc += w * params[int(lay.offset[lvl]) + row]
        feats.append(acc)
    return np.concatenate(feats)


@pytest.mark.parametrize("backend", ["torch", "cpu"])
def test_encoding_matches_documented_formulas(backend):
    if backend not in _backend.available("hashgrid"):
        pytest.skip(f"backend {backend} not available: {_backend.native().error or 'not built'}")
    cfg = HashGridConfig(n_levels=5, features_per_level=2, log2_hashmap_size=9, base_resolution=3, per_level_scale=1.9)
    assert level_layout(cfg).hashed.any() and not level_layout(cfg).hashed.all()
    gen = torch.Generator().manual_seed(7)
    params = random_params(cfg, gen)
    pts = np.array([[0.1, 0.2, 0.3], [0.0, 1.0, 0.5], [0.999, 0.001, 0.77], [1.0, 1.0, 1.0]], np.float32)
    got = hash_encode(torch.from_numpy(pts), params, cfg, backend=backend).numpy()
    for i, p in enumerate(pts):
        np.testing.assert_allclose(got[i], _reference_point(p, params.numpy(), cfg), rtol=1e-5, atol=1e-6)


# ---- native vs twin -------------------------------------------------------------------------------------


def _random_config(rng: random.Random) -> HashGridConfig:
    return HashGridConfig(
        n_levels=rng.randint(1, 8),
        features_per_level=rng.choice([1, 2, 4, 8]),
        log2_hashmap_size=rng.randint(6, 14),
        base_resolution=rng.randint(2, 16),
        per_level_scale=rng.uniform(1.2, 2.6),
    )


@needs_native
def test_native_cpu_matches_twin_on_random_configs():
    rng = random.Random(1234)
    gen = torch.Generator().manual_seed(1234)
    seen_dense = seen_hashed = False
    for trial in range(12):
        cfg = _random_config(rng)
        lay = level_layout(cfg)
        seen_dense |= bool((~lay.hashed).any())
        seen_hashed |= bool(lay.hashed.any())
        n = rng.choice([1, 17, 2000, 9000])
        x = torch.rand(n, 3, generator=gen)
        params = random_params(cfg, gen)
        dy = torch.randn(n, cfg.n_output_dims, generator=gen)
        ref = run_impl(x, params, cfg, "torch", dy)
        got = run_impl(x, params, cfg, "cpu", dy)
        for what, a, b in zip(("forward", "d/dparams", "d/dx"), got, ref):
            assert a.shape == b.shape and a.dtype == torch.float32
            assert rel_err(a, b) < 1e-5, f"trial {trial} {cfg}: {what} rel err {rel_err(a, b):.2e}"
    assert seen_dense and seen_hashed


@needs_native
def test_large_n_spans_several_openmp_chunks():
    cfg = HashGridConfig(n_levels=6, features_per_level=2, log2_hashmap_size=12, base_resolution=8, per_level_scale=2.0)
    gen = torch.Generator().manual_seed(3)
    n = 40_000  # ten 4096-point chunks per level
    x = torch.rand(n, 3, generator=gen)
    params = random_params(cfg, gen)
    dy = torch.randn(n, cfg.n_output_dims, generator=gen)
    ref = run_impl(x, params, cfg, "torch", dy)
    got = run_impl(x, params, cfg, "cpu", dy)
    for what, a, b in zip(("forward", "d/dparams", "d/dx"), got, ref):
        assert rel_err(a, b) < 1e-5, f"{what}: rel err {rel_err(a, b):.2e}"
    # Every point's dL/dx is written (thread-private partial sums reach the output).
    assert torch.count_nonzero(got[2].abs().sum(1)) == n


@needs_native
@pytest.mark.parametrize("impl", ["cpu", pytest.param("cuda", marks=[pytest.mark.cuda, needs_cuda])])
def test_native_gradient_for_x_only_or_params_only(impl):
    # The kernels skip the table scatter (grad_params == 0) or the dL/dx accumulation (grad_x == 0).
    cfg = HashGridConfig(n_levels=6, features_per_level=2, log2_hashmap_size=10, base_resolution=4, per_level_scale=1.8)
    gen = torch.Generator().manual_seed(21)
    x = torch.rand(3000, 3, generator=gen).to(impl)
    params = random_params(cfg, gen).to(impl)
    dy = torch.randn(3000, cfg.n_output_dims, generator=gen).to(impl)
    _, ref_p, ref_x = run_impl(x, params, cfg, "torch", dy)
    # Frozen map (tracking): only dL/dx.
    xr = x.clone().requires_grad_(True)
    (hash_encode(xr, params, cfg, backend=impl) * dy).sum().backward()
    assert rel_err(xr.grad, ref_x) < 1e-5
    # Fixed points (mapping): only dL/dparams.
    pr = params.clone().requires_grad_(True)
    (hash_encode(x, pr, cfg, backend=impl) * dy).sum().backward()
    assert rel_err(pr.grad, ref_p) < 1e-5


def _cell_safe_points(cfg: HashGridConfig, n: int, gen: torch.Generator, margin: float = 1e-3) -> torch.Tensor:
    """Points whose fractional cell position is at least `margin` from every face, at every level."""
    scale = torch.from_numpy(level_layout(cfg).scale.astype(np.float64))
    x = torch.rand(8 * n, 3, generator=gen, dtype=torch.float64) * 0.98 + 0.01
    frac = (x[:, None, :] * scale[None, :, None] + 0.5) % 1.0
    ok = ((frac > margin) & (frac < 1 - margin)).all(dim=2).all(dim=1)
    assert ok.sum() >= n
    return x[ok][:n]


def test_twin_gradcheck_float64():
    cfg = HashGridConfig(n_levels=3, features_per_level=2, log2_hashmap_size=8, base_resolution=3, per_level_scale=2.0)
    assert level_layout(cfg).hashed.tolist() == [False, False, True]
    gen = torch.Generator().manual_seed(11)
    x = _cell_safe_points(cfg, 6, gen).requires_grad_(True)
    params = random_params(cfg, gen, torch.float64).requires_grad_(True)
    fn = lambda xx, pp: hash_encode(xx, pp, cfg, backend="torch")  # noqa: E731
    assert torch.autograd.gradcheck(fn, (x, params), eps=1e-6, atol=1e-6, rtol=1e-5)


@needs_native
def test_boundary_and_outside_points():
    cfg = HashGridConfig(n_levels=5, features_per_level=2, log2_hashmap_size=8, base_resolution=4, per_level_scale=2.0)
    below1 = float(np.nextafter(np.float32(1), np.float32(0)))
    x = torch.tensor(
        [
            [0.0, 0.0, 0.0],
            [1.0, 1.0, 1.0],
            [below1, below1, below1],
            [0.0, 1.0, below1],
            [-0.25, 0.5, 1.75],  # outside: clamped to [0, 0.5, 1]
            [0.0, 0.5, 1.0],
            [-1e9, 2.0, 0.3],
        ],
        dtype=torch.float32,
    )
    gen = torch.Generator().manual_seed(5)
    params = random_params(cfg, gen)
    dy = torch.randn(len(x), cfg.n_output_dims, generator=gen)
    ref = run_impl(x, params, cfg, "torch", dy)
    got = run_impl(x, params, cfg, "cpu", dy)
    for what, a, b in zip(("forward", "d/dparams", "d/dx"), got, ref):
        assert torch.isfinite(a).all()
        assert rel_err(a, b) < 1e-5, f"{what}: rel err {rel_err(a, b):.2e}"
    y, _, gx = got
    torch.testing.assert_close(y[4], y[5], rtol=0, atol=0)  # clamping reads the nearest boundary point
    assert gx[4, 0] == 0 and gx[4, 2] == 0 and gx[4, 1] != 0  # no gradient along clamped axes
    assert gx[6, 0] == 0 and gx[6, 1] == 0 and gx[6, 2] != 0
    assert gx[1].abs().sum() > 0  # exactly 1 is inside: the clamp passes the gradient


@pytest.mark.parametrize("backend", ["torch", "cpu"])
def test_single_and_zero_points(backend):
    if backend not in _backend.available("hashgrid"):
        pytest.skip(f"backend {backend} not available: {_backend.native().error or 'not built'}")
    cfg = HashGridConfig(n_levels=4, features_per_level=4, log2_hashmap_size=10, base_resolution=8)
    gen = torch.Generator().manual_seed(2)
    params = random_params(cfg, gen)
    x1 = torch.tensor([[0.3, 0.6, 0.9]])
    y1, gp1, gx1 = run_impl(x1, params, cfg, backend, torch.ones(1, 16))
    assert y1.shape == (1, 16)
    ref = torch.from_numpy(_reference_point(x1[0].numpy(), params.numpy(), cfg)).float()
    torch.testing.assert_close(y1[0], ref, rtol=1e-5, atol=1e-6)
    # The weights of one level sum to 1, so each level's table gradient sums to F (dy = 1).
    assert gp1.sum().item() == pytest.approx(cfg.n_levels * cfg.features_per_level, rel=1e-5)
    assert gx1.shape == (1, 3)
    x0 = torch.empty(0, 3)
    y0, gp0, gx0 = run_impl(x0, params, cfg, backend, torch.empty(0, 16))
    assert y0.shape == (0, 16) and gx0.shape == (0, 3)
    assert torch.count_nonzero(gp0) == 0


# ---- bad input ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("backend", ["torch", "cpu"])
def test_wrong_shapes_and_values_are_rejected(backend):
    if backend not in _backend.available("hashgrid"):
        pytest.skip(f"backend {backend} not available: {_backend.native().error or 'not built'}")
    cfg = HashGridConfig(n_levels=2, log2_hashmap_size=8, base_resolution=4)
    params = torch.zeros(level_layout(cfg).n_entries, 2)
    with pytest.raises(ValueError, match=r"x: expected a tensor of shape \[N, 3\], got \[5, 2\]"):
        hash_encode(torch.rand(5, 2), params, cfg, backend=backend)
    with pytest.raises(ValueError, match=r"x: expected a tensor of shape \[N, 3\], got \[3\]"):
        hash_encode(torch.rand(3), params, cfg, backend=backend)
    with pytest.raises(ValueError, match=r"params: expected a tensor of shape \[%d, 2\]" % level_layout(cfg).n_entries):
        hash_encode(torch.rand(5, 3), params[:-1], cfg, backend=backend)
    bad = torch.rand(5, 3)
    bad[2, 1] = float("nan")
    with pytest.raises(ValueError, match="x: contains NaN or inf"):
        hash_encode(bad, params, cfg, backend=backend, check_finite=True)
    with pytest.raises(ValueError, match="x: contains NaN or inf"):
        HashGrid(cfg, backend=backend, check_finite=True)(bad)
    with pytest.raises(ValueError, match="float64"):
        hash_encode(torch.rand(5, 3, dtype=torch.float64), params, cfg, backend=backend)
    with pytest.raises(TypeError, match="cfg: expected a HashGridConfig"):
        hash_encode(torch.rand(5, 3), params, {"n_levels": 2}, backend=backend)
    # The default (check_finite=False): NaN is read as 0 (never out of bounds) by every backend.
    out = hash_encode(bad, params.uniform_(), cfg, backend=backend)
    fixed = bad.clone()
    fixed[2, 1] = 0.0
    torch.testing.assert_close(out, hash_encode(fixed, params, cfg, backend=backend))


@needs_native
def test_native_rejects_float64_and_accepts_noncontiguous():
    cfg = HashGridConfig(n_levels=3, log2_hashmap_size=8, base_resolution=4)
    gen = torch.Generator().manual_seed(9)
    params = random_params(cfg, gen)
    with pytest.raises(ValueError, match=r"x: backend 'cpu' expects float32 \[N, 3\], got torch.float64"):
        hash_encode(torch.rand(4, 3, dtype=torch.float64), params, cfg, backend="cpu")
    with pytest.raises(ValueError, match=r"params: backend 'cpu' expects float32"):
        hash_encode(torch.rand(4, 3), params.double(), cfg, backend="cpu")
    xt = torch.rand(3, 50, generator=gen).t()  # [50, 3], not contiguous
    assert not xt.is_contiguous()
    wide = torch.rand(params.shape[0], 4, generator=gen)
    pt = wide[:, ::2]  # [E, 2], not contiguous
    assert not pt.is_contiguous()
    got = hash_encode(xt, pt, cfg, backend="cpu")
    torch.testing.assert_close(got, hash_encode(xt.contiguous(), pt.contiguous(), cfg, backend="torch"), rtol=1e-5, atol=1e-6)


@needs_native
def test_native_backward_takes_noncontiguous_and_broadcast_grads():
    # Autograd hands the backward expanded (stride 0) or strided gradients; the kernels need dense rows.
    cfg = HashGridConfig(n_levels=4, features_per_level=2, log2_hashmap_size=9, base_resolution=4)
    gen = torch.Generator().manual_seed(17)
    x = torch.rand(300, 3, generator=gen)
    params = random_params(cfg, gen)
    for loss in (lambda y: y.sum(), lambda y: y[:, ::2].sum() + 3 * y.t()[1].sum()):
        grads = []
        for backend in ("torch", "cpu"):
            xr, pr = x.clone().requires_grad_(True), params.clone().requires_grad_(True)
            loss(hash_encode(xr, pr, cfg, backend=backend)).backward()
            grads.append((pr.grad, xr.grad))
        for a, b in zip(grads[1], grads[0]):
            assert rel_err(a, b) < 1e-5


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="HashGridConfig.features_per_level"):
        HashGridConfig(features_per_level=3)
    with pytest.raises(ValueError, match="HashGridConfig.n_levels"):
        HashGridConfig(n_levels=0)
    with pytest.raises(ValueError, match="HashGridConfig.n_levels"):
        HashGridConfig(n_levels=33)
    with pytest.raises(ValueError, match="HashGridConfig.log2_hashmap_size"):
        HashGridConfig(log2_hashmap_size=31)
    with pytest.raises(ValueError, match="HashGridConfig.finest_resolution"):
        HashGridConfig(per_level_scale=1.5, finest_resolution=512)
    with pytest.raises(ValueError, match="HashGridConfig.per_level_scale"):
        HashGridConfig(per_level_scale=0.5)


@needs_native
def test_native_binding_guards_memory_safety():
    nat = _backend.native_module()
    cfg = HashGridConfig(n_levels=2, log2_hashmap_size=8, base_resolution=4)
    lay = level_layout(cfg)
    x = np.random.rand(10, 3).astype(np.float32)
    params = np.zeros((lay.n_entries, 2), np.float32)
    out = np.empty((10, 4), np.float32)
    args = [lay.scale, lay.resolution, lay.offset, lay.size]
    nat.hashgrid_forward(x, params, *args, out, 2)  # a correct call works
    short = np.zeros((lay.n_entries - 1, 2), np.float32)
    with pytest.raises(ValueError, match="exceed the parameter table"):
        nat.hashgrid_forward(x, short, *args, out, 2)
    with pytest.raises(ValueError, match=r"out: expected shape \[10, 4\]"):
        nat.hashgrid_forward(x, params, *args, np.empty((10, 5), np.float32), 2)
    with pytest.raises(TypeError):  # a float64 output would be silently converted: refused instead
        nat.hashgrid_forward(x, params, *args, np.empty((10, 4), np.float64), 2)
    with pytest.raises(ValueError, match="grad_x"):
        nat.hashgrid_backward(x, params, out, *args, np.zeros_like(params), np.empty((10, 3), np.float64), None, 2)
    with pytest.raises(ValueError, match=r"touched: expected shape \[%d\]" % lay.n_entries):
        nat.hashgrid_backward(x, params, out, *args, np.zeros_like(params), None, np.zeros(3, np.uint8), 2)
    with pytest.raises(ValueError, match="n_threads: expected >= 1"):
        nat.hashgrid_forward(x, params, *args, out, 0)
    # Levels sharing rows would give the backward two writers per row: make_layout refuses them.
    overlap = lay.offset.copy()
    overlap[1] = overlap[1] - 1
    with pytest.raises(ValueError, match="levels 0 and 1 overlap"):
        nat.hashgrid_forward(x, params, lay.scale, lay.resolution, overlap, lay.size, out, 2)
    # A subset of levels (the read path) is a valid layout: disjoint, in bounds.
    nat.hashgrid_forward(x, params, lay.scale[1:], lay.resolution[1:], lay.offset[1:], lay.size[1:],
                         np.empty((10, 2), np.float32), 2)


# ---- the SLAM loop's paths: frozen table, in-place accumulation, touched rows, reads, threads -------------


def _grid_case(seed: int = 3, n: int = 3000, log2: int = 12):
    cfg = HashGridConfig(n_levels=6, features_per_level=2, log2_hashmap_size=log2, base_resolution=4,
                         per_level_scale=1.8)
    gen = torch.Generator().manual_seed(seed)
    grid = HashGrid(cfg)
    with torch.no_grad():
        grid.params.copy_(random_params(cfg, gen))
    x = torch.rand(n, 3, generator=gen) * 0.6 + 0.2
    dy = torch.randn(n, cfg.n_output_dims, generator=gen)
    return cfg, grid, x, dy


@needs_native
def test_frozen_table_gives_dx_only_and_matches_the_full_backward(monkeypatch):
    # One thread: with several, dL/dx sums the levels in the order the threads took them (the kernel's
    # documented trade), so two runs agree to rounding only; with one the paths must agree bit for bit.
    monkeypatch.setenv("SLC2_NUM_THREADS", "1")
    cfg, grid, x, dy = _grid_case()
    ref = run_impl(x, grid.params, cfg, "torch", dy)
    xr = x.clone().requires_grad_(True)
    (grid(xr, table_grad=False) * dy).sum().backward()
    assert grid.params.grad is None and int(grid.touched.sum()) == 0  # no table gradient at all
    assert rel_err(xr.grad, ref[2]) < 1e-5
    # The same through the functional op with a params that does not require grad.
    xf = x.clone().requires_grad_(True)
    (hash_encode(xf, grid.params.detach(), cfg, backend="cpu") * dy).sum().backward()
    assert torch.equal(xf.grad, xr.grad)


@needs_native
def test_table_grad_accumulates_in_place_and_marks_touched_rows():
    cfg, grid, x, dy = _grid_case()
    ref = run_impl(x, grid.params, cfg, "torch", dy)
    xr = x.clone().requires_grad_(True)
    (grid(xr) * dy).sum().backward()
    buf = grid.params.grad
    assert rel_err(buf, ref[1]) < 1e-5 and rel_err(xr.grad, ref[2]) < 1e-5
    (grid(x) * dy).sum().backward()  # second backward: added into the same buffer, no new tensor
    assert grid.params.grad is buf
    assert rel_err(buf, 2 * ref[1]) < 1e-5
    # touched marks exactly the rows the points' corners address (read off the twin's gradient of the sum
    # of all outputs: every corner weight of a random point is non-zero).
    rows = run_impl(x, grid.params, cfg, "torch", torch.ones_like(dy))[1].ne(0).any(dim=1)
    assert torch.equal(grid.touched.bool(), rows)
    assert 0 < int(rows.sum()) < rows.numel()
    # accumulate_grad=False gives the dense autograd gradient instead (torch.autograd.grad works).
    plain = HashGrid(cfg, accumulate_grad=False)
    with torch.no_grad():
        plain.params.copy_(grid.params)
    (g,) = torch.autograd.grad((plain(x) * dy).sum(), plain.params)
    assert rel_err(g, ref[1]) < 1e-5


@pytest.mark.parametrize("backend", ["torch", "cpu"])
def test_read_returns_level_subsets_and_an_in_bounds_mask(backend):
    if backend not in _backend.available("hashgrid"):
        pytest.skip(f"backend {backend} not available: {_backend.native().error or 'not built'}")
    cfg, grid, x, _ = _grid_case(n=200)
    grid.backend = backend
    x = x.clone()
    x[:4] = torch.tensor([[1.0, 0.0, 0.5], [1.2, 0.5, 0.5], [0.5, -1e-3, 0.5], [float("nan"), 0.5, 0.5]])
    full = hash_encode(x, grid.params.detach(), cfg, backend="torch")
    codes, inside = grid.read(x)
    assert not codes.requires_grad and inside.dtype == torch.bool
    assert inside.tolist()[:4] == [True, False, False, False] and bool(inside[4:].all())
    assert rel_err(codes, full) < 1e-6
    F = cfg.features_per_level
    sub, _ = grid.read(x, levels=[4, 1])
    assert sub.shape == (200, 2 * F)
    torch.testing.assert_close(sub, torch.cat((full[:, 4 * F:5 * F], full[:, F:2 * F]), 1), rtol=1e-6, atol=1e-7)
    # Clamped points read the boundary codes (the mask is what tells them apart).
    torch.testing.assert_close(codes[1], grid.read(torch.tensor([[1.0, 0.5, 0.5]]))[0][0])
    for bad in ([], [1, 1], [6], [-1]):
        with pytest.raises(ValueError, match="levels: expected distinct indices in"):
            grid.read(x, levels=bad)


@needs_native
def test_backward_deterministic_across_thread_counts(monkeypatch):
    """The backward gives each level one writer and sums in point order: d/dparams is bitwise the same for any
    team size, 8 threads (more than this machine has cores) included; d/dx agrees to rounding."""
    cfg, grid, x, dy = _grid_case(n=40_000, log2=14)
    ref = run_impl(x, grid.params, cfg, "torch", dy)
    outs = {}
    for n_threads in ("1", "3", "8"):
        monkeypatch.setenv("SLC2_NUM_THREADS", n_threads)
        assert _backend.num_threads() == int(n_threads)
        outs[n_threads] = run_impl(x, grid.params, cfg, "cpu", dy)
    for n_threads, (y, gp, gx) in outs.items():
        assert torch.equal(gp, outs["1"][1]), f"d/dparams with {n_threads} threads differs from 1 thread"
        assert torch.equal(y, outs["1"][0])
        assert rel_err(gx, ref[2]) < 1e-5 and rel_err(gp, ref[1]) < 1e-5
    again = run_impl(x, grid.params, cfg, "cpu", dy)  # same team size, second run: same bits
    assert torch.equal(again[1], outs["8"][1])
    monkeypatch.setenv("SLC2_NUM_THREADS", "zero")
    with pytest.raises(ValueError, match="SLC2_NUM_THREADS: expected an integer >= 1"):
        _backend.num_threads()


@needs_native
def test_backward_under_omp_num_threads_8_matches_one_thread(tmp_path, monkeypatch):
    """A fresh process with OMP_NUM_THREADS=8 on 2 cores: d/dparams is bitwise what one thread gives. torch caps
    get_num_threads() at the core count (it reports 2 under OMP_NUM_THREADS=8 here), so the child asks for 8
    team threads through SLC2_NUM_THREADS."""
    cfg, grid, x, dy = _grid_case(n=30_000, log2=13)
    torch.save(dict(x=x, p=grid.params.detach(), dy=dy), tmp_path / "in.pt")
    code = (
        "import sys, torch; from slc2 import _backend; from slc2.ops.hashgrid import HashGridConfig, hash_encode\n"
        "assert _backend.num_threads() == 8, _backend.num_threads()\n"
        "a = torch.load(sys.argv[1] + '/in.pt'); p = a['p'].clone().requires_grad_(True)\n"
        f"cfg = HashGridConfig(**{dict(n_levels=6, features_per_level=2, log2_hashmap_size=13, base_resolution=4, per_level_scale=1.8)!r})\n"
        "(hash_encode(a['x'], p, cfg, backend='cpu') * a['dy']).sum().backward()\n"
        "torch.save(p.grad, sys.argv[1] + '/grad.pt')\n"
    )
    import slc2

    # The child imports the same slc2 as this process (the installed package in CI, a source tree with
    # SLC2_NATIVE_DIR when developing), so it finds the same native module.
    pkg_parent = os.path.dirname(os.path.dirname(os.path.abspath(slc2.__file__)))
    env = dict(os.environ, OMP_NUM_THREADS="8", SLC2_NUM_THREADS="8", PYTHONPATH=pkg_parent)
    res = subprocess.run([sys.executable, "-c", code, str(tmp_path)], env=env, capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr
    monkeypatch.setenv("SLC2_NUM_THREADS", "1")
    one = run_impl(x, grid.params, cfg, "cpu", dy)[1]
    assert torch.equal(torch.load(tmp_path / "grad.pt"), one)


# ---- the module and the backend switch ------------------------------------------------------------------


def test_hashgrid_module_trains():
    cfg = HashGridConfig(n_levels=4, log2_hashmap_size=10, base_resolution=4)
    torch.manual_seed(0)
    grid = HashGrid(cfg)
    assert grid.params.shape == (level_layout(cfg).n_entries, 2)
    assert grid.params.abs().max() <= 1e-4
    assert grid.level_codes(2).shape == (int(level_layout(cfg).size[2]), 2)
    x = torch.rand(256, 3)
    target = torch.randn(256, grid.n_output_dims) * 0.1
    opt = torch.optim.Adam(grid.parameters(), lr=1e-2)
    first = None
    for _ in range(30):
        loss = ((grid(x) - target) ** 2).mean()
        first = loss.item() if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.5 * first


def test_backend_torch_env_hides_native():
    code = (
        "import torch\n"
        "from slc2 import _backend\n"
        "from slc2.ops.hashgrid import HashGridConfig, hash_encode, level_layout\n"
        "assert _backend.available('hashgrid') == ['torch'], _backend.available('hashgrid')\n"
        "cfg = HashGridConfig(n_levels=2, log2_hashmap_size=8, base_resolution=4)\n"
        "p = torch.zeros(level_layout(cfg).n_entries, 2, requires_grad=True)\n"
        "x = torch.rand(7, 3, requires_grad=True)\n"
        "hash_encode(x, p, cfg).sum().backward()\n"
        "assert p.grad.sum().item() > 0 and x.grad.shape == (7, 3)\n"
        "try:\n"
        "    hash_encode(x, p, cfg, backend='cpu')\n"
        "except ValueError as e:\n"
        "    assert 'not available' in str(e), e\n"
        "else:\n"
        "    raise SystemExit('backend=cpu should be refused under SLC2_BACKEND=torch')\n"
        "print('ok')\n"
    )
    env = dict(os.environ, SLC2_BACKEND="torch", PYTHONPATH=os.path.join(ROOT, "python"))
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and res.stdout.strip() == "ok", res.stderr


# ---- CUDA -----------------------------------------------------------------------------------------------


@pytest.mark.cuda
@needs_cuda
def test_cuda_matches_twin_and_cpu():
    rng = random.Random(99)
    gen = torch.Generator().manual_seed(99)
    for trial in range(8):
        cfg = _random_config(rng)
        n = rng.choice([1, 1000, 70_000])
        x = torch.rand(n, 3, generator=gen)
        x[: min(n, 4)] = torch.tensor([[0.0, 1.0, 0.5], [1.0, 1.0, 1.0], [-0.5, 0.2, 1.5], [0.0, 0.0, 0.0]])[: min(n, 4)]
        params = random_params(cfg, gen)
        dy = torch.randn(n, cfg.n_output_dims, generator=gen)
        ref = run_impl(x.cuda(), params.cuda(), cfg, "torch", dy.cuda())
        got = run_impl(x.cuda(), params.cuda(), cfg, "cuda", dy.cuda())
        for what, a, b in zip(("forward", "d/dparams", "d/dx"), got, ref):
            assert a.is_cuda
            assert rel_err(a, b) < 1e-5, f"trial {trial} {cfg}: {what} rel err {rel_err(a, b):.2e}"
        if "cpu" in _backend.available("hashgrid"):
            cpu = run_impl(x, params, cfg, "cpu", dy)
            for what, a, b in zip(("forward", "d/dparams", "d/dx"), got, cpu):
                assert rel_err(a, b) < 1e-5, f"trial {trial}: cuda vs cpu {what} rel err {rel_err(a, b):.2e}"


@pytest.mark.cuda
@needs_cuda
def test_cuda_zero_points_module_and_errors():
    cfg = HashGridConfig(n_levels=4, log2_hashmap_size=12, base_resolution=8)
    grid = HashGrid(cfg).cuda()
    y = grid(torch.empty(0, 3, device="cuda"))
    assert y.shape == (0, 8) and y.is_cuda
    x = torch.rand(300, 3, device="cuda", requires_grad=True)
    grid(x).square().sum().backward()
    assert grid.params.grad.abs().sum() > 0 and x.grad.shape == (300, 3)
    assert _backend.resolve("hashgrid", None, "cuda") == "cuda"
    with pytest.raises(ValueError, match="one device"):
        hash_encode(torch.rand(3, 3), grid.params, cfg)
    with pytest.raises(ValueError, match="backend 'cpu' needs CPU tensors"):
        hash_encode(x, grid.params, cfg, backend="cpu")
