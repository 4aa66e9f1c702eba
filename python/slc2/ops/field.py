"""The scene field fused into one native op: hash-grid codes -> OneBlob -> GeomNet -> ColorNet / SemNet.

:class:`slc2.model.field.SceneField` is the model and its torch path is this op's twin; here the same function
runs as one ``torch.library`` op, ``torch.ops.slc2.field`` (csrc/field/field.h), whose backward gives dL/du,
dL/dweights and dL/dtable in one pass over blocks of 32 points that keep their activations in cache::

    sdf [N], rgb [N, 3], logits [N, C] = field(u [N, 3], table [E, F], weights [W])

``u`` are normalised coordinates (``SceneField.normalise``; clamped for the lookup as the hash grid does);
``weights`` is :func:`pack_weights` of the field's three nets (every ``nn.Linear``'s ``weight [out, in]`` then
``bias``, GeomNet, ColorNet, SemNet in that order), concatenated with ``torch.cat`` so autograd hands each
parameter its share of the gradient.

What the forward keeps for the backward: the codes ``[N, L*F]``; on request (the op's ``keep_acts``) every
block's activations, read back instead of recomputed; on request (``want_jac``, with a frozen table) the codes'
Jacobian ``d code / du`` ``[N, L*F, 3]``, so that dL/du needs no second sweep of the table. :func:`fused_field`
asks for neither (:data:`KEEP_ACTIVATIONS`, :data:`TRACKING_JACOBIAN`: measured slower in the SLAM).

Numerics: the same function as the twin up to float summation order (the kernels' orders are fixed and do not
depend on the thread count; csrc/field/field.h), and ``exp`` to ~2 ulp. ReLU of a NaN gives 0 here (torch:
NaN); the SLAM's inputs are finite (it validates each frame).

Backend: ``slc2._backend.field_backend(device)`` (``SLC2_FIELD=torch|native`` for a whole process; a native
build without the field part falls back to the twin with one warning). CPU only: on CUDA the twin runs (the
hash grid's CUDA kernel inside it).
"""

from __future__ import annotations

import functools

import torch
from torch import nn
from torch.autograd.function import once_differentiable

from .. import _backend
from .hashgrid import HashGrid, _Levels

__all__ = ["field_arch", "fused_field", "pack_weights"]

# What the forward keeps beyond the codes (the op takes both as arguments; these are fused_field's choice). Both
# are off: in the SLAM each call allocates them afresh (1.4 kB of activations and 384 B of Jacobian a point), and
# the page faults of those buffers cost more than the recompute they save. 7-Scenes 0:120, cpu preset, two runs
# side by side (2026-12-22): both on 1.89 frames/s (twin 2.19), activations off 2.30, both off 2.33 (map 230 /
# track 177 ms a frame); in isolation (bench_field) keeping them was 5-20 % faster (benchmarks/history/kernels.md).
KEEP_ACTIVATIONS = False
TRACKING_JACOBIAN = False


def pack_weights(nets: list[nn.Module | None]) -> torch.Tensor:
    """``[W]`` every ``nn.Linear`` of ``nets`` (in order, ``None`` skipped): weight then bias, flattened."""
    parts = []
    for net in nets:
        if net is None:
            continue
        for m in net.modules():
            if isinstance(m, nn.Linear):
                parts += [m.weight.reshape(-1), m.bias.reshape(-1)]
    return torch.cat(parts)


def field_arch(lf: int, bins: int, feature: int, hidden: int, geo_layers: int, color_layers: int, sem_layers: int,
               n_classes: int) -> list[int]:
    """The eight sizes the kernel reads (``FieldConfig``'s, with ``lf = L*F`` the code width)."""
    return [int(v) for v in (lf, bins, feature, hidden, geo_layers, color_layers, sem_layers, n_classes)]


def _np(t: torch.Tensor | None):
    return None if t is None else t.detach().contiguous().numpy()


@functools.lru_cache(maxsize=32)
def _sizes(arch: tuple) -> tuple[int, int, int]:
    """``(weights, activation floats per block, points per block)`` of an architecture (the kernel's numbers)."""
    return tuple(_backend.native_module().field_sizes(list(arch)))


def _forward(u, table, weights, lv: _Levels, arch: list[int], semantics: bool, want_jac: bool = False,
             keep_acts: bool = False):
    """``(code [N, L*F], sdf [N], rgb [N, 3], logits [N, C] or [N, 0], jac [N, L*F, 3] or [0, L*F, 3], acts)`` from
    the native kernel; ``jac`` (d code / du) serves a backward to ``u`` without a table gradient (tracking);
    ``acts`` ``[blocks, floats]`` (or ``[0, floats]``) are the activations a backward reads instead of recomputing
    them (``keep_acts``: about the memory the twin's autograd keeps)."""
    n = u.shape[0]
    _, act_floats, block = _sizes(tuple(arch))
    acts = u.new_empty(((n + block - 1) // block if keep_acts else 0, act_floats))
    jac = u.new_empty((n if want_jac else 0, arch[0], 3))
    code = u.new_empty((n, arch[0]))
    sdf = u.new_empty((n,))
    rgb = u.new_empty((n, 3))
    logits = u.new_empty((n, arch[7] if semantics else 0))
    _backend.native_module().field_forward(
        _np(u), _np(table), *lv.arrays(), _np(weights), arch, code.numpy(), sdf.numpy(), rgb.numpy(),
        logits.numpy() if semantics else None, jac.numpy() if want_jac else None,
        acts.numpy() if keep_acts else None, _backend.num_threads(),
    )
    return code, sdf, rgb, logits, jac, acts


def _backward(u, table, weights, code, jac, acts, lv: _Levels, arch, grads, want_u: bool, want_w: bool,
              grad_table, touched):
    """``(dL/du [N, 3] or None, dL/dweights [W] or None)``; adds dL/dtable into ``grad_table`` (or None)."""
    gs, gr, gl = (None if g is None else g.detach().to(torch.float32).contiguous() for g in grads)
    if gl is not None and gl.shape[1] == 0:
        gl = None
    grad_u = u.new_empty(u.shape) if want_u else None
    grad_w = weights.new_empty(weights.shape) if want_w else None
    _backend.native_module().field_backward(
        _np(u), _np(table), *lv.arrays(), _np(weights), arch, _np(code), _np(jac) if jac.shape[0] else None,
        _np(acts) if acts.shape[0] else None, _np(gs), _np(gr), _np(gl), _np(grad_w),
        _np(grad_table), _np(touched), _np(grad_u), _backend.num_threads(),
    )
    return grad_u, grad_w


# ---- the torch.library op: functional (a dense table gradient), traceable by torch.compile ---------------


@torch.library.custom_op("slc2::field", mutates_args=())
def _field_op(
    u: torch.Tensor, table: torch.Tensor, weights: torch.Tensor, scale: list[float], resolution: list[int],
    offset: list[int], size: list[int], arch: list[int], semantics: bool, want_jac: bool, keep_acts: bool,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(sdf [N], rgb [N, 3], logits [N, C or 0], code [N, L*F], jac [N or 0, L*F, 3], acts [B or 0, A])``; code,
    jac and acts are kept for the backward."""
    lv = _Levels(tuple(scale), tuple(resolution), tuple(offset), tuple(size))
    code, sdf, rgb, logits, jac, acts = _forward(u, table, weights, lv, arch, semantics, want_jac, keep_acts)
    return sdf, rgb, logits, code, jac, acts


@_field_op.register_fake
def _(u, table, weights, scale, resolution, offset, size, arch, semantics, want_jac, keep_acts):
    n = u.shape[0]
    _, act_floats, block = _sizes(tuple(arch))
    return (u.new_empty((n,)), u.new_empty((n, 3)), u.new_empty((n, arch[7] if semantics else 0)),
            u.new_empty((n, arch[0])), u.new_empty((n if want_jac else 0, arch[0], 3)),
            u.new_empty(((n + block - 1) // block if keep_acts else 0, act_floats)))


@torch.library.custom_op("slc2::field_backward", mutates_args=())
def _field_backward_op(
    u: torch.Tensor, table: torch.Tensor, weights: torch.Tensor, code: torch.Tensor, jac: torch.Tensor,
    acts: torch.Tensor, grad_sdf: torch.Tensor,
    grad_rgb: torch.Tensor, grad_logits: torch.Tensor, scale: list[float], resolution: list[int], offset: list[int],
    size: list[int], arch: list[int], want_u: bool, want_table: bool, want_weights: bool,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(dL/du [N, 3], dL/dtable [E, F], dL/dweights [W])``; an unwanted one comes back empty."""
    lv = _Levels(tuple(scale), tuple(resolution), tuple(offset), tuple(size))
    grad_table = torch.zeros_like(table) if want_table else None
    gu, gw = _backward(u, table, weights, code, jac, acts, lv, arch, (grad_sdf, grad_rgb, grad_logits), want_u,
                       want_weights, grad_table, None)
    return (gu if want_u else u.new_empty((0, 3)), grad_table if want_table else table.new_empty((0, table.shape[1])),
            gw if want_weights else weights.new_empty((0,)))


@_field_backward_op.register_fake
def _(u, table, weights, code, jac, acts, grad_sdf, grad_rgb, grad_logits, scale, resolution, offset, size, arch,
      want_u, want_table, want_weights):
    return (u.new_empty(u.shape) if want_u else u.new_empty((0, 3)),
            table.new_empty(table.shape) if want_table else table.new_empty((0, table.shape[1])),
            weights.new_empty(weights.shape) if want_weights else weights.new_empty((0,)))


def _field_setup(ctx, inputs, output):
    u, table, weights, *layout, arch, _semantics, _want_jac, _keep_acts = inputs
    ctx.save_for_backward(u, table, weights, output[3], output[4], output[5])
    ctx.layout, ctx.arch = layout, arch


def _zeros_if_none(g, like):
    return torch.zeros_like(like) if g is None else g


def _field_grad(ctx, g_sdf, g_rgb, g_logits, _g_code, _g_jac, _g_acts):
    u, table, weights, code, jac, acts = ctx.saved_tensors
    want_u, want_t, want_w = ctx.needs_input_grad[:3]
    n = u.shape[0]
    g_sdf = _zeros_if_none(g_sdf, u.new_empty((n,)))
    g_rgb = _zeros_if_none(g_rgb, u.new_empty((n, 3)))
    g_logits = u.new_empty((n, 0)) if g_logits is None else g_logits
    gu, gt, gw = torch.ops.slc2.field_backward(u, table, weights, code, jac, acts, g_sdf, g_rgb, g_logits, *ctx.layout,
                                               ctx.arch, want_u, want_t, want_w)
    return (gu if want_u else None), (gt if want_t else None), (gw if want_w else None), *([None] * 8)


_field_op.register_autograd(_field_grad, setup_context=_field_setup)


class _FieldAccum(torch.autograd.Function):
    """The op whose backward adds dL/dtable straight into ``param.grad`` and marks the touched rows (the hash
    grid's :class:`~slc2.ops.hashgrid._HashEncodeAccum` rule, which :class:`~slc2.ops.table_adam.TableAdam`
    consumes), instead of returning a dense ``[E, F]`` gradient. Eager only."""

    @staticmethod
    def forward(ctx, u, weights, param, lv: _Levels, arch, semantics, touched):
        code, sdf, rgb, logits, jac, acts = _forward(u, param.detach(), weights, lv, arch, semantics,
                                                     keep_acts=KEEP_ACTIVATIONS)
        ctx.save_for_backward(u, weights, code, jac, acts)
        ctx.param, ctx.lv, ctx.arch, ctx.touched = param, lv, arch, touched
        if not semantics:
            ctx.mark_non_differentiable(logits)
        return sdf, rgb, logits

    @staticmethod
    @once_differentiable
    def backward(ctx, g_sdf, g_rgb, g_logits):
        u, weights, code, jac, acts = ctx.saved_tensors
        param = ctx.param
        grad = param.grad
        if grad is None:
            grad = param.grad = torch.zeros_like(param)
        gu, gw = _backward(u, param.detach(), weights, code, jac, acts, ctx.lv, ctx.arch, (g_sdf, g_rgb, g_logits),
                           ctx.needs_input_grad[0], ctx.needs_input_grad[1], grad, ctx.touched)
        return gu, gw, None, None, None, None, None


def fused_field(u: torch.Tensor, grid: HashGrid, weights: torch.Tensor, arch: list[int], semantics: bool,
                table_grad: bool = True) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """The field at normalised points with the native kernel (CPU, float32).

    Args:
        u: ``[N, 3]`` normalised coordinates (differentiable).
        grid: the hash grid (its table is read, and with ``table_grad`` differentiated: in place into
            ``grid.params.grad`` with the touched rows marked, as :class:`HashGrid` does in mapping).
        weights: ``[W]`` :func:`pack_weights` of the nets (differentiable).
        arch: :func:`field_arch`.
        semantics: compute SemNet's logits (the arch must have classes).

    Returns:
        ``(sdf [N], rgb [N, 3], logits [N, C] or None)``.
    """
    u = u.contiguous()
    weights = weights.contiguous()
    params = grid.params if table_grad else grid.params.detach()
    lv = _Levels.of(grid.layout)
    if grid.accumulate_grad and params.requires_grad and torch.is_grad_enabled() and \
            not torch.compiler.is_compiling():
        sdf, rgb, logits = _FieldAccum.apply(u, weights, params, lv, arch, semantics, grid.touched)
    else:
        # The table is constant here: a backward to u alone (tracking) reads the forward's Jacobian of the codes.
        grad = torch.is_grad_enabled() and (u.requires_grad or weights.requires_grad or params.requires_grad)
        want_jac = TRACKING_JACOBIAN and grad and u.requires_grad and not params.requires_grad
        grad = grad and KEEP_ACTIVATIONS
        sdf, rgb, logits, *_ = torch.ops.slc2.field(u, params, weights, *(list(a) for a in (
            lv.scale, lv.resolution, lv.offset, lv.size)), arch, semantics, want_jac, grad)
    return sdf, rgb, (logits if semantics else None)
