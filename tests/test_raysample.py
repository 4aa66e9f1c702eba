"""Ray generation and depth-guided sampling: native kernels against the pure-torch twin, the sampling rule,
gradients to the pose, argument checks, the camera helpers, and a compile check of the CUDA kernel."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from slc2 import _backend
from slc2.geometry import camera
from slc2.geometry.se3 import quat_to_rotmat
from slc2.ops import raysample as rs

ROOT = Path(__file__).resolve().parents[1]

needs_native = pytest.mark.skipif(
    not _backend.has_native("raysample"),
    reason=f"native raysample kernels not loaded ({_backend.native().error or 'module built without raysample'})",
)
needs_cuda = pytest.mark.skipif(
    not _backend.cuda_usable(), reason="needs a CUDA build of slc2._native and a CUDA device visible to torch"
)

NATIVE = [
    pytest.param("cpu", marks=needs_native),
    pytest.param("cuda", marks=[pytest.mark.cuda, needs_native, needs_cuda]),
]
NEAR, FAR, RANGE = 0.1, 4.0, 0.15


def ds(n_uniform=32, n_surface=11, near=NEAR, far=FAR, surface_range=RANGE, perturb=False) -> rs.DepthSampling:
    """The tests' sampling settings (this file's NEAR, FAR, RANGE unless given)."""
    return rs.DepthSampling(n_uniform, n_surface, near, far, surface_range, perturb)


def random_camera(rng: np.random.Generator, n_poses: int, dtype=torch.float64):
    """Intrinsics (fx, fy, cx, cy) of a 640x480 camera and ``n_poses`` random c2w [n, 4, 4]."""
    intr = (rng.uniform(400, 600), rng.uniform(400, 600), rng.uniform(300, 340), rng.uniform(220, 260))
    poses = np.tile(np.eye(4), (n_poses, 1, 1))
    poses[:, :3, :3] = quat_to_rotmat(rng.normal(size=(n_poses, 4)))
    poses[:, :3, 3] = rng.uniform(-3, 3, size=(n_poses, 3))
    return intr, torch.tensor(poses, dtype=dtype)


def holey_depth(rng: np.random.Generator, n: int, dtype=torch.float64) -> torch.Tensor:
    """Depth in (0, 1.2 far) with holes: 0, NaN, negative, +inf and beyond-far readings."""
    d = rng.uniform(0.0, 1.2 * FAR, size=n)
    holes = rng.choice(n, size=n // 4, replace=False)
    d[holes[0::4]] = 0.0
    d[holes[1::4]] = np.nan
    d[holes[2::4]] = -0.5
    d[holes[3::4]] = np.inf
    return torch.tensor(d, dtype=dtype)


def random_pixels(rng: np.random.Generator, n: int, dtype=torch.float64) -> torch.Tensor:
    return torch.tensor(rng.uniform(0, 1, size=(n, 2)) * [640, 480], dtype=dtype)


def case(seed: int, n: int, per_ray: bool, dtype, device="cpu"):
    rng = np.random.default_rng(seed)
    intr, poses = random_camera(rng, n if per_ray else 1, dtype)
    c2w = poses if per_ray else poses[0]
    return (random_pixels(rng, n, dtype).to(device), intr, c2w.to(device), holey_depth(rng, n, dtype).to(device))


def assert_same(a: torch.Tensor, b: torch.Tensor, what: str):
    assert a.shape == b.shape and a.dtype == b.dtype, f"{what}: {a.shape}/{a.dtype} vs {b.shape}/{b.dtype}"
    a, b = a.cpu(), b.cpu()
    same = (a == b) | (torch.isnan(a) & torch.isnan(b))
    assert bool(same.all()), f"{what}: {int((~same).sum())} entries differ, max |diff| {float((a - b).abs().nanmax())}"


# ---- native vs twin ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("backend", NATIVE)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("per_ray", [False, True])
@pytest.mark.parametrize("n", [37, 5000])  # below and above the OpenMP threshold
def test_fused_matches_twin_exactly_unperturbed(backend, dtype, per_ray, n):
    pix, intr, c2w, depth = case(1 + n + per_ray, n, per_ray, dtype, backend)
    sp = ds()
    ref = rs.rays_and_samples(pix, intr, c2w, depth, sp, backend="torch")
    got = rs.rays_and_samples(pix, intr, c2w, depth, sp, backend=backend)
    for name, a, b in zip(rs.RaySamples._fields, got, ref):
        assert_same(a, b, name)
    # The separate ops give the same bits as the fused one.
    o, d = rs.pixel_rays(pix, intr, c2w, backend=backend)
    t = rs.depth_guided_samples(depth, sp, backend=backend)
    assert_same(o, ref.origins, "pixel_rays origins")
    assert_same(d, ref.dirs, "pixel_rays dirs")
    assert_same(t, ref.t, "depth_guided_samples")
    assert_same(rs.sample_points(o, d, t), ref.points, "sample_points")


@pytest.mark.parametrize("backend", NATIVE)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("per_ray", [False, True])
@pytest.mark.parametrize("n", [37, 3000])  # below and above the OpenMP threshold
def test_fused_matches_twin_exactly_perturbed(backend, dtype, per_ray, n):
    """The kernels hash the jitter from the seed exactly as the twin does: same bits given the seed (explicit, or
    drawn from the generator)."""
    pix, intr, c2w, depth = case(7 + n + per_ray, n, per_ray, dtype, backend)
    sp = ds(perturb=True)
    ref = rs.rays_and_samples(pix, intr, c2w, depth, sp, seed=1234, backend="torch")
    got = rs.rays_and_samples(pix, intr, c2w, depth, sp, seed=1234, backend=backend)
    for name, a, b in zip(rs.RaySamples._fields, got, ref):
        assert_same(a, b, name)
    assert_same(rs.depth_guided_samples(depth, sp, seed=1234, backend=backend), ref.t, "depth_guided_samples")
    g = torch.Generator(device=backend)
    g.manual_seed(77)
    drawn = rs.rays_and_samples(pix, intr, c2w, depth, sp, generator=g, backend=backend)
    g.manual_seed(77)
    seed = int(torch.randint(0, 2**62, (1,), generator=g, device=backend).item())
    assert_same(drawn.t, rs.rays_and_samples(pix, intr, c2w, depth, sp, seed=seed, backend="torch").t, "drawn seed")
    # The jitter is really used: it moves the samples off the stratum centres, and another seed moves them
    # elsewhere.
    plain = rs.rays_and_samples(pix, intr, c2w, depth, ds(), backend=backend)
    assert float((ref.t != plain.t).double().mean()) > 0.99
    other = rs.rays_and_samples(pix, intr, c2w, depth, sp, seed=99, backend=backend)
    assert float((other.t != ref.t).double().mean()) > 0.99


def _hash32_np(x: np.ndarray) -> np.ndarray:
    """The documented hash32 in plain uint32 arithmetic (numpy wraps uint32 products modulo 2^32)."""
    x = x.astype(np.uint32)
    with np.errstate(over="ignore"):
        x ^= x >> np.uint32(16)
        x *= np.uint32(0x21F0AAAD)
        x ^= x >> np.uint32(15)
        x *= np.uint32(0x735A2D97)
        x ^= x >> np.uint32(15)
    return x


def _jitter_np(n: int, s: int, seed: int) -> np.ndarray:
    """The documented jitter [n, s] in uint32 arithmetic, independently of the twin's int64 evaluation."""
    key0 = _hash32_np(np.array([(seed & 0xFFFFFFFF) ^ 0x6A09E667]))
    key1 = _hash32_np(np.array([(seed >> 32) ^ 0xBB67AE85], dtype=np.uint32) ^ key0)
    r = np.arange(n, dtype=np.uint64)
    lo, hi = (r & np.uint64(0xFFFFFFFF)).astype(np.uint32), (r >> np.uint64(32)).astype(np.uint32)
    ray = _hash32_np(_hash32_np(lo ^ key0) ^ hi ^ key1)
    with np.errstate(over="ignore"):
        slot = np.arange(s, dtype=np.uint32) * np.uint32(0x9E3779B9)
    return (_hash32_np(ray[:, None] ^ slot[None, :]) >> np.uint32(8)).astype(np.float64) / 2**24


def test_jitter_is_the_documented_hash():
    """The twin's int64 evaluation equals the 32-bit definition (no int64 overflow, logical shifts), for
    seeds with high bits set and hash inputs at the top of the 32-bit range."""
    from slc2.ops import _torch_ref as ref

    for seed in (0, 1, 2**32 - 1, 2**32, 2**62 - 1, 0x5DEECE66D1234567):
        got = ref.raysample_jitter(300, 43, seed, torch.float64, "cpu").numpy()
        np.testing.assert_array_equal(got, _jitter_np(300, 43, seed))
    x = np.array([0, 1, 2**31 - 1, 2**31, 2**32 - 2, 2**32 - 1], dtype=np.uint64)
    got = ref._raysample_hash32(torch.tensor(x.astype(np.int64)))
    assert int(got.min()) >= 0 and int(got.max()) < 2**32
    np.testing.assert_array_equal(got.numpy().astype(np.uint32), _hash32_np(x))
    # float32 holds the 24-bit values exactly.
    j32 = ref.raysample_jitter(300, 43, 7, torch.float32, "cpu")
    assert torch.equal(j32.double(), ref.raysample_jitter(300, 43, 7, torch.float64, "cpu"))
    # The SLAM passes small consecutive counters as seeds: every ray, ray 0 included, must get new jitter
    # from each (an earlier key schedule gave ray 0 one fixed jitter for all seeds below 2^32).
    js = torch.stack([ref.raysample_jitter(4, 43, seed, torch.float64, "cpu") for seed in range(6)])
    for a in range(6):
        for b in range(a):
            assert bool((js[a] != js[b]).any(dim=1).all()), (a, b)
    with pytest.raises(ValueError, match="seed: expected 0 <= seed < 2"):
        ref.raysample_jitter(3, 4, -1, torch.float32, "cpu")


@pytest.mark.parametrize("backend", ["torch", pytest.param("cpu", marks=needs_native)])
def test_jitter_statistics(backend):
    """Recovered from the samples themselves (43 disjoint uniform strata, no surface band): the jitter is
    uniform on [0, 1) and uncorrelated between adjacent samples, adjacent rays and successive calls."""
    n, s = 20000, 43
    g = torch.Generator().manual_seed(17)
    depth = torch.zeros(n, dtype=torch.float64)
    kw = dict(sampling=rs.DepthSampling(s, 0, 0.0, float(s), 0.1, perturb=True), generator=g)
    k = torch.arange(s, dtype=torch.float64)
    u1 = (rs.depth_guided_samples(depth, backend=backend, **kw) - k).numpy()
    u2 = (rs.depth_guided_samples(depth, backend=backend, **kw) - k).numpy()
    for u in (u1, u2):
        assert u.min() >= -1e-12 and u.max() < 1.0  # t - k rounds: a jitter of 0 may read as -1e-14
        m = u.size
        assert abs(u.mean() - 0.5) < 4 * math.sqrt(1 / 12 / m)
        assert abs(u.var() - 1 / 12) < 4 * math.sqrt(1 / 180 / m)
        counts = np.bincount((u * 64).astype(int).ravel(), minlength=64)
        chi2 = float((((counts - m / 64) ** 2) / (m / 64)).sum())
        assert chi2 < 63 + 6 * math.sqrt(2 * 63)  # ~6 sigma of chi^2 with 63 degrees of freedom
        # Correlations ~ N(0, 1/m): adjacent samples of a ray, the same sample of adjacent rays.
        for a, b in ((u[:, :-1], u[:, 1:]), (u[:-1], u[1:])):
            assert abs(np.corrcoef(a.ravel(), b.ravel())[0, 1]) < 5 / math.sqrt(a.size)
    assert abs(np.corrcoef(u1.ravel(), u2.ravel())[0, 1]) < 5 / math.sqrt(u1.size)


@pytest.mark.parametrize("backend", ["torch", pytest.param("cpu", marks=needs_native)])
def test_deterministic_given_the_generator(backend):
    depth = holey_depth(np.random.default_rng(3), 500)
    kw = dict(sampling=ds(perturb=True), backend=backend)
    a = rs.depth_guided_samples(depth, generator=torch.Generator().manual_seed(5), **kw)
    b = rs.depth_guided_samples(depth, generator=torch.Generator().manual_seed(5), **kw)
    assert torch.equal(a, b)
    # A perturbed call advances the generator by one randint draw (the seed), whatever the batch size, so a
    # caller's later draws do not depend on how many rays it sampled.
    g, ref_g = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    rs.depth_guided_samples(holey_depth(np.random.default_rng(4), 7000), generator=g, **kw)
    torch.randint(0, 2**62, (1,), generator=ref_g)
    assert torch.equal(g.get_state(), ref_g.get_state())
    # A ray's jitter depends on its row, not on the rest of the batch: a prefix of the batch gets the
    # prefix of the samples.
    head = rs.depth_guided_samples(depth[:100], generator=torch.Generator().manual_seed(5), **kw)
    assert torch.equal(head, a[:100])
    # Without perturbation the generator is not consumed and the result is the same every time.
    g = torch.Generator().manual_seed(5)
    state = g.get_state()
    c = rs.depth_guided_samples(depth, ds(), generator=g, backend=backend)
    assert torch.equal(g.get_state(), state)
    assert torch.equal(c, rs.depth_guided_samples(depth, ds(), backend=backend))
    # An explicit seed consumes nothing either, and gives what the generator's draw of that seed gives.
    rs.depth_guided_samples(depth, seed=123, generator=g, **kw)
    assert torch.equal(g.get_state(), state)
    seed = int(torch.randint(0, 2**62, (1,), generator=torch.Generator().manual_seed(5)))
    assert torch.equal(rs.depth_guided_samples(depth, seed=seed, **kw), a)


@needs_native
def test_native_accepts_non_contiguous_and_flat_index_inputs():
    rng = np.random.default_rng(11)
    intr, poses = random_camera(rng, 1, torch.float32)
    K = torch.tensor(camera.intrinsics_matrix(*intr), dtype=torch.float32)
    idx = torch.tensor(rng.integers(0, 480 * 640, size=2000))
    pix_t = camera.flat_to_pixels(idx, 640).T.contiguous().T  # [N, 2], column-major
    depth = torch.tensor(rng.uniform(0.2, 3.0, size=(2000, 2)), dtype=torch.float32)[:, 1]  # strided
    c2w = poses[0].T.contiguous().T  # non-contiguous [4, 4]
    ref = rs.rays_and_samples(pix_t, K, c2w, depth, ds(surface_range=0.1), backend="torch")
    got = rs.rays_and_samples(idx, K, c2w, depth, ds(surface_range=0.1), image_size=(480, 640), backend="cpu")
    for name, a, b in zip(rs.RaySamples._fields, got, ref):
        assert_same(a, b, name)


@pytest.mark.parametrize("backend", ["torch", pytest.param("cpu", marks=needs_native)])
def test_empty_batch(backend):
    out = rs.rays_and_samples(
        torch.zeros(0, 2), (500.0, 500.0, 320.0, 240.0), torch.eye(4), torch.zeros(0), backend=backend
    )
    assert out.points.shape == (0, 43, 3) and out.t.shape == (0, 43)


# ---- the sampling rule -----------------------------------------------------------------------------------


@pytest.mark.parametrize("backend", ["torch", pytest.param("cpu", marks=needs_native)])
@pytest.mark.parametrize("perturb", [False, True])
def test_samples_sorted_inside_near_far(backend, perturb):
    depth = holey_depth(np.random.default_rng(4), 4000, torch.float32)
    t = rs.depth_guided_samples(
        depth, ds(perturb=perturb), generator=torch.Generator().manual_seed(0), backend=backend
    )
    assert t.shape == (4000, 43) and t.dtype == torch.float32
    assert bool(torch.isfinite(t).all())
    assert bool((t[:, 1:] >= t[:, :-1]).all()), "samples not sorted"
    assert float(t.min()) >= NEAR and float(t.max()) <= FAR


@pytest.mark.parametrize("backend", ["torch", pytest.param("cpu", marks=needs_native)])
def test_surface_samples_centred_on_measured_depth(backend):
    rng = np.random.default_rng(8)
    d = torch.tensor(rng.uniform(NEAR + RANGE, FAR - RANGE, size=3000))
    # Surface samples alone (n_uniform = 0): the band [d - r, d + r], centred on d.
    t = rs.depth_guided_samples(d, ds(0, 11), backend=backend)
    assert bool((t >= d[:, None] - RANGE - 1e-12).all() and (t <= d[:, None] + RANGE + 1e-12).all())
    torch.testing.assert_close(t.mean(1), d, rtol=0, atol=1e-12)
    torch.testing.assert_close(t[:, 5], d, rtol=0, atol=1e-12)  # odd count: the middle sample sits on d
    # Stratum centres 2r/11 apart, as documented.
    expect = d[:, None] - RANGE + 2 * RANGE * (torch.arange(11, dtype=d.dtype) + 0.5) / 11
    torch.testing.assert_close(t, expect, rtol=0, atol=1e-12)
    # Perturbed: still inside the band, one sample per stratum, mean offset ~ 0 over many rays.
    tp = rs.depth_guided_samples(d, ds(0, 11, perturb=True), seed=2, backend=backend)
    off = (tp - d[:, None]) / (2 * RANGE) * 11 + 5.5  # stratum coordinate in [0, 11)
    assert bool(((off >= -1e-9) & (off < 11 + 1e-9)).all())
    assert bool((off.floor().clamp(0, 10) == torch.arange(11, dtype=d.dtype)).float().mean() > 0.999)
    assert abs(float((tp - d[:, None]).mean())) < 3 * RANGE / math.sqrt(3 * tp.numel())
    # With the uniform samples merged in, every valid ray keeps its 11 samples in the band.
    tm = rs.depth_guided_samples(d, ds(), backend=backend)
    in_band = ((tm >= d[:, None] - RANGE) & (tm <= d[:, None] + RANGE)).sum(1)
    assert bool((in_band >= 11).all())


@pytest.mark.parametrize("backend", ["torch", pytest.param("cpu", marks=needs_native)])
def test_invalid_depth_gets_uniform_samples_only(backend):
    bad = torch.tensor([0.0, float("nan"), -1.0, float("inf"), float("-inf"), FAR * 1.01], dtype=torch.float64)
    t = rs.depth_guided_samples(bad, ds(), backend=backend)
    k_u = (np.arange(32) + 0.5) / 32
    k_s = (np.arange(11) + 0.5) / 11
    expect = np.sort(NEAR + (FAR - NEAR) * np.concatenate([k_u, k_s]))
    for row in t:
        np.testing.assert_allclose(row.numpy(), expect, rtol=0, atol=1e-12)
    # Depth exactly at far is still a surface: its band (clamped at far) replaces the extra uniform ones.
    at_far = rs.depth_guided_samples(torch.tensor([FAR], dtype=torch.float64), ds(), backend=backend)
    assert int((at_far >= FAR - RANGE).sum()) >= 11
    # Perturbed invalid rays: one sample in each of the 32 and each of the 11 strata of [near, far].
    tp = rs.depth_guided_samples(bad.repeat(50), ds(perturb=True), seed=1, backend=backend)
    x = ((tp - NEAR) / (FAR - NEAR)).numpy()
    for row in x:
        cu = np.bincount(np.minimum((row * 32).astype(int), 31), minlength=32)
        cs = np.bincount(np.minimum((row * 11).astype(int), 10), minlength=11)
        assert cu.min() >= 1 and cs.min() >= 1


def test_sampling_config_checks_and_seed_rules():
    cfg = rs.DepthSampling(n_uniform=8, n_surface=3, near=0.2, far=2.0, surface_range=0.05, perturb=True)
    t = rs.depth_guided_samples(torch.tensor([1.0, 0.0]), cfg, generator=torch.Generator().manual_seed(0))
    assert t.shape == (2, 11) and cfg.n_samples == 11
    with pytest.raises(ValueError, match="seed: given, but sampling.perturb is False"):
        rs.depth_guided_samples(torch.ones(2), rs.DepthSampling(), seed=3)
    for bad in (-1, 2**63, 1.5, True):
        with pytest.raises(ValueError, match=r"seed: expected an int in \[0, 2\*\*63\)"):
            rs.depth_guided_samples(torch.ones(2), cfg, seed=bad)
    with pytest.raises(TypeError, match="sampling: expected a DepthSampling"):
        rs.depth_guided_samples(torch.ones(2), dict(n_uniform=3))
    with pytest.raises(ValueError, match="DepthSampling.perturb: expected a bool"):
        rs.DepthSampling(perturb=1)
    with pytest.raises(ValueError, match="near, far"):
        rs.DepthSampling(near=2.0, far=1.0)
    with pytest.raises(ValueError, match="n_uniform"):
        rs.DepthSampling(n_uniform=-1)


# ---- gradients --------------------------------------------------------------------------------------------


def _loss(out: rs.RaySamples, w: dict[str, torch.Tensor]) -> torch.Tensor:
    return (out.origins * w["o"]).sum() + (out.dirs * w["d"]).sum() + (out.points * w["p"]).sum()


@pytest.mark.parametrize("backend", NATIVE)
@pytest.mark.parametrize("per_ray", [False, True])
@pytest.mark.parametrize("shape34", [False, True])
def test_pose_gradient_matches_twin(backend, per_ray, shape34):
    n = 2500
    pix, intr, c2w, depth = case(21, n, per_ray, torch.float32, backend)
    if shape34:
        c2w = c2w[..., :3, :].contiguous()
    gen = torch.Generator().manual_seed(0)
    w = {k: torch.randn(s, generator=gen).to(backend) for k, s in (("o", (n, 3)), ("d", (n, 3)), ("p", (n, 43, 3)))}
    grads = {}
    for be in ("torch", backend):
        pose = c2w.clone().requires_grad_(True)
        out = rs.rays_and_samples(pix, intr, pose, depth, ds(), backend=be)
        _loss(out, w).backward()
        grads[be] = pose.grad
        # pixel_rays alone
        pose2 = c2w.clone().requires_grad_(True)
        o, d = rs.pixel_rays(pix, intr, pose2, backend=be)
        ((o * w["o"]).sum() + (d * w["d"]).sum()).backward()
        grads[be + "_rays"] = pose2.grad
    scale = float(grads["torch"].abs().max())
    torch.testing.assert_close(grads[backend], grads["torch"], rtol=1e-4, atol=1e-5 * scale)
    torch.testing.assert_close(grads[backend + "_rays"], grads["torch_rays"], rtol=1e-4, atol=1e-5 * scale)
    if not shape34:
        assert bool((grads[backend][..., 3, :] == 0).all())  # the constant last row gets no gradient


@pytest.mark.parametrize("backend", NATIVE)
@pytest.mark.parametrize("per_ray", [False, True])
@pytest.mark.parametrize("used", ["points", "dirs", "origins"])
def test_pose_gradient_through_one_output(backend, per_ray, used):
    """Only one output in the loss: the others' gradients are absent (None) in the native backward."""
    pix, intr, c2w, depth = case(23, 3000, per_ray, torch.float64, backend)
    grads = []
    for be in ("torch", backend):
        pose = c2w.clone().requires_grad_(True)
        out = rs.rays_and_samples(pix, intr, pose, depth, ds(), backend=be)
        x = getattr(out, used)
        (x * torch.linspace(-1, 1, x.numel(), dtype=x.dtype, device=x.device).reshape(x.shape)).sum().backward()
        grads.append(pose.grad)
    torch.testing.assert_close(grads[1], grads[0], rtol=1e-9, atol=1e-9 * float(grads[0].abs().max()))
    assert float(grads[0].abs().max()) > 0


@pytest.mark.parametrize("backend", ["torch", pytest.param("cpu", marks=needs_native)])
@pytest.mark.parametrize("per_ray", [False, True])
def test_gradcheck_float64(backend, per_ray):
    pix, intr, c2w, depth = case(5, 12, per_ray, torch.float64)
    c2w = c2w[..., :3, :].contiguous().requires_grad_(True)

    def fn(pose):
        out = rs.rays_and_samples(pix, intr, pose, depth, ds(4, 3), backend=backend)
        return out.origins, out.dirs, out.points

    assert torch.autograd.gradcheck(fn, (c2w,), eps=1e-6, atol=1e-6)

    def fn_sp(o, d):
        t = rs.depth_guided_samples(depth, ds(4, 3), backend=backend)
        return rs.sample_points(o, d, t)

    o, d = rs.pixel_rays(pix, intr, c2w.detach(), backend=backend)
    assert torch.autograd.gradcheck(fn_sp, (o.requires_grad_(True), d.requires_grad_(True)), eps=1e-6, atol=1e-6)


# ---- bad input --------------------------------------------------------------------------------------------

K0 = (500.0, 500.0, 320.0, 240.0)


@pytest.mark.parametrize(
    "kwargs, exc, match",
    [
        (dict(pixels=torch.zeros(5, 3)), ValueError, r"pixels: expected shape \[N, 2\]"),
        (dict(pixels=torch.zeros(5, 2, dtype=torch.bool)), TypeError, "pixels: expected float"),
        (dict(pixels=torch.zeros(5)), TypeError, "pixels: flat indices"),
        (dict(pixels=torch.zeros(5, dtype=torch.long)), ValueError, "image_size: needed"),
        (dict(pixels=torch.tensor([0, 10**7]), image_size=(480, 640)), ValueError, r"pixels: flat indices must lie"),
        (dict(pixels=np.zeros((5, 2))), TypeError, "pixels: expected a torch.Tensor"),
        (dict(c2w=torch.eye(4, dtype=torch.int64)), TypeError, "c2w: expected float32 or float64"),
        (dict(c2w=torch.zeros(4, 3)), ValueError, r"c2w: expected shape"),
        (dict(c2w=torch.eye(4).repeat(3, 1, 1)), ValueError, "c2w: expected 1 pose or one per ray"),
        (dict(K=[[500.0, 1.0, 320.0], [0, 500, 240], [0, 0, 1]]), ValueError, "K: expected .*no skew"),
        (dict(K=(500.0, 500.0, 320.0)), ValueError, r"K: expected shape \[3, 3\] or \[4\]"),
        (dict(K=(0.0, 500.0, 320.0, 240.0)), ValueError, "K: focal lengths must be positive"),
        (dict(K=(float("nan"), 500.0, 320.0, 240.0)), ValueError, "K: intrinsics must be finite"),
        (dict(depth=torch.zeros(5, dtype=torch.int32)), TypeError, "depth: expected float32/float64"),
        (dict(depth=torch.zeros(6)), ValueError, r"depth: expected shape \[5\]"),
        (dict(depth=torch.zeros(5, 1)), ValueError, r"depth: expected shape \[5\]"),
        (dict(near=2.0, far=1.0), ValueError, "near, far: need 0 <= near < far"),
        (dict(far=float("nan")), ValueError, "far: expected a finite number"),
        (dict(surface_range=-0.1), ValueError, "surface_range: need >= 0"),
        (dict(n_uniform=0, n_surface=0), ValueError, "at least one sample"),
        (dict(n_surface=2.5), ValueError, "n_surface: expected a non-negative int"),
        (dict(backend="warp"), ValueError, "backend 'warp' is not available for raysample"),
    ],
)
def test_bad_input_is_named(kwargs, exc, match):
    args = dict(pixels=torch.zeros(5, 2), K=K0, c2w=torch.eye(4), depth=torch.ones(5))
    fields = {k: kwargs.pop(k) for k in list(kwargs) if k in rs.DepthSampling.__dataclass_fields__}
    args.update(kwargs)
    with pytest.raises(exc, match=match):
        sp = rs.DepthSampling(**fields)
        rs.rays_and_samples(args.pop("pixels"), args.pop("K"), args.pop("c2w"), args.pop("depth"), sp, **args)


def test_bad_sample_points_input_is_named():
    o, d, t = torch.zeros(4, 3), torch.zeros(4, 3), torch.zeros(4, 7)
    with pytest.raises(ValueError, match=r"dirs: expected shape \[4, 3\]"):
        rs.sample_points(o, torch.zeros(3, 3), t)
    with pytest.raises(ValueError, match=r"t: expected shape \[4, S\]"):
        rs.sample_points(o, d, torch.zeros(7))
    with pytest.raises(TypeError, match="t: expected a floating-point"):
        rs.sample_points(o, d, torch.zeros(4, 7, dtype=torch.long))


def test_cuda_backend_on_cpu_tensors_is_refused():
    if "cuda" in _backend.available("raysample"):
        with pytest.raises(ValueError, match="backend: 'cuda' needs CUDA tensors"):
            rs.pixel_rays(torch.zeros(3, 2), K0, torch.eye(4), backend="cuda")
    else:
        with pytest.raises(ValueError, match="backend 'cuda' is not available for raysample"):
            rs.pixel_rays(torch.zeros(3, 2), K0, torch.eye(4), backend="cuda")


@needs_native
def test_native_binding_names_bad_buffers():
    mod = _backend.native_module()
    with pytest.raises(ValueError, match=r"c2w: expected shape \[\*, 3, 4\]"):
        mod.raysample_pixel_rays_cpu(np.zeros((3, 2), np.float32), *K0, np.zeros((1, 4, 4), np.float32), 1)
    with pytest.raises(ValueError, match=r"seed: expected None or 0 <= seed < 2\*\*63, got -1"):
        mod.raysample_depth_samples_cpu(np.ones(3), -1, 3, 2, 0.0, 1.0, 0.1, 1)


def test_slc2_backend_torch_hides_native(tmp_path):
    """Under SLC2_BACKEND=torch the fallback gives what the native kernel gave in this process (when it is
    built) and, in any case, the documented rays: origin = translation, dir = R @ ((u - cx) / fx, (v - cy) / fy, 1)."""
    pix = torch.rand(50, 2, generator=torch.Generator().manual_seed(2)) * 100
    d = torch.rand(50, generator=torch.Generator().manual_seed(3)) * 3
    c2w = torch.eye(4)
    c2w[:3, :3] = torch.tensor(quat_to_rotmat(np.array([0.9, 0.1, -0.2, 0.3])), dtype=torch.float32)
    c2w[:3, 3] = torch.tensor([1.0, -2.0, 0.5])
    torch.save(dict(pix=pix, d=d, c2w=c2w), tmp_path / "in.pt")
    if _backend.has_native("raysample"):
        sp = rs.DepthSampling(near=0.1, far=3.0, perturb=True)
        torch.save(tuple(rs.rays_and_samples(pix, (90.0, 95.0, 50.0, 40.0), c2w, d, sp, seed=11, backend="cpu")),
                   tmp_path / "native.pt")
    code = (
        "import os, sys, torch; from slc2 import _backend; from slc2.ops import raysample as rs\n"
        "assert _backend.available('raysample') == ['torch'], _backend.available('raysample')\n"
        "assert _backend.default('raysample', 'cpu') == 'torch'\n"
        "try:\n    rs.pixel_rays(torch.zeros(2, 2), (1., 1., 0., 0.), torch.eye(4), backend='cpu')\n"
        "except ValueError as e:\n    assert 'SLC2_BACKEND=torch' in str(e), e\n"
        "else:\n    raise SystemExit('cpu backend not refused')\n"
        "d = sys.argv[1]; a = torch.load(os.path.join(d, 'in.pt'))\n"
        "sp = rs.DepthSampling(near=0.1, far=3.0, perturb=True)\n"
        "out = rs.rays_and_samples(a['pix'], (90., 95., 50., 40.), a['c2w'], a['d'], sp, seed=11)\n"
        "cam = torch.stack(((a['pix'][:, 0] - 50.) / 90., (a['pix'][:, 1] - 40.) / 95., torch.ones(50)), 1)\n"
        "assert torch.equal(out.origins, a['c2w'][:3, 3].expand(50, 3))\n"
        "torch.testing.assert_close(out.dirs, cam @ a['c2w'][:3, :3].T)\n"
        "torch.testing.assert_close(out.points, out.origins[:, None] + out.dirs[:, None] * out.t[..., None])\n"
        "nat = os.path.join(d, 'native.pt')\n"
        "if os.path.exists(nat):\n"
        "    assert all(torch.equal(x, y) for x, y in zip(out, torch.load(nat))), 'torch fallback != native'\n"
        "print('ok')\n"
    )
    env = dict(os.environ, SLC2_BACKEND="torch", PYTHONPATH=str(ROOT / "python"))
    res = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, env=env,
                         timeout=300)
    assert res.returncode == 0 and res.stdout.strip() == "ok", res.stderr


# ---- camera helpers agree with the rays -------------------------------------------------------------------


def test_backprojected_depth_lies_on_the_cast_rays():
    rng = np.random.default_rng(13)
    intr, poses = random_camera(rng, 1)
    K = camera.intrinsics_matrix(*intr)
    H, W = 48, 64
    depth = rng.uniform(0.3, 3.0, size=(H, W))
    depth[rng.random((H, W)) < 0.1] = 0.0
    pts_cam = camera.backproject_depth(depth, K)  # numpy [H, W, 3]
    assert pts_cam.shape == (H, W, 3)
    np.testing.assert_allclose(pts_cam[..., 2], depth)
    c2w = poses[0]
    # Rays through every pixel (by flat index), evaluated at t = depth, land on the back-projected points.
    idx = torch.arange(H * W)
    o, d = rs.pixel_rays(idx, K, c2w, image_size=(H, W), backend="torch")
    world_from_rays = (o + d * torch.tensor(depth).reshape(-1, 1)).reshape(H, W, 3).numpy()
    world_from_depth = camera.transform_points(pts_cam, c2w.numpy())
    np.testing.assert_allclose(world_from_rays, world_from_depth, atol=1e-10)
    # The torch path of the camera helpers gives the same points.
    pts_t = camera.backproject_depth(torch.tensor(depth), torch.tensor(K))
    np.testing.assert_allclose(pts_t.numpy(), pts_cam, atol=1e-12)
    # Camera-frame direction has z = 1 (t is z-depth): rotate back and check.
    d_cam = d @ c2w[:3, :3]
    torch.testing.assert_close(d_cam[:, 2], torch.ones(H * W, dtype=d.dtype))
    # Projection inverts back-projection for points in front of the camera, on pixel centres (u, v).
    uv, z = camera.project_points(pts_cam, K)
    ok = depth > 0
    np.testing.assert_allclose(uv[ok], camera.pixel_grid(H, W)[ok], atol=1e-9)
    np.testing.assert_allclose(z, depth)


def test_pixel_grid_and_flat_indices():
    g = camera.pixel_grid(3, 4)
    assert g.shape == (3, 4, 2) and tuple(g[2, 1]) == (1.0, 2.0)  # grid[v, u] == (u, v)
    gt = camera.pixel_grid(3, 4, like=torch.zeros(1, dtype=torch.float32))
    assert gt.dtype == torch.float32 and torch.equal(gt, torch.tensor(g, dtype=torch.float32))
    idx = torch.arange(12)
    uv = camera.flat_to_pixels(idx, 4)
    assert torch.equal(uv.float(), gt.reshape(-1, 2))
    assert torch.equal(camera.pixels_to_flat(uv, 4), idx)
    m = camera.valid_depth_mask(np.array([0.0, np.nan, 1.0, 6.0, -1.0]), far=5.0)
    assert m.tolist() == [False, False, True, False, False]
    with pytest.raises(ValueError, match="depth: expected shape"):
        camera.backproject_depth(np.zeros(5), np.eye(3))
    with pytest.raises(ValueError, match="depth: expected a floating-point"):
        camera.backproject_depth(np.zeros((2, 2), np.uint16), camera.intrinsics_matrix(1, 1, 0, 0))


# ---- CUDA against the CPU twin ------------------------------------------------------------------------------


@pytest.mark.cuda
@needs_native
@needs_cuda
def test_cuda_matches_cpu_twin_unperturbed():
    pix, intr, c2w, depth = case(31, 4000, True, torch.float32)
    ref = rs.rays_and_samples(pix, intr, c2w, depth, ds(), backend="torch")
    got = rs.rays_and_samples(pix.cuda(), intr, c2w.cuda(), depth.cuda(), ds(), backend="cuda")
    for name, a, b in zip(rs.RaySamples._fields, got, ref):
        assert_same(a, b, name)

@pytest.mark.cuda
@needs_native
@needs_cuda
def test_cuda_matches_cpu_twin_perturbed():
    """The CUDA kernel hashes the same jitter as the twin on the CPU, given the seed its generator yields."""
    from slc2.ops import _torch_ref as ref

    pix, intr, c2w, depth = case(33, 4000, False, torch.float32)
    g = torch.Generator(device="cuda")
    g.manual_seed(8)
    seed = int(torch.randint(0, 2**62, (1,), generator=g, device="cuda").item())
    g.manual_seed(8)
    got = rs.rays_and_samples(pix.cuda(), intr, c2w.cuda(), depth.cuda(), ds(perturb=True), generator=g, backend="cuda")
    exp = ref.raysample_rays_and_samples(pix, intr, c2w[None, :3], depth, seed, ds())
    for name, a, b in zip(rs.RaySamples._fields, got, exp):
        assert_same(a, b, name)
    # An explicit seed needs no generator (and no host sync).
    got = rs.rays_and_samples(pix.cuda(), intr, c2w.cuda(), depth.cuda(), ds(perturb=True), seed=seed, backend="cuda")
    for name, a, b in zip(rs.RaySamples._fields, got, exp):
        assert_same(a, b, name)

