"""Ray casting the synthetic world: depth, colour and semantics of one camera pose.

Depth and semantics come from one ray per pixel centre (Open3D ``RaycastingScene``, Embree on the CPU). The
camera-frame ray direction has z = 1, so the hit parameter is z-depth directly. Colour is the material
texture at the hit point (planar projection on the face's dominant axis) times Lambertian shading from the
room's ceiling light plus ambient: view-independent, so the photometric constancy that tracking assumes holds.
A slight Gaussian lens blur (``blur_sigma`` pixels) softens the aliasing of one ray per pixel; optional
supersampling (``ssaa``) averages colour over a grid of sub-pixel rays instead (``ssaa**2`` times the rays).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..._checks import check_of, ranged, within
from .scene import Scene


@dataclass
class SensorNoise:
    """Optional sensor effects (all off by default).

    Attributes:
        depth_sigma: scale of the axial depth noise ``sigma(z) = depth_sigma * (0.0012 + 0.0019 (z - 0.4)^2)``
            metres (the Kinect model of Nguyen et al., 3DIMPVT 2012; 1 = Kinect-like).
        holes: fraction of pixels dropped in small blobs (depth 0).
        grazing_deg: drop depth where the surface is seen more obliquely than this (0 = off).
        color_sigma: std of additive Gaussian colour noise, in 0..255 units.
        max_depth: farther hits read as 0 (no measurement); :func:`synthesize` needs it in ``(0, 10]`` m, the
            range of its 16-bit depth files.
    """

    depth_sigma: float = ranged(0.0, within("[0, 10]"))
    # above 0.5 most of the image is dropped (the blobs overlap: holes=2 drops about 78 %)
    holes: float = ranged(0.0, within("[0, 0.5]"))
    grazing_deg: float = ranged(0.0, within("[0, 90]"))
    color_sigma: float = ranged(0.0, within("[0, 64]"))
    # bounded by the depth file format instead (see SynthConfig.validate)
    max_depth: float = 10.0


def noise_problem(noise: SensorNoise) -> str | None:
    """``"holes must be in [0, 0.5], got 2"`` for the first field out of its declared range, else None."""
    for f in dataclasses.fields(noise):
        check, v = check_of(f), getattr(noise, f.name)
        if check is not None and not check.ok(v):
            return f"{f.name} must be {check.text}, got {v:g}"
    return None


PRESETS = {
    "none": SensorNoise(),
    "light": SensorNoise(depth_sigma=0.5, holes=0.005, grazing_deg=85.0, color_sigma=1.5),
    "kinect": SensorNoise(depth_sigma=1.0, holes=0.02, grazing_deg=80.0, color_sigma=3.0),
}


class Renderer:
    """Renders a :class:`Scene` with pinhole intrinsics ``K`` at ``width x height``."""

    def __init__(self, scene: Scene, K: np.ndarray, width: int, height: int, ssaa: int = 1,
                 blur_sigma: float = 0.5):
        import open3d as o3d

        self.scene = scene
        self.K = np.asarray(K, dtype=np.float64)
        self.w, self.h, self.ssaa = int(width), int(height), int(ssaa)
        self.blur_sigma = float(blur_sigma)
        self._o3d = o3d
        self._rc = o3d.t.geometry.RaycastingScene()
        self._rc.add_triangles(
            o3d.core.Tensor(scene.vertices.astype(np.float32)), o3d.core.Tensor(scene.triangles.astype(np.uint32))
        )
        v = scene.vertices[scene.triangles]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        self._normals = (n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)).astype(np.float32)
        axis = np.argmax(np.abs(self._normals), axis=1)
        self._ua = np.where(axis == 0, 1, 0)  # x-facing: (y, z); y-facing: (x, z); z-facing: (x, y)
        self._va = np.where(axis == 2, 1, 2)
        self._tex_size = scene.textures.shape[1]
        self._build_mipmaps(scene.textures)
        self._lights = scene.lights.astype(np.float32)
        self._dirs = self._pixel_dirs(1)
        self._dirs_ss = self._pixel_dirs(self.ssaa) if self.ssaa > 1 else None

    def _build_mipmaps(self, textures: np.ndarray) -> None:
        """Box-filtered texture pyramid, flattened: distant surfaces are sampled from a coarser level so fine
        texture detail does not alias into view-dependent noise (which would break photometric constancy)."""
        levels = [np.asarray(textures, dtype=np.float32)]
        while levels[-1].shape[1] > 8:
            t = levels[-1]
            levels.append(0.25 * (t[:, 0::2, 0::2] + t[:, 1::2, 0::2] + t[:, 0::2, 1::2] + t[:, 1::2, 1::2]))
        self._mip_size = np.array([t.shape[1] for t in levels], np.int64)
        self._mip_offset = np.cumsum([0] + [t.shape[0] * t.shape[1] * t.shape[2] for t in levels[:-1]])
        self._tex_flat = np.ascontiguousarray(np.concatenate([t.reshape(-1, 3) for t in levels]))
        # pixel footprint (m) per unit distance, for the level choice
        self._pix_angle = np.float32(1.0 / np.sqrt(self.K[0, 0] * self.K[1, 1]))

    def _pixel_dirs(self, ss: int) -> np.ndarray:
        """Camera-frame directions ``[H*ss, W*ss, 3]`` (z = 1) through sub-pixel centres."""
        off = (np.arange(ss) + 0.5) / ss - 0.5
        u = (np.arange(self.w)[:, None] + off[None, :]).reshape(-1)
        v = (np.arange(self.h)[:, None] + off[None, :]).reshape(-1)
        uu, vv = np.meshgrid(u, v)
        return np.stack(
            [(uu - self.K[0, 2]) / self.K[0, 0], (vv - self.K[1, 2]) / self.K[1, 1], np.ones_like(uu)], -1
        ).astype(np.float32)

    def _cast(self, c2w: np.ndarray, dirs: np.ndarray):
        d = (dirs @ c2w[:3, :3].T).astype(np.float32)
        rays = np.concatenate([np.broadcast_to(c2w[:3, 3].astype(np.float32), d.shape), d], axis=-1)
        out = self._rc.cast_rays(self._o3d.core.Tensor(rays))
        return out["t_hit"].numpy(), out["primitive_ids"].numpy().astype(np.int64), d

    def _shade(self, c2w, t, prim, d) -> np.ndarray:
        """Shaded colour ``float32 [..., 3]`` in 0..1 for hits ``t``/``prim`` along world rays ``d``."""
        hit = np.isfinite(t)
        col = np.zeros(t.shape + (3,), np.float32)
        if not hit.any():
            return col
        tid = prim[hit]
        p = (c2w[:3, 3].astype(np.float32) + d[hit] * t[hit, None]).astype(np.float32)
        n = self._normals[tid]
        flip = np.einsum("ij,ij->i", n, d[hit]) > 0
        n[flip] *= -1.0  # face the camera
        # planar texture projection on the triangle's dominant normal axis (precomputed per triangle)
        rows = np.arange(len(tid))
        uv = np.stack([p[rows, self._ua[tid]], p[rows, self._va[tid]]], -1) + self.scene.tri_offset[tid]
        # mip level from the pixel footprint on the surface (distance / focal / obliquity, softened)
        dh = d[hit]
        dist = t[hit] * np.sqrt(np.einsum("ij,ij->i", dh, dh))
        cos = np.abs(np.einsum("ij,ij->i", n, dh)) * t[hit] / np.maximum(dist, 1e-9)
        foot = dist * (self._pix_angle / self.ssaa) / np.sqrt(np.maximum(cos, 0.05))
        level = np.clip(np.rint(np.log2(np.maximum(foot * self._tex_size, 1e-9))), 0, len(self._mip_size) - 1)
        level = level.astype(np.int64)
        size = self._mip_size[level]
        sizef = size.astype(np.float32)[:, None]
        x = uv * sizef - 0.5
        x0 = np.floor(x)
        f = x - x0
        x0 = x0.astype(np.int64) % size[:, None]
        x1 = (x0 + 1) % size[:, None]
        base = self._mip_offset[level] + self.scene.tri_material[tid].astype(np.int64) * size * size
        tex = self._tex_flat
        fu, fv = f[:, :1], f[:, 1:]
        r0, r1 = base + x0[:, 1] * size, base + x1[:, 1] * size
        albedo = (tex[r0 + x0[:, 0]] * (1 - fu) + tex[r0 + x1[:, 0]] * fu) * (1 - fv)
        albedo += (tex[r1 + x0[:, 0]] * (1 - fu) + tex[r1 + x1[:, 0]] * fu) * fv
        lights = self._lights
        room = np.clip((p[:, 0] // np.float32(self.scene.layout.length)).astype(np.int64), 0, len(lights) - 1)
        to_l = lights[room] - p
        dist2 = np.einsum("ij,ij->i", to_l, to_l)
        lam = np.maximum(np.einsum("ij,ij->i", n, to_l), 0.0) / np.sqrt(dist2)
        light = 0.35 + 0.9 * lam / (1.0 + dist2 / 9.0)
        col[hit] = albedo * light[:, None]
        return col

    def render(self, c2w: np.ndarray, noise: SensorNoise | None = None, rng: np.random.Generator | None = None):
        """One view.

        Args:
            c2w: ``[4, 4]`` camera-to-world (OpenCV axes).
            noise: sensor effects (None: exact).
            rng: random source for the noise (required when noise is on).

        Returns:
            ``(rgb uint8 [H, W, 3], depth float32 [H, W] metres (0 = none), semantics int32 [H, W] (-1 = none))``.
        """
        c2w = np.asarray(c2w, dtype=np.float64)
        t, prim, d = self._cast(c2w, self._dirs)
        hit = np.isfinite(t)
        depth = np.where(hit, t, 0.0).astype(np.float32)
        sem = np.full(t.shape, -1, np.int32)
        sem[hit] = self.scene.tri_class[prim[hit]]
        if self._dirs_ss is not None:
            ts, ps, ds = self._cast(c2w, self._dirs_ss)
            col = self._shade(c2w, ts, ps, ds)
            s = self.ssaa
            col = col.reshape(self.h, s, self.w, s, 3).mean(axis=(1, 3))
        else:
            col = self._shade(c2w, t, prim, d)
        if self.blur_sigma > 0:  # lens blur: softens the aliasing of one ray per pixel, as real optics do
            import cv2

            col = cv2.GaussianBlur(col, (0, 0), self.blur_sigma, borderType=cv2.BORDER_REFLECT)
        rgb = col * 255.0
        if noise is not None:
            if rng is None:
                raise ValueError("render: noise needs an rng")
            depth = _apply_depth_noise(depth, t, prim, d, self._normals, noise, rng)
            if noise.color_sigma > 0:
                rgb = rgb + rng.normal(0.0, noise.color_sigma, rgb.shape)
        if noise is not None and noise.max_depth > 0:
            depth[depth > noise.max_depth] = 0.0
        rgb = np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
        return rgb, depth, sem


def _apply_depth_noise(depth, t, prim, d, normals, noise: SensorNoise, rng) -> np.ndarray:
    depth = depth.copy()
    valid = depth > 0
    if noise.grazing_deg > 0 and valid.any():
        n = normals[prim[valid]]
        dn = d[valid] / np.linalg.norm(d[valid], axis=1, keepdims=True)
        cosang = np.abs(np.sum(n * dn, axis=1))
        drop = cosang < np.cos(np.radians(noise.grazing_deg))
        idx = np.flatnonzero(valid)
        depth.reshape(-1)[idx[drop]] = 0.0
    if noise.depth_sigma > 0:
        z = depth
        sigma = noise.depth_sigma * (0.0012 + 0.0019 * (z - 0.4) ** 2)
        depth = np.where(z > 0, z + sigma * rng.standard_normal(z.shape), 0.0).astype(np.float32)
        depth[depth < 0] = 0.0
    if noise.holes > 0:
        h, w = depth.shape
        n_blobs = int(noise.holes * h * w / 12.0) + 1
        cy = rng.integers(0, h, n_blobs)
        cx = rng.integers(0, w, n_blobs)
        r = rng.integers(1, 3, n_blobs)
        yy, xx = np.mgrid[0:h, 0:w]
        mask = np.zeros((h, w), bool)
        for y, x, rr in zip(cy, cx, r):
            y0, y1, x0, x1 = max(0, y - rr), min(h, y + rr + 1), max(0, x - rr), min(w, x + rr + 1)
            mask[y0:y1, x0:x1] |= (yy[y0:y1, x0:x1] - y) ** 2 + (xx[y0:y1, x0:x1] - x) ** 2 <= rr * rr
        depth[mask] = 0.0
    return depth.astype(np.float32)
