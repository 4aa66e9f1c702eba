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

    Attributes (the figures each comes from are in README's "Sensor model"; ``benchmarks/bench_sensor.py`` checks
    them against 7-Scenes' Kinect frames):
        depth_sigma: scale of the axial depth noise ``sigma(z) = depth_sigma * (0.0012 + 0.0019 (z - 0.4)^2)``
            metres (the Kinect model of Nguyen et al., 3DIMPVT 2012; 1 = Kinect-like).
        holes: fraction of pixels dropped in small blobs (depth 0).
        grazing_deg: drop depth where the surface is seen more obliquely than this (0 = off).
        color_sigma: std of additive Gaussian colour noise, in 0..255 units.
        max_depth: farther hits read as 0 (no measurement); :func:`synthesize` needs it in ``(0, 10]`` m, the
            range of its 16-bit depth files.
        min_depth: nearer hits read as 0 (the projector pattern is out of focus: Kinect v1 and Structure
            Sensor start at 0.4-0.5 m; 0 = off).
        depth_step: disparity quantisation: depth comes in steps of ``depth_step * z^2`` metres (Kinect v1:
            2.85e-3, Khoshelham & Elberink, Sensors 2012: 7 cm at 5 m; 0 = off).
        edge_holes: probability that a pixel beside a depth jump (the far side, within 2 px: the projector's
            shadow and the matching window's dropout at occluding edges) reads 0.
        motion_blur: exposure time as a fraction of the frame interval: the colour image averages the views
            along the last ``motion_blur`` of the motion from the previous frame (0 = a still shutter).
        exposure: room-to-room exposure change: each room has a gain in ``1 +- exposure`` (uniform), eased in
            over 0.5 m either side of a doorway, as auto-exposure adapts to a room's light.
    """

    depth_sigma: float = ranged(0.0, within("[0, 10]"))
    # above 0.5 most of the image is dropped (the blobs overlap: holes=2 drops about 78 %)
    holes: float = ranged(0.0, within("[0, 0.5]"))
    grazing_deg: float = ranged(0.0, within("[0, 90]"))
    color_sigma: float = ranged(0.0, within("[0, 64]"))
    # bounded by the depth file format instead (see SynthConfig.validate)
    max_depth: float = 10.0
    depth_step: float = ranged(0.0, within("[0, 0.05]"))
    min_depth: float = ranged(0.0, within("[0, 2]"))
    edge_holes: float = ranged(0.0, within("[0, 1]"))
    motion_blur: float = ranged(0.0, within("[0, 1]"))
    exposure: float = ranged(0.0, within("[0, 0.5]"))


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
    # The benchmark scenarios' sensor: every effect on, each at the figure README's "Sensor model" gives.
    "realistic": SensorNoise(depth_sigma=0.6, holes=0.08, grazing_deg=78.0, color_sigma=1.0, max_depth=4.5,
                             min_depth=0.4, depth_step=2.85e-3, edge_holes=0.6, motion_blur=0.5, exposure=0.12),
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

    def render(self, c2w: np.ndarray, noise: SensorNoise | None = None, rng: np.random.Generator | None = None,
               prev_c2w: np.ndarray | None = None, gain: float = 1.0):
        """One view.

        Args:
            c2w: ``[4, 4]`` camera-to-world (OpenCV axes).
            noise: sensor effects (None: exact).
            rng: random source for the noise (required when noise is on).
            prev_c2w: the previous frame's pose, for ``noise.motion_blur`` (None: no blur).
            gain: exposure gain of this frame's colour (see ``noise.exposure``).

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
        if noise is not None and noise.motion_blur > 0 and prev_c2w is not None:
            col = self._motion_blur(col, depth, np.asarray(prev_c2w, np.float64), c2w, noise.motion_blur)
        if gain != 1.0:
            col = col * np.float32(gain)
        if self.blur_sigma > 0:  # lens blur: softens the aliasing of one ray per pixel, as real optics do
            import cv2

            col = cv2.GaussianBlur(col, (0, 0), self.blur_sigma, borderType=cv2.BORDER_REFLECT)
        rgb = col * 255.0
        if noise is not None:
            if rng is None:
                raise ValueError("render: noise needs an rng")
            depth = _apply_depth_noise(depth, t, prim, d, self._normals, noise, rng)
            if noise.depth_step > 0:
                depth = _quantise(depth, noise.depth_step)
            if noise.edge_holes > 0:
                depth = _drop_edges(depth, np.where(hit, t, 0.0), noise.edge_holes, rng)
            if noise.color_sigma > 0:
                rgb = rgb + rng.normal(0.0, noise.color_sigma, rgb.shape)
        if noise is not None and noise.max_depth > 0:
            depth[depth > noise.max_depth] = 0.0
        if noise is not None and noise.min_depth > 0:
            depth[depth < noise.min_depth] = 0.0
        rgb = np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
        return rgb, depth, sem


    def _motion_blur(self, col: np.ndarray, depth: np.ndarray, prev: np.ndarray, cur: np.ndarray,
                     fraction: float, samples: int = 4) -> np.ndarray:
        """``col [H, W, 3]`` averaged with the views at ``samples - 1`` poses earlier in the exposure (the last
        ``fraction`` of the way from ``prev`` to ``cur``; rotation along the geodesic, translation linear). Each earlier view is the current image warped by the current depth (``[H, W]``, 0 = none:
        3 m assumed), which is exact away from occlusion edges and costs a remap instead of a ray cast."""
        import cv2

        from ...geometry.se3 import invert_pose

        # geodesic: prev rotated by a fraction of the relative rotation's axis-angle (cv2.Rodrigues is
        # OpenCV's SO(3) exp/log; the torch-backed geometry.lie costs 13 ms a call here)
        rvec = cv2.Rodrigues(prev[:3, :3].T @ cur[:3, :3])[0]
        pts = self._dirs * np.where(depth > 0, depth, 3.0)[..., None]  # [H, W, 3] camera frame
        w2c = invert_pose(cur)
        acc = col.astype(np.float32).copy()
        for j in range(1, samples):
            a = 1.0 - fraction * j / (samples - 1)  # 1 = the current pose, 1 - fraction = the exposure's start
            pose = np.eye(4)
            pose[:3, :3] = prev[:3, :3] @ cv2.Rodrigues(a * rvec)[0]
            pose[:3, 3] = prev[:3, 3] + a * (cur[:3, 3] - prev[:3, 3])
            rel = w2c @ pose  # the earlier camera's frame -> the current camera's frame
            xc = pts @ rel[:3, :3].T.astype(np.float32) + rel[:3, 3].astype(np.float32)
            z = np.maximum(xc[..., 2], 1e-3)
            mx = (self.K[0, 0] * xc[..., 0] / z + self.K[0, 2]).astype(np.float32)
            my = (self.K[1, 1] * xc[..., 1] / z + self.K[1, 2]).astype(np.float32)
            acc += cv2.remap(col, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return acc / samples


def _quantise(depth: np.ndarray, step: float) -> np.ndarray:
    """Depth in disparity steps: ``1 / z`` rounded to multiples of ``step`` (so steps of ``step * z^2`` in z)."""
    out = depth.copy()
    ok = out > 0
    out[ok] = 1.0 / (np.maximum(np.rint(1.0 / (out[ok] * step)), 1.0) * step)
    return out.astype(np.float32)


def _drop_edges(depth: np.ndarray, exact: np.ndarray, p: float, rng) -> np.ndarray:
    """Drop, with probability ``p``, the pixels within 2 px on the far side of a depth jump > 10 % of z."""
    import cv2

    near = cv2.erode(np.where(exact > 0, exact, 1e3).astype(np.float32), np.ones((5, 5), np.uint8))
    far_side = (exact > 0) & (exact - near > 0.1 * exact)
    drop = far_side & (rng.random(depth.shape) < p)
    out = depth.copy()
    out[drop] = 0.0
    return out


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
