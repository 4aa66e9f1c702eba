"""Procedural, seamlessly tiling colour textures with real photometric detail.

Every texture is a ``float32 [T, T, 3]`` albedo in ``[0, 1]`` covering one square metre of surface, tiled.
Detail comes from band-limited noise made periodic by construction (white noise filtered in the Fourier
domain), so the tiles join without seams and tracking finds gradients at all scales a camera sees indoors
(a few millimetres to tens of centimetres).
"""

from __future__ import annotations

import numpy as np

TEXELS_PER_METRE = 256


def periodic_noise(rng: np.random.Generator, n: int, beta: float = 2.0, low: float = 1.0) -> np.ndarray:
    """Fractal noise ``[n, n]``, zero mean, unit std, periodic in both axes.

    Args:
        beta: power-spectrum exponent (amplitude ~ f^-beta/2); 2 gives cloudy, 1 gives grainy noise.
        low: frequencies below this many cycles per tile are removed (no large flat gradients).
    """
    white = rng.standard_normal((n, n))
    fy = np.fft.fftfreq(n)[:, None] * n
    fx = np.fft.rfftfreq(n)[None, :] * n
    f = np.sqrt(fx * fx + fy * fy)
    amp = np.where(f >= low, np.maximum(f, 1e-9) ** (-beta / 2.0), 0.0)
    out = np.fft.irfft2(np.fft.rfft2(white) * amp, s=(n, n))
    return ((out - out.mean()) / (out.std() + 1e-12)).astype(np.float32)


def _colourise(base: np.ndarray, shade: np.ndarray) -> np.ndarray:
    return np.clip(base[None, None, :] * shade[..., None], 0.0, 1.0).astype(np.float32)


def _grid(n: int):
    c = (np.arange(n, dtype=np.float32) + 0.5) / n
    return np.meshgrid(c, c, indexing="xy")  # u along columns, v along rows, both in [0, 1)


def plaster(rng, n, base):
    """Painted plaster: cloudy low-contrast blotches plus fine grain."""
    s = 1.0 + 0.10 * periodic_noise(rng, n, 2.2, 2) + 0.05 * periodic_noise(rng, n, 0.8, 16)
    return _colourise(base, s)


def wood(rng, n, base, planks: int = 0):
    """Wood grain along u (warped sine rings), optionally cut into ``planks`` boards per metre."""
    u, v = _grid(n)
    warp = periodic_noise(rng, n, 2.5, 1)
    rings = 0.5 + 0.5 * np.sin(2 * np.pi * (12 * v + 1.2 * warp))
    s = 0.80 + 0.22 * rings + 0.06 * periodic_noise(rng, n, 1.0, 24)
    if planks:
        board = np.floor(v * planks).astype(int) % planks
        s = s * (0.85 + 0.3 * rng.random(planks).astype(np.float32))[board]
        edge = np.minimum((v * planks) % 1.0, 1.0 - (v * planks) % 1.0)
        s = np.where(edge < 0.03, s * 0.45, s)
        # staggered end joints
        offs = rng.random(planks).astype(np.float32)[board]
        s = np.where(np.abs(((u + offs) * 2.0) % 1.0) < 0.012, s * 0.5, s)
    return _colourise(base, s)


def tiles(rng, n, base, count: int = 4):
    """Square tiles with dark grout and per-tile tone; ``count`` tiles per metre."""
    u, v = _grid(n)
    iu, iv = np.floor(u * count).astype(int), np.floor(v * count).astype(int)
    tone = (0.8 + 0.35 * rng.random((count, count))).astype(np.float32)[iv % count, iu % count]
    s = tone * (1.0 + 0.07 * periodic_noise(rng, n, 1.5, 4))
    gu, gv = (u * count) % 1.0, (v * count) % 1.0
    grout = (np.minimum(gu, 1 - gu) < 0.025) | (np.minimum(gv, 1 - gv) < 0.025)
    return _colourise(base, np.where(grout, 0.35, s))


def fabric(rng, n, base, check: bool = True):
    """Woven cloth: fine weave, broad stripes or checks, and soft wear noise."""
    u, v = _grid(n)
    weave = 0.5 + 0.5 * np.sin(2 * np.pi * 90 * u) * np.sin(2 * np.pi * 90 * v)
    k = int(rng.integers(4, 9))
    stripes = (np.floor(u * k) % 2).astype(np.float32)
    if check:
        stripes = 0.5 * (stripes + (np.floor(v * k) % 2))
    s = 0.75 + 0.30 * stripes + 0.08 * weave + 0.08 * periodic_noise(rng, n, 2.0, 2)
    return _colourise(base, s)


def foliage(rng, n, base):
    """Leafy clutter: high-contrast green blotches."""
    a = periodic_noise(rng, n, 1.4, 6)
    b = periodic_noise(rng, n, 1.0, 20)
    s = 0.6 + 0.35 * np.tanh(1.5 * a) + 0.15 * b
    tex = _colourise(base, s)
    tex[..., 0] *= 0.8 + 0.2 * (b > 0.8)
    return np.clip(tex, 0, 1)


def metal(rng, n, base):
    """Brushed metal: streaks along u."""
    streak = periodic_noise(rng, n, 1.2, 8)
    streak = np.repeat(streak.mean(axis=1, keepdims=True), n, axis=1)
    s = 0.85 + 0.12 * streak / (streak.std() + 1e-6) * 0.5 + 0.05 * periodic_noise(rng, n, 1.0, 32)
    return _colourise(base, s)


def painting(rng, n, base):
    """A picture: coloured blobs and strokes over a canvas tint (strong, distinctive features)."""
    tex = np.empty((n, n, 3), np.float32)
    tex[:] = base
    u, v = _grid(n)
    for _ in range(int(rng.integers(10, 18))):
        cu, cv = rng.random(2)
        r = 0.04 + 0.16 * rng.random()
        col = rng.random(3).astype(np.float32)
        du = np.minimum(np.abs(u - cu), 1 - np.abs(u - cu))
        dv = np.minimum(np.abs(v - cv), 1 - np.abs(v - cv))
        m = (du * du + dv * dv) < r * r
        tex[m] = 0.3 * tex[m] + 0.7 * col
    tex *= (1.0 + 0.08 * periodic_noise(rng, n, 1.0, 30))[..., None]
    return np.clip(tex, 0, 1)


def rug(rng, n, base):
    """Patterned rug: concentric diamond bands in two colours plus pile noise."""
    u, v = _grid(n)
    d = np.abs(u - 0.5) + np.abs(v - 0.5)
    bands = (np.floor(d * int(rng.integers(6, 12))) % 2).astype(np.float32)
    other = rng.random(3).astype(np.float32)
    tex = base[None, None, :] * (1 - bands[..., None]) + other[None, None, :] * bands[..., None]
    tex = tex * (1.0 + 0.12 * periodic_noise(rng, n, 0.9, 40))[..., None]
    return np.clip(tex, 0, 1).astype(np.float32)


KINDS = {
    "plaster": plaster,
    "wood": wood,
    "planks": lambda rng, n, base: wood(rng, n, base, planks=5),
    "tiles": tiles,
    "fabric": fabric,
    "stripes": lambda rng, n, base: fabric(rng, n, base, check=False),
    "foliage": foliage,
    "metal": metal,
    "painting": painting,
    "rug": rug,
}


def make_texture(kind: str, rng: np.random.Generator, base, n: int = TEXELS_PER_METRE) -> np.ndarray:
    """One ``float32 [n, n, 3]`` texture of ``kind`` (see ``KINDS``) around the base colour ``base`` (RGB 0..1)."""
    return KINDS[kind](rng, n, np.asarray(base, dtype=np.float32))
