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
* Out-of-range policy (decided per op): **encoding clamps, reading masks, validation is the caller's**.
  ``x`` is clamped to ``[0, 1]`` per coordinate before encoding, so a point outside the scene bounds reads
  the codes of the nearest boundary point, and its ``dL/dx`` is zero along every clamped axis (the gradient
  of the clamp; it passes at exactly 0 and 1): sample points of a ray that leaves the bounds are legitimate
  and must not abort mapping. NaN reads as 0 (never out of bounds: every row index is reduced ``% size_l``,
  so no input can read or write outside the table). :meth:`HashGrid.read` (loop closure) returns an
  ``in_bounds`` mask beside the codes so the caller can drop clamped or non-finite points.
  ``check_finite=True`` rejects NaN/inf in ``x`` with a ``ValueError``; it is off by default because the
  check costs a reduction and, on CUDA, a host sync per call: the SLAM validates its inputs once per frame
  (finite poses and depth; :func:`slc2.ops.raysample.depth_guided_samples` masks bad depth itself).

Backends (``slc2._backend``): ``cpu`` (OpenMP, levels outermost, backward partitioned by level without
atomics), ``cuda`` (one launch over points x levels, fp32 atomic backward) and ``torch`` (the pure-torch twin
in :mod:`slc2.ops._torch_ref`; the only one with double backward and float64 support). The native path is
the ``torch.library`` op ``torch.ops.slc2.hash_encode`` (fake kernel + autograd formula: traceable by
``torch.compile``); CPU kernels take their thread count from :func:`slc2._backend.num_threads`. The CUDA
output keeps the point-major ``[N, L*F]`` layout (csrc/hashgrid/hashgrid.h says why).

Who checks what: :func:`hash_encode` / :class:`HashGrid` check shapes, dtypes and devices on every call
(host-side, no sync); finiteness only with ``check_finite=True``; ``make_layout`` (C++) re-validates the
level layout against the table (rows in bounds, levels disjoint, hashed sizes powers of two) on every
native call, so no input can make a kernel touch memory outside the table.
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
from . import _dispatch
from . import _torch_ref

__all__ = [
    "HashGrid",
    "HashGridConfig",
    "LevelLayout",
    "hash_encode",
    "in_bounds",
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


@_dispatch.constant_result
def _cfg_levels(cfg: HashGridConfig) -> tuple:
    """``(n_entries, scale, resolution, offset, size)`` of ``cfg`` as Python tuples: computed with numpy, so
    traced code takes it as a constant (:func:`level_layout` is cached)."""
    lay = level_layout(cfg)
    lv = _Levels.of(lay)
    return (lay.n_entries, lv.scale, lv.resolution, lv.offset, lv.size)


def _check_inputs(x: torch.Tensor, params: torch.Tensor, cfg: HashGridConfig, impl: str, check_finite: bool):
    n_entries = _cfg_levels(cfg)[0]
    if not isinstance(x, torch.Tensor) or x.dim() != 2 or x.shape[1] != 3:
        got = list(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise ValueError(f"x: expected a tensor of shape [N, 3], got {got}")
    want_p = [n_entries, cfg.features_per_level]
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


@dataclass(frozen=True)
class _Levels:
    """The per-level arrays the kernels take, for all levels of a layout or a subset (as Python lists, which
    is what a ``torch.library`` op can carry)."""

    scale: tuple
    resolution: tuple
    offset: tuple
    size: tuple

    @staticmethod
    def of(lay: LevelLayout, levels=None) -> "_Levels":
        idx = range(len(lay.scale)) if levels is None else levels
        return _Levels(
            tuple(float(lay.scale[i]) for i in idx),
            tuple(int(lay.resolution[i]) for i in idx),
            tuple(int(lay.offset[i]) for i in idx),
            tuple(int(lay.size[i]) for i in idx),
        )

    def arrays(self) -> tuple:
        return (
            np.asarray(self.scale, np.float32),
            np.asarray(self.resolution, np.uint32),
            np.asarray(self.offset, np.uint32),
            np.asarray(self.size, np.uint32),
        )

    def hashed(self) -> list[bool]:
        # tcnn's rule, as level_layout computes it (res^3 clamped against int64 overflow, see there)
        return [min(r, 2**11) ** 3 > s for r, s in zip(self.resolution, self.size)]


def _native_forward(x: torch.Tensor, params: torch.Tensor, lv: _Levels) -> torch.Tensor:
    """``[N, L'*F]`` codes of the levels in ``lv`` (native kernel on ``x``'s device)."""
    nat = _backend.native_module()
    x, params = x.detach(), params.detach()
    out = x.new_empty((x.shape[0], len(lv.scale) * params.shape[1]))
    if x.device.type == "cpu":
        nat.hashgrid_forward(x.numpy(), params.numpy(), *lv.arrays(), out.numpy(), _backend.num_threads())
    else:
        with torch.cuda.device(x.device):
            nat.hashgrid_forward_cuda(
                x.data_ptr(), x.shape[0], params.data_ptr(), params.shape[0], params.shape[1], *lv.arrays(),
                out.data_ptr(), torch.cuda.current_stream(x.device).cuda_stream,
            )
    return out


def _native_backward(x, params, grad_out, lv: _Levels, want_x: bool, grad_params, touched):
    """dL/dx ``[N, 3]`` (or None unless ``want_x``); adds dL/dparams into ``grad_params`` ``[E, F]`` and marks
    ``touched`` ``[E]`` uint8 (either may be None)."""
    nat = _backend.native_module()
    x, params = x.detach(), params.detach()
    grad_out = grad_out.detach().to(torch.float32).contiguous()
    if x.device.type == "cpu":
        grad_x = x.new_empty(x.shape) if want_x else None
        as_np = lambda t: None if t is None else t.numpy()  # noqa: E731
        nat.hashgrid_backward(
            x.numpy(), params.numpy(), grad_out.numpy(), *lv.arrays(), as_np(grad_params), as_np(grad_x),
            as_np(touched), _backend.num_threads(),
        )
        return grad_x
    grad_x = torch.zeros_like(x) if want_x else None
    ptr = lambda t: 0 if t is None else t.data_ptr()  # noqa: E731
    with torch.cuda.device(x.device):
        nat.hashgrid_backward_cuda(
            x.data_ptr(), x.shape[0], params.data_ptr(), params.shape[0], params.shape[1], grad_out.data_ptr(),
            *lv.arrays(), ptr(grad_params), ptr(grad_x), ptr(touched), torch.cuda.current_stream(x.device).cuda_stream,
        )
    return grad_x


# ---- torch.library ops: functional, traceable by torch.compile (the .so stays free of torch) --------------


@torch.library.custom_op("slc2::hash_encode", mutates_args=())
def _hash_encode_op(
    x: torch.Tensor, params: torch.Tensor, scale: list[float], resolution: list[int], offset: list[int],
    size: list[int],
) -> torch.Tensor:
    """Native forward ``[N, 3] x [E, F] -> [N, L*F]`` (cpu or cuda by the tensors' device)."""
    return _native_forward(x, params, _Levels(tuple(scale), tuple(resolution), tuple(offset), tuple(size)))


@_hash_encode_op.register_fake
def _(x, params, scale, resolution, offset, size):
    return x.new_empty((x.shape[0], len(scale) * params.shape[1]))


@torch.library.custom_op("slc2::hash_encode_backward", mutates_args=())
def _hash_encode_backward_op(
    x: torch.Tensor, params: torch.Tensor, grad_out: torch.Tensor, scale: list[float], resolution: list[int],
    offset: list[int], size: list[int], want_x: bool, want_params: bool,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(dL/dx [N, 3], dL/dparams [E, F])``; an unwanted one comes back empty (``[0, 3]`` / ``[0, F]``)."""
    lv = _Levels(tuple(scale), tuple(resolution), tuple(offset), tuple(size))
    grad_params = torch.zeros_like(params) if want_params else params.new_empty((0, params.shape[1]))
    grad_x = _native_backward(x, params, grad_out, lv, want_x, grad_params if want_params else None, None)
    return (grad_x if want_x else x.new_empty((0, 3))), grad_params


@_hash_encode_backward_op.register_fake
def _(x, params, grad_out, scale, resolution, offset, size, want_x, want_params):
    gx = x.new_empty(x.shape) if want_x else x.new_empty((0, 3))
    gp = params.new_empty(params.shape) if want_params else params.new_empty((0, params.shape[1]))
    return gx, gp


def _hash_encode_setup(ctx, inputs, output):
    x, params, *layout = inputs
    ctx.save_for_backward(x, params)
    ctx.layout = layout


def _hash_encode_grad(ctx, grad_out):
    x, params = ctx.saved_tensors
    want_x, want_p = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
    gx, gp = torch.ops.slc2.hash_encode_backward(x, params, grad_out, *ctx.layout, want_x, want_p)
    return (gx if want_x else None), (gp if want_p else None), None, None, None, None


_hash_encode_op.register_autograd(_hash_encode_grad, setup_context=_hash_encode_setup)


class _HashEncodeAccum(torch.autograd.Function):
    """Native encode whose backward adds dL/dparams straight into ``param.grad`` (allocated once, zeroed by
    the optimiser) and marks the touched rows, instead of returning a fresh dense ``[E, F]`` gradient for
    autograd to add. Eager only (the write into ``.grad`` is a side effect torch.compile cannot trace);
    :class:`HashGrid` falls back to the functional op while compiling."""

    @staticmethod
    def forward(ctx, x, param, lv: _Levels, touched):
        ctx.save_for_backward(x)
        ctx.param, ctx.lv, ctx.touched = param, lv, touched
        return _native_forward(x, param.detach(), lv)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        (x,) = ctx.saved_tensors
        param = ctx.param
        grad = param.grad
        if grad is None:
            grad = param.grad = torch.zeros_like(param)
        grad_x = _native_backward(x, param.detach(), grad_out, ctx.lv, ctx.needs_input_grad[0], grad, ctx.touched)
        return grad_x, None, None, None


def _torch_encode(x: torch.Tensor, params: torch.Tensor, lv: _Levels) -> torch.Tensor:
    return _torch_ref.hashgrid_forward(
        x, params, torch.tensor(lv.scale, dtype=torch.float32), list(lv.resolution), list(lv.offset),
        list(lv.size), lv.hashed(),
    )


def _resolve(x, params, cfg: HashGridConfig, backend: str | None, check_finite: bool) -> str:
    if not isinstance(cfg, HashGridConfig):
        raise TypeError(f"cfg: expected a HashGridConfig, got {type(cfg).__name__}")
    device = x.device.type if isinstance(x, torch.Tensor) else "cpu"
    impl = _dispatch.resolve("hashgrid", backend, device)
    _check_inputs(x, params, cfg, impl, check_finite)
    return impl


def hash_encode(
    x: torch.Tensor,
    params: torch.Tensor,
    cfg: HashGridConfig,
    backend: str | None = None,
    check_finite: bool = False,
) -> torch.Tensor:
    """Encode points with the multi-resolution hash grid; differentiable w.r.t. ``x`` and ``params``.

    The native path is the ``torch.library`` op ``torch.ops.slc2.hash_encode`` (with a fake kernel and an
    autograd formula), so ``torch.compile(fullgraph=True)`` traces through it. Gradients are functional:
    a ``params`` that requires grad gets a dense ``[E, F]`` gradient per backward (use :class:`HashGrid`,
    which accumulates in place, for mapping); a ``params`` that does not (tracking with a frozen map) costs
    no table gradient at all.

    Args:
        x: ``[N, 3]`` points normalised to ``[0, 1]`` by the scene bounds (clamped, see the module docstring).
        params: ``[E, F]`` level-major table, ``E = level_layout(cfg).n_entries``, ``F = cfg.features_per_level``.
        cfg: the grid configuration.
        backend: ``"cpu"``, ``"cuda"``, ``"torch"`` or None / ``"auto"`` for the default on ``x``'s device.
            The native backends take float32; ``"torch"`` also float64.
        check_finite: reject NaN/inf in ``x`` here (one reduction, and a host sync on CUDA). Off by default:
            the caller validates once per frame (see the module docstring's out-of-range policy).

    Returns:
        ``[N, L*F]`` features in ``x``'s dtype; column ``l*F + f`` is feature ``f`` of level ``l``.
    """
    return _encode(x, params, cfg, _resolve(x, params, cfg, backend, check_finite))


def _encode(x: torch.Tensor, params: torch.Tensor, cfg: HashGridConfig, impl: str) -> torch.Tensor:
    """:func:`hash_encode` after its checks (``impl`` resolved)."""
    x = x.contiguous()
    params = params.contiguous()
    _, *arrays = _cfg_levels(cfg)
    if impl == "torch":
        return _torch_encode(x, params, _Levels(*arrays))
    return torch.ops.slc2.hash_encode(x, params, *(list(a) for a in arrays))


def in_bounds(x: torch.Tensor) -> torch.Tensor:
    """``[N]`` bool: the point ``x`` ``[N, 3]`` is finite and inside ``[0, 1]^3`` (boundary included)."""
    return ((x >= 0) & (x <= 1)).all(dim=1)  # NaN fails both comparisons


def _check_levels(levels, n_levels: int) -> list[int] | None:
    if levels is None:
        return None
    try:
        out = [int(v) for v in levels]
    except (TypeError, ValueError):
        raise ValueError(f"levels: expected a sequence of level indices, got {levels!r}") from None
    if not out or len(set(out)) != len(out) or not all(0 <= v < n_levels for v in out):
        raise ValueError(f"levels: expected distinct indices in [0, {n_levels}), got {levels!r}")
    return out


class HashGrid(nn.Module):
    """A trainable multi-resolution hash grid: ``[N, 3]`` points in ``[0, 1]`` -> ``[N, L*F]`` features.

    Calls the SLAM makes:

    * mapping: ``grid(x)`` -- differentiable w.r.t. ``x`` and the table. With a native backend the table
      gradient is added in place into ``grid.params.grad`` (allocated once) and the rows written are marked
      in ``grid.touched`` ``[E]`` uint8, which :class:`slc2.ops.table_adam.TableAdam` consumes (it updates
      and re-zeroes only those rows). Because the gradient bypasses autograd's accumulation,
      ``torch.autograd.grad(..., grid.params)`` needs ``accumulate_grad=False``.
    * tracking: ``grid(x, table_grad=False)`` -- dL/dx only; the table is read as a constant and no table
      gradient is computed at all. (Running with ``grid.params.requires_grad_(False)`` does the same.)
    * loop closure: ``grid.read(x, levels)`` -- no-grad codes plus an in-bounds mask.

    Args:
        cfg: the grid configuration (defaults: 16 levels x 2 features, 2^16 rows, base resolution 16).
        backend: fixed backend, or None to pick the default for the input's device at each call.
        init_scale: parameters start uniform in ``[-init_scale, init_scale]`` (tcnn's 1e-4).
        check_finite: see :func:`hash_encode` (off: the SLAM validates once per frame).
        accumulate_grad: native backward adds into ``params.grad`` in place (see above); False returns a
            dense gradient through autograd like :func:`hash_encode`.
    """

    def __init__(
        self,
        cfg: HashGridConfig | None = None,
        backend: str | None = None,
        init_scale: float = 1e-4,
        check_finite: bool = False,
        accumulate_grad: bool = True,
    ) -> None:
        super().__init__()
        self.cfg = cfg if cfg is not None else HashGridConfig()
        self.backend = backend
        self.check_finite = check_finite
        self.accumulate_grad = accumulate_grad
        lay = level_layout(self.cfg)
        self.params = nn.Parameter(torch.empty(lay.n_entries, self.cfg.features_per_level))
        nn.init.uniform_(self.params, -init_scale, init_scale)
        # Rows the native backward wrote to since the last TableAdam step (not saved with the model).
        self.register_buffer("touched", torch.zeros(lay.n_entries, dtype=torch.uint8), persistent=False)

    @property
    def n_output_dims(self) -> int:
        return self.cfg.n_output_dims

    @property
    def layout(self) -> LevelLayout:
        return level_layout(self.cfg)

    def level_codes(self, level: int) -> torch.Tensor:
        """The ``[size_l, F]`` codes of one level (a view of the parameters)."""
        return level_params(self.params, self.cfg, level)

    def forward(self, x: torch.Tensor, table_grad: bool = True) -> torch.Tensor:
        """``x`` ``[N, 3]`` in ``[0, 1]`` -> ``[N, L*F]``; ``table_grad=False`` freezes the table (tracking)."""
        params = self.params if table_grad else self.params.detach()
        impl = _resolve(x, params, self.cfg, self.backend, self.check_finite)
        if (
            impl == "torch"
            or not self.accumulate_grad
            or not (params.requires_grad and torch.is_grad_enabled())
            or torch.compiler.is_compiling()
        ):
            return _encode(x, params, self.cfg, impl)
        return _HashEncodeAccum.apply(x.contiguous(), params, _Levels.of(self.layout), self.touched)

    @torch.no_grad()
    def read(self, x: torch.Tensor, levels=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Codes of arbitrary points without gradient (loop closure), optionally for a subset of levels.

        Args:
            x: ``[N, 3]`` points, normalised like :meth:`forward`'s; any values (clamped for the lookup).
            levels: level indices (distinct, in ``[0, L)``) in the column order wanted, or None for all.

        Returns:
            ``codes [N, len(levels) * F]`` (column ``k*F + f`` is feature ``f`` of ``levels[k]``) and
            ``in_bounds [N]`` bool: False where ``x`` had a coordinate outside ``[0, 1]`` or non-finite; those
            rows hold the clamped lookup (NaN read as 0) and should be dropped by the caller.
        """
        lv_idx = _check_levels(levels, self.cfg.n_levels)
        params = self.params.detach()
        impl = _resolve(x, params, self.cfg, self.backend, False)
        x = x.detach().contiguous()
        lv = _Levels.of(self.layout, lv_idx)
        codes = _torch_encode(x, params, lv) if impl == "torch" else _native_forward(x, params, lv)
        return codes, in_bounds(x)

    def extra_repr(self) -> str:
        c = self.cfg
        return (
            f"n_levels={c.n_levels}, features_per_level={c.features_per_level}, "
            f"log2_hashmap_size={c.log2_hashmap_size}, base_resolution={c.base_resolution}, "
            f"per_level_scale={c.level_scale_factor:.4g}"
        )
