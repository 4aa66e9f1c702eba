"""Multi-resolution hash-grid encoding: the map's latent-code store.

Implements the encoding of Mueller et al., "Instant Neural Graphics Primitives with a Multiresolution Hash
Encoding" (SIGGRAPH 2022), with tiny-cuda-nn's index math so that a table trained here means the same thing
as one trained with tcnn's ``HashGrid`` (``interpolation: Linear``), and the layout Co-SLAM (Wang et al.,
CVPR 2023) and SLC2-SLAM (Ming et al., RA-L 2025) build on.

Convention (level ``l = 0 .. L-1``, all in float32 exactly as below)::

    scale_l = exp2(l * log2(per_level_scale)) * base_resolution - 1
    res_l   = ceil(scale_l) + 1                      # vertices per axis for dense indexing (tcnn's rule)
    size_l  = min(next_multiple(res_l^3, 8), 2^log2_hashmap_size)   # rows of level l
    hashed_l = res_l^3 > size_l
    pos     = scale_l * clamp(x, 0, 1) + 0.5         # multiply, then add (no fma)
    g       = floor(pos), t = pos - g                # cell corner and trilinear weights
    corner c in 0..7 takes vertex g_d + bit_d(c) along axis d (x = bit 0, y = bit 1, z = bit 2)
    dense:  row = (v_x + v_y * res_l + v_z * res_l^2) % size_l
    hashed: row = ((v_x * 1) ^ (v_y * 2654435761) ^ (v_z * 805459861)) mod 2^32 % size_l
    out[:, l*F + f] = sum_c w_c * params[offset_l + row_c, f],  w_c = prod_d (bit_d(c) ? t_d : 1 - t_d)

* ``per_level_scale`` is given directly, or derived from ``finest_resolution`` as Co-SLAM / torch-ngp do:
  ``exp2(log2(finest_resolution / base_resolution) / (L - 1))``; with neither, tcnn's default 2.0.
* Params are level-major: level ``l`` owns rows ``offset_l .. offset_l + size_l`` of the ``[E, F]`` table
  (``offset_0 = 0``, ``offset_{l+1} = offset_l + size_l``). :func:`level_layout` gives the offsets and
  sizes and :func:`level_params` a level's ``[size_l, F]`` codes, so other parts can read them.
* Like tcnn, ``res_l = ceil(scale_l) + 1`` counts one vertex fewer than ``pos`` can reach at ``x = 1`` when
  ``scale_l`` is an integer (``floor(scale_l + 0.5) + 1 = res_l``). We keep tcnn's numbers rather than
  "fixing" them: the extra vertex of a dense level wraps into the next row through ``% size_l``, as in
  tcnn, which stays in bounds and only shares a few boundary codes.
* Out-of-range policy: ``x`` is clamped to ``[0, 1]`` per coordinate before encoding, so a point outside
  the scene bounds reads the codes of the nearest boundary point, and its ``dL/dx`` is zero along every
  clamped axis (the gradient of the clamp; it passes at exactly 0 and 1). Every row index is reduced
  ``% size_l``, so no input can read or write outside the table. Non-finite ``x`` is rejected with a
  ``ValueError`` (``check_finite=False`` skips the check; the kernels then read NaN as 0, never out of
  bounds).

Backends (``slc2._backend``): ``cpu`` (OpenMP, levels outermost, backward partitioned by level without
atomics), ``cuda`` (one launch over points x levels, fp32 atomic backward) and ``torch`` (the pure-torch twin
in :mod:`slc2.ops._torch_ref`; the only one with double backward and float64 support).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.autograd.function import once_differentiable

from .. import _backend
from . import _torch_ref

__all__ = [
    "HashGrid",
    "HashGridConfig",
    "LevelLayout",
    "hash_encode",
    "level_layout",
    "level_params",
]

MAX_LEVELS = 32  # csrc/hashgrid/hashgrid.h kMaxLevels: layouts travel by value into the CUDA kernels


@dataclass(frozen=True)
class HashGridConfig:
    """Hash-grid hyper-parameters (tcnn's names; defaults are InstantNGP's / Co-SLAM's).

    Attributes:
        n_levels: number of resolution levels ``L`` (1 .. 32).
        features_per_level: features per level ``F`` (1, 2, 4 or 8).
        log2_hashmap_size: each hashed level has ``2**log2_hashmap_size`` rows (3 .. 30).
        base_resolution: vertices per axis of level 0 (tcnn counts vertices, hence the ``- 1`` in the scale).
        per_level_scale: growth factor between levels; exclusive with ``finest_resolution``.
        finest_resolution: resolution of the last level, from which ``per_level_scale`` is derived.
    """

    n_levels: int = 16
    features_per_level: int = 2
    log2_hashmap_size: int = 16
    base_resolution: int = 16
    per_level_scale: float | None = None
    finest_resolution: float | None = None

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> ValueError:
            return ValueError(f"HashGridConfig.{name}: {why} (got {getattr(self, name)!r})")

        if not isinstance(self.n_levels, int) or not 1 <= self.n_levels <= MAX_LEVELS:
            raise bad("n_levels", f"expected an int in [1, {MAX_LEVELS}]")
        if self.features_per_level not in (1, 2, 4, 8):
            raise bad("features_per_level", "expected 1, 2, 4 or 8")
        if not isinstance(self.log2_hashmap_size, int) or not 3 <= self.log2_hashmap_size <= 30:
            raise bad("log2_hashmap_size", "expected an int in [3, 30]")
        if not isinstance(self.base_resolution, int) or self.base_resolution < 1:
            raise bad("base_resolution", "expected an int >= 1")
        if self.per_level_scale is not None and self.finest_resolution is not None:
            raise bad("finest_resolution", "give per_level_scale or finest_resolution, not both")
        pls = self.per_level_scale
        if pls is not None and not (math.isfinite(pls) and pls >= 1.0):
            raise bad("per_level_scale", "expected a finite float >= 1")
        if self.finest_resolution is not None and not (
            math.isfinite(self.finest_resolution) and self.finest_resolution >= self.base_resolution
        ):
            raise bad("finest_resolution", f"expected a finite value >= base_resolution ({self.base_resolution})")
        top = self.base_resolution * self.level_scale_factor ** (self.n_levels - 1)
        if top >= 2**23:
            raise bad("n_levels", f"finest level scale {top:.3g} reaches 2^23, beyond float32 vertex addressing")

    @property
    def level_scale_factor(self) -> float:
        """The ``per_level_scale`` in use (derived from ``finest_resolution`` where that was given)."""
        if self.per_level_scale is not None:
            return float(self.per_level_scale)
        if self.finest_resolution is not None:
            if self.n_levels == 1:
                return 1.0
            return float(np.exp2(np.log2(self.finest_resolution / self.base_resolution) / (self.n_levels - 1)))
        return 2.0

    @property
    def n_output_dims(self) -> int:
        """Width ``L*F`` of the encoding."""
        return self.n_levels * self.features_per_level


@dataclass(frozen=True)
class LevelLayout:
    """Per-level numbers of a :class:`HashGridConfig` (arrays of length ``L``, read-only).

    Attributes:
        scale: ``[L]`` float32 ``scale_l``.
        resolution: ``[L]`` uint32 vertices per axis (``ceil(scale_l) + 1``).
        offset: ``[L]`` uint32 first row of each level in the ``[E, F]`` table.
        size: ``[L]`` uint32 rows of each level.
        hashed: ``[L]`` bool, whether the level uses the XOR hash (else dense indexing).
        n_entries: ``E``, total rows.
    """

    scale: np.ndarray
    resolution: np.ndarray
    offset: np.ndarray
    size: np.ndarray
    hashed: np.ndarray
    n_entries: int

    def rows(self, level: int) -> slice:
        """Rows of ``level`` in the parameter table."""
        if not 0 <= level < len(self.size):
            raise IndexError(f"level {level} out of range [0, {len(self.size)})")
        return slice(int(self.offset[level]), int(self.offset[level]) + int(self.size[level]))


@functools.lru_cache(maxsize=64)
def level_layout(cfg: HashGridConfig) -> LevelLayout:
    """Compute scales, dense resolutions, table offsets and sizes of every level (tcnn's host-side rules)."""
    log2_pls = np.float32(np.log2(np.float32(cfg.level_scale_factor)))
    levels = np.arange(cfg.n_levels, dtype=np.float32)
    scale = (np.exp2(levels * log2_pls) * np.float32(cfg.base_resolution) - np.float32(1.0)).astype(np.float32)
    resolution = (np.ceil(scale).astype(np.int64) + 1).astype(np.uint32)
    # res^3 overflows int64 past res = 2^21 (the config allows res up to 2^23). Any res above 2^11 has
    # res^3 > 2^33, beyond every table size (<= 2^30), so clamping there keeps size and hashed exact.
    cube = np.minimum(resolution.astype(np.int64), 2**11) ** 3
    size = np.minimum(((cube + 7) // 8) * 8, 2**cfg.log2_hashmap_size)
    offset = np.concatenate(([0], np.cumsum(size)[:-1]))
    n_entries = int(size.sum())
    if n_entries >= 2**32:
        raise ValueError(f"HashGridConfig: {n_entries} table rows exceed 2^32; lower n_levels or log2_hashmap_size")
    arrays = dict(
        scale=scale,
        resolution=resolution,
        offset=offset.astype(np.uint32),
        size=size.astype(np.uint32),
        hashed=cube > size,
    )
    for a in arrays.values():
        a.setflags(write=False)
    return LevelLayout(n_entries=n_entries, **arrays)


def level_params(params: torch.Tensor, cfg: HashGridConfig, level: int) -> torch.Tensor:
    """The ``[size_l, F]`` codes of one level (a view of ``params`` ``[E, F]``)."""
    return params[level_layout(cfg).rows(level)]


# ---- dispatch -------------------------------------------------------------------------------------------


def _check_inputs(x: torch.Tensor, params: torch.Tensor, cfg: HashGridConfig, impl: str, check_finite: bool):
    lay = level_layout(cfg)
    if not isinstance(x, torch.Tensor) or x.dim() != 2 or x.shape[1] != 3:
        got = list(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise ValueError(f"x: expected a tensor of shape [N, 3], got {got}")
    want_p = [lay.n_entries, cfg.features_per_level]
    if not isinstance(params, torch.Tensor) or list(params.shape) != want_p:
        got = list(params.shape) if isinstance(params, torch.Tensor) else type(params).__name__
        raise ValueError(f"params: expected a tensor of shape {want_p} for this HashGridConfig, got {got}")
    if x.device != params.device:
        raise ValueError(f"x and params must be on one device (x on {x.device}, params on {params.device})")
    if impl == "torch":
        if not x.is_floating_point() or x.dtype != params.dtype:
            raise ValueError(
                f"x, params: expected one floating dtype for backend 'torch', got {x.dtype} and {params.dtype}"
            )
    else:
        for name, t in (("x", x), ("params", params)):
            if t.dtype != torch.float32:
                shape = "[N, 3]" if name == "x" else str(want_p)
                raise ValueError(
                    f"{name}: backend {impl!r} expects float32 {shape}, got {t.dtype} "
                    "(backend 'torch' also takes float64)"
                )
        if impl == "cpu" and x.device.type != "cpu":
            raise ValueError(f"backend 'cpu' needs CPU tensors, x is on {x.device}")
        if impl == "cuda" and x.device.type != "cuda":
            raise ValueError(f"backend 'cuda' needs CUDA tensors, x is on {x.device}")
    if check_finite and x.numel() and not bool(torch.isfinite(x).all()):
        raise ValueError("x: contains NaN or inf; points must be finite (normalised to [0, 1])")


def _layout_args(lay: LevelLayout) -> tuple:
    return (lay.scale, lay.resolution, lay.offset, lay.size)


class _HashEncodeNative(torch.autograd.Function):
    """Native forward/backward (``cpu`` or ``cuda``); gradients for ``x`` and ``params``."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, params: torch.Tensor, cfg: HashGridConfig, impl: str) -> torch.Tensor:
        lay = level_layout(cfg)
        nat = _backend.native_module()
        out = x.new_empty((x.shape[0], cfg.n_output_dims))
        if impl == "cpu":
            nat.hashgrid_forward(x.detach().numpy(), params.detach().numpy(), *_layout_args(lay), out.numpy())
        else:
            with torch.cuda.device(x.device):
                nat.hashgrid_forward_cuda(
                    x.data_ptr(), x.shape[0], params.data_ptr(), lay.n_entries, cfg.features_per_level,
                    *_layout_args(lay), out.data_ptr(), torch.cuda.current_stream(x.device).cuda_stream,
                )
        ctx.save_for_backward(x, params)
        ctx.cfg, ctx.impl = cfg, impl
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: torch.Tensor):
        x, params = ctx.saved_tensors
        cfg, impl = ctx.cfg, ctx.impl
        lay = level_layout(cfg)
        nat = _backend.native_module()
        grad_out = grad_out.to(torch.float32).contiguous()
        want_x, want_p = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        # Tracking with a frozen map asks for dL/dx only; the table scatter is then skipped entirely.
        grad_params = torch.zeros_like(params) if want_p else None
        if impl == "cpu":
            grad_x = x.new_empty(x.shape) if want_x else None
            nat.hashgrid_backward(
                x.detach().numpy(), params.detach().numpy(), grad_out.numpy(), *_layout_args(lay),
                None if grad_params is None else grad_params.numpy(), None if grad_x is None else grad_x.numpy(),
            )
        else:
            grad_x = torch.zeros_like(x) if want_x else None
            with torch.cuda.device(x.device):
                nat.hashgrid_backward_cuda(
                    x.data_ptr(), x.shape[0], params.data_ptr(), lay.n_entries, cfg.features_per_level,
                    grad_out.data_ptr(), *_layout_args(lay), 0 if grad_params is None else grad_params.data_ptr(),
                    0 if grad_x is None else grad_x.data_ptr(), torch.cuda.current_stream(x.device).cuda_stream,
                )
        return grad_x, grad_params, None, None


def _torch_encode(x: torch.Tensor, params: torch.Tensor, cfg: HashGridConfig) -> torch.Tensor:
    lay = level_layout(cfg)
    return _torch_ref.hashgrid_forward(
        x, params, torch.from_numpy(lay.scale.copy()), lay.resolution.tolist(), lay.offset.tolist(),
        lay.size.tolist(), lay.hashed.tolist(),
    )


def hash_encode(
    x: torch.Tensor,
    params: torch.Tensor,
    cfg: HashGridConfig,
    backend: str | None = None,
    check_finite: bool = True,
) -> torch.Tensor:
    """Encode points with the multi-resolution hash grid; differentiable w.r.t. ``x`` and ``params``.

    Args:
        x: ``[N, 3]`` points normalised to ``[0, 1]`` by the scene bounds (clamped, see the module docstring).
        params: ``[E, F]`` level-major table, ``E = level_layout(cfg).n_entries``, ``F = cfg.features_per_level``.
        cfg: the grid configuration.
        backend: ``"cpu"``, ``"cuda"``, ``"torch"`` or None / ``"auto"`` for the default on ``x``'s device.
            The native backends take float32; ``"torch"`` also float64.
        check_finite: reject NaN/inf in ``x`` (costs one reduction, and a device sync on CUDA).

    Returns:
        ``[N, L*F]`` features in ``x``'s dtype; column ``l*F + f`` is feature ``f`` of level ``l``.
    """
    if not isinstance(cfg, HashGridConfig):
        raise TypeError(f"cfg: expected a HashGridConfig, got {type(cfg).__name__}")
    device = x.device.type if isinstance(x, torch.Tensor) else "cpu"
    impl = _backend.resolve("hashgrid", backend, device)
    _check_inputs(x, params, cfg, impl, check_finite)
    x = x.contiguous()
    params = params.contiguous()
    if impl == "torch":
        return _torch_encode(x, params, cfg)
    return _HashEncodeNative.apply(x, params, cfg, impl)


class HashGrid(nn.Module):
    """A trainable multi-resolution hash grid: ``[N, 3]`` points in ``[0, 1]`` -> ``[N, L*F]`` features.

    Args:
        cfg: the grid configuration (defaults: 16 levels x 2 features, 2^16 rows, base resolution 16).
        backend: fixed backend, or None to pick the default for the input's device at each call.
        init_scale: parameters start uniform in ``[-init_scale, init_scale]`` (tcnn's 1e-4).
        check_finite: see :func:`hash_encode`.
    """

    def __init__(
        self,
        cfg: HashGridConfig | None = None,
        backend: str | None = None,
        init_scale: float = 1e-4,
        check_finite: bool = True,
    ) -> None:
        super().__init__()
        self.cfg = cfg if cfg is not None else HashGridConfig()
        self.backend = backend
        self.check_finite = check_finite
        lay = level_layout(self.cfg)
        self.params = nn.Parameter(torch.empty(lay.n_entries, self.cfg.features_per_level))
        nn.init.uniform_(self.params, -init_scale, init_scale)

    @property
    def n_output_dims(self) -> int:
        return self.cfg.n_output_dims

    @property
    def layout(self) -> LevelLayout:
        return level_layout(self.cfg)

    def level_codes(self, level: int) -> torch.Tensor:
        """The ``[size_l, F]`` codes of one level (a view of the parameters)."""
        return level_params(self.params, self.cfg, level)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x`` ``[N, 3]`` in ``[0, 1]`` -> ``[N, L*F]``."""
        return hash_encode(x, self.params, self.cfg, backend=self.backend, check_finite=self.check_finite)

    def extra_repr(self) -> str:
        c = self.cfg
        return (
            f"n_levels={c.n_levels}, features_per_level={c.features_per_level}, "
            f"log2_hashmap_size={c.log2_hashmap_size}, base_resolution={c.base_resolution}, "
            f"per_level_scale={c.level_scale_factor:.4g}"
        )
