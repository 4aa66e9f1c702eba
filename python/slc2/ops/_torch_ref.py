"""Pure-torch twins of the native kernels: the reference every kernel is tested against, and the fallback
used where the native module is missing (or ``SLC2_BACKEND=torch``). One section per kernel family; each
twin's backward comes from autograd.
"""

from __future__ import annotations

import torch


# ---- hashgrid ------------------------------------------------------------------------------------------
# tiny-cuda-nn's coherent prime hash (Mueller et al. 2022); products are taken modulo 2^32 like uint32 math.
_HASH_PRIMES = (1, 2654435761, 805459861)
_U32 = 0xFFFFFFFF


def hashgrid_forward(
    x: torch.Tensor,
    params: torch.Tensor,
    scale: torch.Tensor,
    resolution: list[int],
    offset: list[int],
    size: list[int],
    hashed: list[bool],
) -> torch.Tensor:
    """Multi-resolution hash encoding, written with torch ops (see ``slc2.ops.hashgrid`` for the convention).

    Args:
        x: ``[N, 3]`` points in ``[0, 1]`` (clamped; NaN reads as 0 like the native kernels).
        params: ``[E, F]`` level-major table, same dtype as ``x``.
        scale: ``[L]`` per-level scales (float32 values, cast to ``x``'s dtype).
        resolution, offset, size, hashed: per-level layout (``slc2.ops.hashgrid.level_layout``).

    Returns:
        ``[N, L*F]`` features, column ``l*F + f``.
    """
    n_feat = params.shape[1]
    xc = torch.nan_to_num(x.clamp(0.0, 1.0), nan=0.0)
    scale = scale.to(device=x.device, dtype=x.dtype)
    bit = torch.tensor([0, 1], device=x.device, dtype=torch.long)
    outs = []
    for lvl in range(scale.shape[0]):
        # Multiply then add, as the kernels do, so both pick the same cell.
        pos = xc * scale[lvl] + 0.5
        fl = torch.floor(pos)
        t = pos - fl
        g = fl.long()
        # Per-axis corner terms [N, 2] (vertex v and v + 1), combined by broadcasting into [N, 2(z), 2(y), 2(x)]
        # so that the flattened corner index is c = x_bit + 2 y_bit + 4 z_bit, as in the kernels.
        gx, gy, gz = (g[:, d : d + 1] + bit for d in range(3))
        if hashed[lvl]:
            hx = gx * _HASH_PRIMES[0]
            hy = (gy * _HASH_PRIMES[1]) & _U32
            hz = (gz * _HASH_PRIMES[2]) & _U32
            idx = hx[:, None, None, :] ^ hy[:, None, :, None] ^ hz[:, :, None, None]
        else:
            res = resolution[lvl]
            idx = gx[:, None, None, :] + gy[:, None, :, None] * res + gz[:, :, None, None] * (res * res)
        rows = (idx.reshape(-1, 8) % size[lvl]) + offset[lvl]
        vals = params[rows]  # [N, 8, F]
        w1 = torch.stack((1.0 - t, t), dim=-1)  # [N, 3, 2]
        wx, wy, wz = w1[:, 0], w1[:, 1], w1[:, 2]
        w = (wx[:, None, None, :] * wy[:, None, :, None]) * wz[:, :, None, None]
        outs.append((w.reshape(-1, 8, 1) * vals).sum(dim=1))
    if not outs:
        return x.new_zeros((x.shape[0], 0))
    return torch.stack(outs, dim=1).reshape(x.shape[0], len(outs) * n_feat)


# ---- raysample -----------------------------------------------------------------------------------------
# Ray generation and Co-SLAM depth-guided sampling (Wang et al., "Co-SLAM", CVPR 2023), op for op as in
# csrc/raysample/raysample.h so that unperturbed results match the native kernels bit for bit. Scalars enter
# as 0-dim tensors of the working dtype: torch divides by a Python-number divisor on CUDA through its
# reciprocal, which would round differently from the kernels' true division.


def _raysample_scalars(ref: torch.Tensor, *values: float) -> list[torch.Tensor]:
    return list(torch.tensor(values, dtype=ref.dtype, device=ref.device).unbind(0))


# The jitter RNG of csrc/raysample/raysample.h (see there): 32-bit integer hashing, evaluated here on int64
# tensors (or Python ints) holding values in [0, 2^32). Both multipliers are below 2^31, so every product
# stays below 2^63 and int64 never overflows; right shifts of non-negative values are logical.
_RS_M32 = 0xFFFFFFFF


def _raysample_hash32(x):
    """The kernels' ``hash32`` on a Python int or an int64 tensor of values in ``[0, 2^32)``."""
    x = x ^ (x >> 16)
    x = (x * 0x21F0AAAD) & _RS_M32
    x = x ^ (x >> 15)
    x = (x * 0x735A2D97) & _RS_M32
    return x ^ (x >> 15)


def _raysample_hash32_(x: torch.Tensor, tmp: torch.Tensor) -> torch.Tensor:
    """``_raysample_hash32`` in place on an int64 tensor, ``tmp`` (same shape) as scratch: the [N, S] pass
    allocates nothing, which halves its time on the CPU."""
    torch.bitwise_right_shift(x, 16, out=tmp)
    x.bitwise_xor_(tmp).mul_(0x21F0AAAD).bitwise_and_(_RS_M32)
    torch.bitwise_right_shift(x, 15, out=tmp)
    x.bitwise_xor_(tmp).mul_(0x735A2D97).bitwise_and_(_RS_M32)
    torch.bitwise_right_shift(x, 15, out=tmp)
    return x.bitwise_xor_(tmp)


def raysample_jitter(n: int, s: int, seed: int, dtype: torch.dtype, device: torch.device | str) -> torch.Tensor:
    """The jitter ``[n, s]`` in ``[0, 1)`` that the kernels derive from ``seed`` (``0 <= seed < 2^63``).

    Entry ``[r, j]`` (slot ``j``, uniform slots first) is ``(hash32(k_r ^ (j * 0x9E3779B9 mod 2^32)) >> 8)
    * 2^-24`` with ray key ``k_r = hash32(hash32(lo32(r) ^ key0) ^ hi32(r) ^ key1)`` and ``key0 =
    hash32(lo32(seed) ^ 0x6A09E667)``, ``key1 = hash32(hi32(seed) ^ 0xBB67AE85 ^ key0)``: 24-bit values, exact in float32.
    """
    if not 0 <= seed < 2**63:
        raise ValueError(f"seed: expected 0 <= seed < 2**63, got {seed}")
    key0 = _raysample_hash32((seed & _RS_M32) ^ 0x6A09E667)
    key1 = _raysample_hash32((seed >> 32) ^ 0xBB67AE85 ^ key0)
    r = torch.arange(n, dtype=torch.int64, device=device)
    ray = _raysample_hash32(_raysample_hash32((r & _RS_M32) ^ key0) ^ (r >> 32) ^ key1)
    slot = torch.tensor([(j * 0x9E3779B9) & _RS_M32 for j in range(s)], dtype=torch.int64, device=device)
    h = ray[:, None] ^ slot[None, :]
    tmp = torch.empty_like(h)
    _raysample_hash32_(h, tmp)
    return torch.bitwise_right_shift(h, 8, out=tmp).to(dtype).mul_(2.0**-24)


def raysample_pixel_rays(
    pixels: torch.Tensor, intrinsics: tuple[float, float, float, float], c2w: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """World rays of pixels (see ``slc2.ops.raysample.pixel_rays`` for the convention).

    Args:
        pixels: ``[N, 2]`` pixel coordinates ``(u, v)``, centres at integers, dtype of ``c2w``.
        intrinsics: ``(fx, fy, cx, cy)``.
        c2w: ``[1, 3, 4]`` (one pose) or ``[N, 3, 4]`` (per ray) camera-to-world blocks.

    Returns:
        ``origins [N, 3]``, ``dirs [N, 3]`` (camera-frame z = 1, not normalised).
    """
    fx, fy, cx, cy = _raysample_scalars(c2w, *intrinsics)
    x = ((pixels[:, 0] - cx) / fx)[:, None]
    y = ((pixels[:, 1] - cy) / fy)[:, None]
    R, t = c2w[:, :, :3], c2w[:, :, 3]
    dirs = R[:, :, 0] * x + R[:, :, 1] * y + R[:, :, 2]
    origins = t.expand(pixels.shape[0], 3).contiguous()
    return origins, dirs


def raysample_depth_samples(
    depth: torch.Tensor, seed: int | None, sampling, jitter: torch.Tensor | None = None
) -> torch.Tensor:
    """Sorted depth-guided samples ``t [N, n_uniform + n_surface]`` of per-ray depth ``[N]``.

    ``sampling``: a ``slc2.ops.raysample.DepthSampling`` (its ``perturb`` is not read: ``seed`` decides).
    ``seed``: the jitter seed (:func:`raysample_jitter`), or None for bin centres; see
    ``slc2.ops.raysample.depth_guided_samples`` for the sampling rule. ``jitter`` ``[N, S]`` in ``[0, 1)``
    overrides both (the benchmarks pass ``torch.rand`` draws, as a user of plain torch would).
    """
    n_uniform, n_surface = sampling.n_uniform, sampling.n_surface
    near, far, surface_range = sampling.near, sampling.far, sampling.surface_range
    n = depth.shape[0]
    near_t, far_t, range_t, one, nu_t, ns_t = _raysample_scalars(
        depth, near, far, surface_range, 1.0, max(n_uniform, 1), max(n_surface, 1)
    )
    if jitter is None and seed is None:
        jitter = torch.full((n, n_uniform + n_surface), 0.5, dtype=depth.dtype, device=depth.device)
    elif jitter is None:
        jitter = raysample_jitter(n, n_uniform + n_surface, seed, depth.dtype, depth.device)
    valid = torch.isfinite(depth) & (depth > 0) & (depth <= far_t)
    span_u = far_t - near_t
    lo_d = depth - range_t
    lo_s = torch.where(valid, lo_d, near_t)[:, None]
    span_s = torch.where(valid, (depth + range_t) - lo_d, span_u)[:, None]
    k_u = torch.arange(n_uniform, dtype=depth.dtype, device=depth.device)
    k_s = torch.arange(n_surface, dtype=depth.dtype, device=depth.device)
    t_u = near_t + span_u * ((k_u + jitter[:, :n_uniform]) * (one / nu_t))
    t_s = lo_s + span_s * ((k_s + jitter[:, n_uniform:]) * (one / ns_t))
    t = torch.cat((t_u, t_s), dim=1).clamp(near_t, far_t)
    return torch.sort(t, dim=1).values


def raysample_sample_points(origins: torch.Tensor, dirs: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Points ``[N, S, 3] = origins[:, None] + dirs[:, None] * t[..., None]``."""
    return origins[:, None, :] + dirs[:, None, :] * t[..., None]


def raysample_rays_and_samples(
    pixels: torch.Tensor,
    intrinsics: tuple[float, float, float, float],
    c2w: torch.Tensor,
    depth: torch.Tensor,
    seed: int | None,
    sampling,
    jitter: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The fused step: ``origins [N, 3]``, ``dirs [N, 3]``, ``t [N, S]``, ``points [N, S, 3]`` (arguments as
    :func:`raysample_depth_samples`)."""
    origins, dirs = raysample_pixel_rays(pixels, intrinsics, c2w)
    t = raysample_depth_samples(depth, seed, sampling, jitter)
    return origins, dirs, t, raysample_sample_points(origins, dirs, t)
