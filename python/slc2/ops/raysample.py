"""Pixels to rays to depth-guided samples: the step every tracking and mapping iteration starts with.

Sampling follows Co-SLAM (Wang, Wang & Agapito, "Co-SLAM: Joint Coordinate and Sparse Parametric Encodings
for Neural Real-Time SLAM", CVPR 2023): per ray, ``n_uniform`` stratified samples on ``[near, far]`` plus
``n_surface`` samples on ``[d - surface_range, d + surface_range]`` around the measured depth ``d``, merged
and sorted.

Conventions (one for the whole package, :mod:`slc2.geometry`): c2w poses, OpenCV axes (x right, y down,
z forward), **pixel centres at integer coordinates** (the pixel in column ``u``, row ``v`` is cast through
``(u, v)``, no ``+ 0.5``; :func:`slc2.geometry.camera.backproject_depth` uses the same), camera-frame
direction ``((u - cx) / fx, (v - cy) / fy, 1)``: ``z = 1``, so ``t`` is z-depth and the point at
``t = depth[v, u]`` is the back-projected depth reading. World directions are ``R @ dir_cam``, not normalised.

Backends (``backend=`` None/"auto", "torch", "cpu", "cuda"; see :mod:`slc2._backend`): "cpu" and "cuda" run
the native kernels of ``csrc/raysample``, "torch" the pure-torch twin in :mod:`slc2.ops._torch_ref` (whose
gradients come from autograd). The native forward comes with an analytic backward to the pose (a native
kernel on the CPU, a few torch ops on CUDA), so tracking can differentiate through it; intrinsics, pixels
and depth get no gradient.
Unperturbed results of every backend agree bit for bit. With ``DepthSampling(perturb=True)`` the jitter is
a counter-based hash of one integer ``seed`` (:func:`slc2.ops._torch_ref.raysample_jitter`,
``csrc/raysample/raysample.h``), computed inside the kernels, so backends agree bit for bit given the seed.
Pass ``seed=`` explicitly (the SLAM owns a counter: no host sync); without it one seed is drawn from
``generator`` (``torch.randint(0, 2**62, (1,))``, which on CUDA reads a device value back: a sync per call).

Bad depth is masked, never rejected: 0, negative, NaN, +-inf or beyond ``far`` means "no surface" and the
ray gets uniform samples only (see :func:`depth_guided_samples`), so a depth map with holes needs no
cleaning and no per-call check (which would sync on CUDA).

The native fused op is registered as ``torch.ops.slc2.rays_and_samples`` (fake kernel and autograd formula
included) and the sampler as ``torch.ops.slc2.depth_samples``, so ``torch.compile(fullgraph=True)`` traces
through both.

Example::

    sampling = DepthSampling(n_uniform=32, n_surface=11, near=0.0, far=5.0, surface_range=0.1, perturb=True)
    rays = rays_and_samples(pix, K, c2w, depth_at_pix, sampling, seed=frame_id * 1000 + it)
    sdf, rgb = field(rays.points)            # [N, 43, 3]; gradients reach c2w through rays.points
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import torch

from .. import _backend
from .._checks import at_least, greater_than, ranged, satisfies
from . import _dispatch
from ..geometry.camera import intrinsics_params
from . import _torch_ref

__all__ = [
    "DepthSampling",
    "RaySamples",
    "pixel_rays",
    "depth_guided_samples",
    "sample_points",
    "rays_and_samples",
]

_FLOATS = (torch.float32, torch.float64)


@dataclass(frozen=True)
class DepthSampling:
    """Depth-guided sampling settings (defaults: Co-SLAM's Replica configuration, 32 + 11 samples).

    Attributes:
        n_uniform: stratified samples on ``[near, far]`` per ray.
        n_surface: samples on ``[d - surface_range, d + surface_range]`` per ray with valid depth.
        near, far: sampling interval along the ray, z-depth in metres (``0 <= near < far``).
        surface_range: half-width of the surface band, metres.
        perturb: jitter every sample inside its stratum (training) instead of the stratum centre.
    """

    n_uniform: int = ranged(32, at_least(0))
    n_surface: int = ranged(11, at_least(0))
    near: float = ranged(0.0, at_least(0))
    far: float = ranged(5.0, greater_than(0))
    surface_range: float = ranged(0.1, at_least(0))
    perturb: bool = ranged(False, satisfies(
        lambda v: v is False, "false (mapping jitters its samples with the run's seeds; tracking never)"))

    def __post_init__(self) -> None:
        _check_sampling(self.n_uniform, self.n_surface, self.near, self.far, self.surface_range)
        if not isinstance(self.perturb, bool):
            raise ValueError(f"DepthSampling.perturb: expected a bool, got {self.perturb!r}")

    @property
    def n_samples(self) -> int:
        """Samples per ray, ``n_uniform + n_surface``."""
        return self.n_uniform + self.n_surface


class RaySamples(NamedTuple):
    """Output of :func:`rays_and_samples`.

    Attributes:
        origins: ``[N, 3]`` ray origins (camera centres), world frame.
        dirs: ``[N, 3]`` world directions, camera-frame z = 1.
        t: ``[N, S]`` sorted z-depths of the samples, ``S = n_uniform + n_surface`` (no gradient).
        points: ``[N, S, 3]`` world sample points ``origins + dirs * t``.
    """

    origins: torch.Tensor
    dirs: torch.Tensor
    t: torch.Tensor
    points: torch.Tensor


# ---- argument checks -------------------------------------------------------------------------------------


def _check_sampling(n_uniform: Any, n_surface: Any, near: Any, far: Any, surface_range: Any) -> None:
    for name, v in (("n_uniform", n_uniform), ("n_surface", n_surface)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ValueError(f"{name}: expected a non-negative int, got {v!r}")
    if n_uniform + n_surface < 1:
        raise ValueError("n_uniform, n_surface: at least one sample per ray is needed (both are 0)")
    for name, v in (("near", near), ("far", far), ("surface_range", surface_range)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"{name}: expected a finite number, got {v!r}")
    if not 0.0 <= near < far:
        raise ValueError(f"near, far: need 0 <= near < far, got near={near}, far={far}")
    if surface_range < 0.0:
        raise ValueError(f"surface_range: need >= 0, got {surface_range}")


def _check_tensor(x: Any, name: str) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    return x


def _check_pose(c2w: Any) -> torch.Tensor:
    """``[4, 4] | [3, 4] | [N, 4, 4] | [N, 3, 4]`` float pose(s) -> ``[P, 3, 4]`` (a view keeping autograd)."""
    c2w = _check_tensor(c2w, "c2w")
    if c2w.dtype not in _FLOATS:
        raise TypeError(f"c2w: expected float32 or float64, got {c2w.dtype}")
    if c2w.ndim == 2:
        c2w = c2w[None]
    if c2w.ndim != 3 or c2w.shape[1:] not in ((4, 4), (3, 4)):
        raise ValueError(f"c2w: expected shape [4, 4], [3, 4], [N, 4, 4] or [N, 3, 4], got {list(c2w.shape)}")
    return c2w[:, :3, :]


def _check_pixels(pixels: Any, image_size: Any, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """``[N, 2]`` (u, v) coordinates, or ``[N]`` integer flat indices with ``image_size=(H, W)`` -> ``[N, 2]``."""
    pixels = _check_tensor(pixels, "pixels")
    if pixels.device != device:
        raise ValueError(f"pixels: on {pixels.device}, but c2w is on {device}")
    if pixels.dtype == torch.bool or pixels.is_complex():
        raise TypeError(f"pixels: expected float (u, v) or integer indices, got {pixels.dtype}")
    if pixels.ndim == 1:
        if pixels.is_floating_point():
            raise TypeError(f"pixels: flat indices [N] must be integers, got {pixels.dtype}")
        if image_size is None:
            raise ValueError("image_size: needed as (height, width) when pixels are flat indices [N]")
        try:
            h, w = (int(v) for v in image_size)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"image_size: expected (height, width), got {image_size!r}") from exc
        if h <= 0 or w <= 0:
            raise ValueError(f"image_size: expected positive (height, width), got {image_size!r}")
        if pixels.numel() and (int(pixels.min()) < 0 or int(pixels.max()) >= h * w):
            raise ValueError(
                f"pixels: flat indices must lie in [0, {h * w}) for image_size {h}x{w}, "
                f"got range [{int(pixels.min())}, {int(pixels.max())}]"
            )
        uv = torch.stack((pixels % w, torch.div(pixels, w, rounding_mode="floor")), dim=-1)
        return uv.to(dtype).contiguous()
    if pixels.ndim != 2 or pixels.shape[1] != 2:
        raise ValueError(f"pixels: expected shape [N, 2] (u, v) or [N] flat indices, got {list(pixels.shape)}")
    return pixels.detach().to(dtype).contiguous()


def _intrinsics(K: Any) -> tuple[float, float, float, float]:
    """``(fx, fy, cx, cy)``; a tuple of 4 numbers takes a short path that torch.compile can trace (the general
    parser, :func:`slc2.geometry.camera.intrinsics_params`, goes through numpy)."""
    if isinstance(K, tuple) and len(K) == 4 and all(type(v) in (float, int) for v in K):
        fx, fy, cx, cy = (float(v) for v in K)
        if all(math.isfinite(v) for v in K) and fx > 0.0 and fy > 0.0:
            return fx, fy, cx, cy
    return intrinsics_params(K)


def _check_rays(pixels: Any, K: Any, c2w: Any, image_size: Any):
    """The checked ``(pose [P, 3, 4], (fx, fy, cx, cy), pixels [N, 2])`` of a ray batch, ``P`` 1 or ``N``."""
    pose = _check_pose(c2w)
    intr = _intrinsics(K)
    pix = _check_pixels(pixels, image_size, pose.dtype, pose.device)
    if pose.shape[0] not in (1, pix.shape[0]):
        raise ValueError(f"c2w: expected 1 pose or one per ray ({pix.shape[0]}), got {pose.shape[0]}")
    return pose, intr, pix


def _check_depth(depth: Any, n: int | None, dtype: torch.dtype | None, device: torch.device | None) -> torch.Tensor:
    depth = _check_tensor(depth, "depth")
    if not depth.is_floating_point():
        raise TypeError(f"depth: expected float32/float64 z-depth in metres, got {depth.dtype} (convert sensor units first)")
    if depth.ndim != 1 or (n is not None and depth.shape[0] != n):
        want = f"[{n}] (one value per ray)" if n is not None else "[N]"
        raise ValueError(f"depth: expected shape {want}, got {list(depth.shape)}")
    if device is not None and depth.device != device:
        raise ValueError(f"depth: on {depth.device}, but c2w is on {device}")
    return depth.detach().to(dtype or (depth.dtype if depth.dtype in _FLOATS else torch.float32)).contiguous()


def _impl(backend: str | None, device: torch.device) -> str:
    impl = _dispatch.resolve("raysample", backend, device.type)
    if impl == "cuda" and device.type != "cuda":
        raise ValueError(f"backend: 'cuda' needs CUDA tensors, got tensors on {device}")
    if impl == "cpu" and device.type != "cpu":
        raise ValueError(f"backend: 'cpu' needs CPU tensors, got tensors on {device}")
    return impl


def _check_sampling_obj(sampling: Any) -> "DepthSampling":
    if not isinstance(sampling, DepthSampling):
        raise TypeError(f"sampling: expected a DepthSampling, got {type(sampling).__name__}")
    return sampling


def _seed_for(sampling: "DepthSampling", seed: Any, generator: torch.Generator | None, device: torch.device):
    """The jitter seed of a call: None without perturbation, the caller's ``seed``, or one drawn from
    ``generator`` (the only case that syncs on CUDA)."""
    if seed is not None:
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63:
            raise ValueError(f"seed: expected an int in [0, 2**63), got {seed!r}")
        if not sampling.perturb:
            raise ValueError("seed: given, but sampling.perturb is False (the seed only drives the jitter)")
        return seed
    if not sampling.perturb:
        return None
    # One draw per call instead of an [N, S] torch.rand: the kernels hash (seed, ray, slot) into the jitter.
    return int(torch.randint(0, 2**62, (1,), generator=generator, device=device).item())


def _cuda_stream(device: torch.device) -> int:
    return torch.cuda.current_stream(device).cuda_stream


def _native():
    return _backend.native_module()


# ---- native forward + analytic backward ---------------------------------------------------------------


def _pose_grad(impl, pixels, intr, n_poses, grad_o, grad_d, t=None, grad_p=None) -> torch.Tensor:
    """d loss / d c2w[:, :3, :4] from the gradients of origins, dirs (and points = o + d * t); any may be None.

    o = translation and d = R @ dir_cam, so dR = sum_n grad_d[n] dir_cam[n]^T and dt = sum_n grad_o[n] (per ray
    without the sums when there is one pose per ray).
    """
    if impl == "cpu":
        as_np = lambda g: None if g is None else g.detach().contiguous().numpy()  # noqa: E731
        grad = _native().raysample_pose_grad_cpu(
            pixels.numpy(), *intr, n_poses, as_np(t), as_np(grad_o), as_np(grad_d), as_np(grad_p),
            _backend.num_threads(),
        )
        return torch.from_numpy(grad)
    n = pixels.shape[0]
    zeros = lambda: torch.zeros((n, 3), dtype=pixels.dtype, device=pixels.device)  # noqa: E731
    grad_o = zeros() if grad_o is None else grad_o
    grad_d = zeros() if grad_d is None else grad_d
    if grad_p is not None:
        # points = o + d * t: fold the sample gradients into origin and direction, both sums in one batched
        # product [N, 2, S] @ [N, S, 3] (one pass over grad_p, no [N, S, 3] temporary).
        folded = torch.bmm(torch.stack((torch.ones_like(t), t), dim=1), grad_p)
        grad_o = grad_o + folded[:, 0]
        grad_d = grad_d + folded[:, 1]
    fx, fy, cx, cy = intr
    dcam = torch.stack(
        ((pixels[:, 0] - cx) / fx, (pixels[:, 1] - cy) / fy, torch.ones_like(pixels[:, 0])), dim=-1
    )
    if n_poses == 1:
        return torch.cat((grad_d.T @ dcam, grad_o.sum(0)[:, None]), dim=1)[None]
    return torch.cat((grad_d[:, :, None] * dcam[:, None, :], grad_o[:, :, None]), dim=2)


def _native_pixel_rays(impl: str, pixels: torch.Tensor, intr, c2w: torch.Tensor):
    n = pixels.shape[0]
    if impl == "cpu":
        o, d = _native().raysample_pixel_rays_cpu(pixels.numpy(), *intr, c2w.numpy(), _backend.num_threads())
        return torch.from_numpy(o), torch.from_numpy(d)
    o = torch.empty((n, 3), dtype=c2w.dtype, device=c2w.device)
    d = torch.empty_like(o)
    with torch.cuda.device(c2w.device):
        _native().raysample_pixel_rays_cuda(
            c2w.element_size(), n, pixels.data_ptr(), *intr, c2w.data_ptr(), c2w.shape[0],
            o.data_ptr(), d.data_ptr(), _cuda_stream(c2w.device),
        )
    return o, d


def _native_depth_samples(impl: str, depth: torch.Tensor, seed, nu: int, ns: int, near, far, rng):
    if impl == "cpu":
        t = _native().raysample_depth_samples_cpu(depth.numpy(), seed, nu, ns, near, far, rng, _backend.num_threads())
        return torch.from_numpy(t)
    t = torch.empty((depth.shape[0], nu + ns), dtype=depth.dtype, device=depth.device)
    with torch.cuda.device(depth.device):
        _native().raysample_depth_samples_cuda(
            depth.element_size(), depth.shape[0], depth.data_ptr(), seed, nu, ns, near, far, rng, t.data_ptr(), _cuda_stream(depth.device),
        )
    return t


def _native_fused(impl: str, pixels, intr, c2w, depth, seed, nu, ns, near, far, rng):
    n, s = pixels.shape[0], nu + ns
    if impl == "cpu":
        out = _native().raysample_rays_and_samples_cpu(
            pixels.numpy(), *intr, c2w.numpy(), depth.numpy(), seed, nu, ns, near, far, rng, _backend.num_threads(),
        )
        return tuple(torch.from_numpy(a) for a in out)
    kw = dict(dtype=c2w.dtype, device=c2w.device)
    o, d = torch.empty((n, 3), **kw), torch.empty((n, 3), **kw)
    t, p = torch.empty((n, s), **kw), torch.empty((n, s, 3), **kw)
    with torch.cuda.device(c2w.device):
        _native().raysample_rays_and_samples_cuda(
            c2w.element_size(), n, pixels.data_ptr(), *intr, c2w.data_ptr(), c2w.shape[0], depth.data_ptr(),
            seed, nu, ns, near, far, rng,
            o.data_ptr(), d.data_ptr(), t.data_ptr(), p.data_ptr(), _cuda_stream(c2w.device),
        )
    return o, d, t, p


class _PixelRaysFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, c2w, pixels, intr, impl):
        o, d = _native_pixel_rays(impl, pixels, intr, c2w.detach().contiguous())
        ctx.save_for_backward(pixels)
        ctx.intr, ctx.n_poses, ctx.impl = intr, c2w.shape[0], impl
        ctx.set_materialize_grads(False)
        return o, d

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_o, grad_d):
        (pixels,) = ctx.saved_tensors
        if grad_o is None and grad_d is None:
            return None, None, None, None
        return _pose_grad(ctx.impl, pixels, ctx.intr, ctx.n_poses, grad_o, grad_d), None, None, None


# ---- torch.library ops (functional; the .so stays free of torch) ------------------------------------------
# seed < 0 stands for "no perturbation" (an op's int argument cannot be None under every tracing mode).


def _impl_of(t: torch.Tensor) -> str:
    return "cuda" if t.device.type == "cuda" else "cpu"


@torch.library.custom_op("slc2::rays_and_samples", mutates_args=())
def _rays_and_samples_op(
    pixels: torch.Tensor, intr: list[float], c2w: torch.Tensor, depth: torch.Tensor, seed: int, n_uniform: int,
    n_surface: int, near: float, far: float, surface_range: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Native fused rays + samples: ``(origins [N, 3], dirs [N, 3], t [N, S], points [N, S, 3])``."""
    return _native_fused(
        _impl_of(c2w), pixels, tuple(intr), c2w.detach().contiguous(), depth, None if seed < 0 else seed,
        n_uniform, n_surface, near, far, surface_range,
    )


@_rays_and_samples_op.register_fake
def _(pixels, intr, c2w, depth, seed, n_uniform, n_surface, near, far, surface_range):
    n, s = pixels.shape[0], n_uniform + n_surface
    return c2w.new_empty((n, 3)), c2w.new_empty((n, 3)), c2w.new_empty((n, s)), c2w.new_empty((n, s, 3))


@torch.library.custom_op("slc2::rays_pose_grad", mutates_args=())
def _rays_pose_grad_op(
    pixels: torch.Tensor, intr: list[float], n_poses: int, t: torch.Tensor, grad_o: torch.Tensor,
    grad_d: torch.Tensor, grad_p: torch.Tensor,
) -> torch.Tensor:
    """d loss / d c2w ``[n_poses, 3, 4]`` from the gradients of origins, dirs ``[N, 3]`` and points ``[N, S, 3]``."""
    return _pose_grad(_impl_of(pixels), pixels, tuple(intr), n_poses, grad_o.contiguous(), grad_d.contiguous(),
                      t, grad_p.contiguous())


@_rays_pose_grad_op.register_fake
def _(pixels, intr, n_poses, t, grad_o, grad_d, grad_p):
    return pixels.new_empty((n_poses, 3, 4))


def _rays_setup(ctx, inputs, output):
    pixels, intr, c2w = inputs[0], inputs[1], inputs[2]
    ctx.mark_non_differentiable(output[2])
    ctx.save_for_backward(pixels, output[2])
    ctx.intr, ctx.n_poses = intr, c2w.shape[0]


def _rays_grad(ctx, grad_o, grad_d, grad_t, grad_p):
    pixels, t = ctx.saved_tensors
    grad = torch.ops.slc2.rays_pose_grad(pixels, ctx.intr, ctx.n_poses, t, grad_o, grad_d, grad_p)
    return None, None, grad, None, None, None, None, None, None, None


_rays_and_samples_op.register_autograd(_rays_grad, setup_context=_rays_setup)


@torch.library.custom_op("slc2::depth_samples", mutates_args=())
def _depth_samples_op(
    depth: torch.Tensor, seed: int, n_uniform: int, n_surface: int, near: float, far: float, surface_range: float
) -> torch.Tensor:
    """Native sorted depth-guided samples ``t [N, n_uniform + n_surface]`` (no gradient)."""
    return _native_depth_samples(
        _impl_of(depth), depth, None if seed < 0 else seed, n_uniform, n_surface, near, far, surface_range
    )


@_depth_samples_op.register_fake
def _(depth, seed, n_uniform, n_surface, near, far, surface_range):
    return depth.new_empty((depth.shape[0], n_uniform + n_surface))


# ---- public API ---------------------------------------------------------------------------------------------


def pixel_rays(
    pixels: torch.Tensor,
    K: Any,
    c2w: torch.Tensor,
    *,
    image_size: tuple[int, int] | None = None,
    backend: str | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """World-frame rays through pixels.

    Args:
        pixels: ``[N, 2]`` pixel coordinates ``(u, v)`` (column, row; float or int; centres at integers,
            sub-pixel values allowed), or ``[N]`` integer row-major flat indices ``v * W + u`` with
            ``image_size``. Not differentiated.
        K: intrinsics, ``[3, 3]`` matrix (no skew) or ``(fx, fy, cx, cy)``. Not differentiated.
        c2w: camera-to-world pose ``[4, 4]`` / ``[3, 4]`` shared by all rays, or one per ray
            ``[N, 4, 4]`` / ``[N, 3, 4]``; float32 or float64. Sets dtype and device of the outputs.
        image_size: ``(H, W)``, needed for flat indices (which must lie in ``[0, H * W)``).
        backend: None/"auto", "torch", "cpu" or "cuda".

    Returns:
        ``origins [N, 3]`` (the camera centre of each ray) and ``dirs [N, 3]`` = ``R @ ((u - cx) / fx,
        (v - cy) / fy, 1)``: camera-frame z = 1, so ``origins + t * dirs`` sits at z-depth ``t``.
        Both are differentiable w.r.t. ``c2w``.
    """
    pose, intr, pix = _check_rays(pixels, K, c2w, image_size)
    impl = _impl(backend, pose.device)
    if impl == "torch":
        return _torch_ref.raysample_pixel_rays(pix, intr, pose)
    return _PixelRaysFn.apply(pose, pix, intr, impl)


def depth_guided_samples(
    depth: torch.Tensor,
    sampling: DepthSampling = DepthSampling(),
    *,
    seed: int | None = None,
    generator: torch.Generator | None = None,
    backend: str | None = None,
) -> torch.Tensor:
    """Co-SLAM's depth-guided samples along each ray, sorted.

    Per ray, with ``U = n_uniform`` and ``M = n_surface``: ``U`` stratified samples on ``[near, far]``
    (sample ``k`` at ``near + (far - near) * (k + u_k) / U``) plus ``M`` stratified samples on
    ``[d - surface_range, d + surface_range]`` (sample ``j`` at ``d - r + 2r * (j + u_j) / M``), merged and
    sorted, every value clamped to ``[near, far]``. ``u`` is 0.5 (stratum centres, so an odd ``M`` puts a
    sample on ``d``) unless ``sampling.perturb``, then uniform in ``[0, 1)`` (24-bit steps), independent
    across samples and rays: given the call's ``seed`` (or one drawn
    ``torch.randint(0, 2**62, (1,), generator=generator)`` without it) the jitter of slot ``j`` of ray ``n`` (slots ``0..U-1`` the uniform samples ``k = j``, then the surface
    samples ``j = U + k``) is a counter-based hash of ``(seed, n, j)``, computed inside the kernels
    (definition: :func:`slc2.ops._torch_ref.raysample_jitter`). So the jitter of a ray depends on its
    position in the batch, not on the other rays, and every backend gives the same bits.
    Co-SLAM spaces the surface samples with ``linspace`` and never jitters them; here they are stratified
    like the uniform ones, which keeps the band centred on ``d`` and avoids a fixed sampling lattice.

    Invalid depth -- 0 or negative, NaN, +-inf, or beyond ``far`` -- has no surface: such a ray's ``M``
    surface slots are filled with ``M`` further stratified samples on ``[near, far]`` (the same formula with
    ``[d - r, d + r]`` replaced by ``[near, far]``), so every ray returns ``U + M`` sorted uniform-style
    samples and none is dropped. A valid ``d`` closer than ``near + r`` or farther than ``far - r`` has the
    clamped part of its band piled on ``near`` / ``far``.

    Who checks what: ``sampling`` is validated when the :class:`DepthSampling` is built; ``depth`` needs no
    check (bad values are masked as above); nothing here syncs with the device unless a perturbed call
    leaves ``seed`` out.

    Args:
        depth: ``[N]`` measured z-depth per ray, metres (float32/float64).
        sampling: counts ``U``/``M``, ``[near, far]``, band half-width ``r`` and whether to perturb.
        seed: jitter seed, an int in ``[0, 2**63)`` (only with ``sampling.perturb``); the same seed gives the
            same samples on every backend. The SLAM passes a counter (no host sync).
        generator: without ``seed``, a perturbed call draws it from this torch generator on ``depth``'s
            device (default: torch's global one), one ``randint`` per call; on CUDA that read-back syncs.
        backend: None/"auto", "torch", "cpu" or "cuda".

    Returns:
        ``t [N, n_uniform + n_surface]``, sorted along dim 1, within ``[near, far]``, dtype of ``depth``; no
        gradient.
    """
    sp = _check_sampling_obj(sampling)
    depth = _check_depth(depth, None, None, None)
    impl = _impl(backend, depth.device)
    seed = _seed_for(sp, seed, generator, depth.device)
    if impl == "torch":
        return _torch_ref.raysample_depth_samples(depth, seed, sp)
    return torch.ops.slc2.depth_samples(
        depth, -1 if seed is None else seed, sp.n_uniform, sp.n_surface, float(sp.near), float(sp.far),
        float(sp.surface_range),
    )


def sample_points(origins: torch.Tensor, dirs: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Points along rays: ``[N, S, 3] = origins[:, None] + dirs[:, None] * t[..., None]``.

    Args:
        origins: ``[N, 3]``. dirs: ``[N, 3]``. t: ``[N, S]``. Same dtype and device.

    Returns:
        ``[N, S, 3]``, differentiable w.r.t. all three (tracking back-propagates to the pose through
        ``origins`` and ``dirs``).
    """
    for name, x in (("origins", origins), ("dirs", dirs), ("t", t)):
        _check_tensor(x, name)
        if not x.is_floating_point():
            raise TypeError(f"{name}: expected a floating-point tensor, got {x.dtype}")
    if origins.ndim != 2 or origins.shape[1] != 3:
        raise ValueError(f"origins: expected shape [N, 3], got {list(origins.shape)}")
    n = origins.shape[0]
    if dirs.shape != origins.shape:
        raise ValueError(f"dirs: expected shape [{n}, 3] like origins, got {list(dirs.shape)}")
    if t.ndim != 2 or t.shape[0] != n:
        raise ValueError(f"t: expected shape [{n}, S], got {list(t.shape)}")
    return _torch_ref.raysample_sample_points(origins, dirs, t)


def rays_and_samples(
    pixels: torch.Tensor,
    K: Any,
    c2w: torch.Tensor,
    depth: torch.Tensor,
    sampling: DepthSampling = DepthSampling(),
    *,
    seed: int | None = None,
    generator: torch.Generator | None = None,
    image_size: tuple[int, int] | None = None,
    backend: str | None = None,
) -> RaySamples:
    """Fused :func:`pixel_rays` + :func:`depth_guided_samples` + :func:`sample_points` in one kernel pass.

    Equal (bit for bit, same ``seed``) to calling the three in turn; see them for the arguments (``sampling``,
    ``seed`` and ``generator`` as in :func:`depth_guided_samples`: ray ``n`` of the batch gets the same jitter
    as row ``n`` there).
    ``depth`` is ``[N]``, the measured depth of each ray's pixel (e.g. ``depth_map.view(-1)[flat_index]``).

    Returns:
        :class:`RaySamples` ``(origins [N, 3], dirs [N, 3], t [N, S], points [N, S, 3])``; ``origins``,
        ``dirs`` and ``points`` are differentiable w.r.t. ``c2w``.
    """
    sp = _check_sampling_obj(sampling)
    pose, intr, pix = _check_rays(pixels, K, c2w, image_size)
    n = pix.shape[0]
    depth = _check_depth(depth, n, pose.dtype, pose.device)
    impl = _impl(backend, pose.device)
    seed = _seed_for(sp, seed, generator, pose.device)
    if impl == "torch":
        return RaySamples(*_torch_ref.raysample_rays_and_samples(pix, intr, pose, depth, seed, sp))
    return RaySamples(
        *torch.ops.slc2.rays_and_samples(
            pix, [float(v) for v in intr], pose, depth, -1 if seed is None else seed, sp.n_uniform, sp.n_surface,
            float(sp.near), float(sp.far), float(sp.surface_range),
        )
    )
