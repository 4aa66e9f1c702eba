"""The synthetic sensor against the real one: depth noise, holes and range of 7-Scenes' Kinect frames, measured
against their fused surface, beside the same figures of ``slc2 synth``'s noise presets against their exact
depth.

Real: the 7-Scenes RedKitchen frames (``../shared/data/7scenes-redkitchen``) are TSDF-fused with their
(KinectFusion) poses into one surface (Open3D, 1 cm voxels), the surface is ray-cast from every
``--every``-th pose, and each sensor depth is compared with it pixel by pixel. Synthetic: frames of a benchmark
scenario rendered with each noise preset, compared with the exact depth of the same ray cast. The fused surface
has errors of its own (pose error, TSDF smoothing), so the real figures are an upper bound of the sensor's.

Per depth bin (the surface's z, 0.5 m bins): the axial noise as a robust std (1.4826 x median absolute
deviation of sensor - surface, over pixels within 10 cm), the hole fraction (no reading where the surface is),
and the hole fraction at depth edges (pixels within 2 px of a jump > 10 % of z in the surface) and elsewhere.

    python benchmarks/bench_sensor.py [--every 20] [--json benchmarks/results/bench_sensor.json]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import result_path, run_metadata, write_result  # noqa: E402

SEVEN = Path(__file__).resolve().parents[2] / "shared" / "data" / "7scenes-redkitchen"
BINS = np.arange(0.5, 5.01, 0.5)


def _edges(z: np.ndarray, px: int = 2, rel: float = 0.1) -> np.ndarray:
    """``bool [H, W]``: within ``px`` pixels of a depth jump larger than ``rel * z`` (or of a no-hit pixel)."""
    import cv2

    zz = np.where(z > 0, z, 0.0).astype(np.float32)
    mx = cv2.dilate(zz, np.ones((3, 3), np.uint8))
    mn = cv2.erode(np.where(zz > 0, zz, 1e3).astype(np.float32), np.ones((3, 3), np.uint8))
    jump = (mx - mn) > rel * np.maximum(zz, 1e-3)
    return cv2.dilate(jump.astype(np.uint8), np.ones((2 * px - 1, 2 * px - 1), np.uint8)) > 0


def block_residuals(depth: np.ndarray, b: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Plane-fit residual std and mean z ``[M]`` of every fully valid ``b x b`` block of ``depth``: the noise
    one frame shows on its own (no pose, no fused surface), a lower bound where the noise is correlated."""
    h, w = (depth.shape[0] // b) * b, (depth.shape[1] // b) * b
    z = depth[:h, :w].reshape(h // b, b, w // b, b).transpose(0, 2, 1, 3).reshape(-1, b * b).astype(np.float64)
    z = z[(z > 0).all(axis=1)]
    v, u = np.mgrid[0:b, 0:b]
    A = np.stack([u.ravel(), v.ravel(), np.ones(b * b)], 1).astype(np.float64)
    res = z - z @ np.linalg.pinv(A).T @ A.T
    return np.sqrt((res ** 2).sum(axis=1) / (b * b - 3)), z.mean(axis=1)


def colour_noise(rgb: np.ndarray) -> float:
    """Immerkaer's estimate of the std of additive white noise in ``rgb``'s grey image, 0..255 units (Fast
    Noise Variance Estimation, CVIU 1996: the image filtered by a kernel that cancels smooth structure)."""
    import cv2

    g = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY).astype(np.float64)
    k = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float64)
    r = np.abs(cv2.filter2D(g, -1, k))[1:-1, 1:-1]
    return float(np.sqrt(np.pi / 2) * r.mean() / 6.0)


class Stats:
    """Accumulates sensor-vs-surface pixels per depth bin."""

    def __init__(self):
        self.block = [[] for _ in BINS[:-1]]
        self.diff = [[] for _ in BINS[:-1]]
        self.n = np.zeros((len(BINS) - 1, 4), np.int64)  # surface px, holes, edge px, edge holes

    def add(self, sensor: np.ndarray, surface: np.ndarray) -> None:
        edge = _edges(surface)
        rs, rz = block_residuals(sensor)
        idx = np.digitize(rz, BINS) - 1
        for b in range(len(BINS) - 1):
            self.block[b].append(rs[idx == b])
        for b, (lo, hi) in enumerate(zip(BINS[:-1], BINS[1:])):
            m = (surface >= lo) & (surface < hi)
            if not m.any():
                continue
            hole = m & (sensor <= 0)
            self.n[b] += [m.sum(), hole.sum(), (m & edge).sum(), (hole & edge).sum()]
            d = (sensor - surface)[m & (sensor > 0)]
            self.diff[b].append(d[np.abs(d) < 0.1])

    def summary(self) -> list[dict]:
        rows = []
        for b, (lo, hi) in enumerate(zip(BINS[:-1], BINS[1:])):
            px, holes, epx, eholes = (int(v) for v in self.n[b])
            if px < 2000:
                continue
            d = np.concatenate(self.diff[b]) if self.diff[b] else np.zeros(0)
            blk = np.concatenate(self.block[b])
            sigma = 1.4826 * float(np.median(np.abs(d - np.median(d)))) if len(d) > 100 else None
            rows.append({"z_lo": float(lo), "z_hi": float(hi), "pixels": px,
                         "sigma_mm": None if sigma is None else round(1e3 * sigma, 2),
                         "plane_sigma_mm": round(1e3 * float(np.median(blk)), 2) if len(blk) > 50 else None,
                         "holes": round(holes / px, 4),
                         "holes_at_edges": round(eholes / max(epx, 1), 4),
                         "holes_elsewhere": round((holes - eholes) / max(px - epx, 1), 4)})
        return rows


def _raycaster(vertices: np.ndarray, triangles: np.ndarray):
    import open3d as o3d

    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(triangles.astype(np.uint32)))
    return rc


def _zdepth(rc, K: np.ndarray, c2w: np.ndarray, w: int, h: int) -> np.ndarray:
    import open3d as o3d

    u, v = np.meshgrid(np.arange(w), np.arange(h))
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1) @ c2w[:3, :3].T
    rays = np.concatenate([np.broadcast_to(c2w[:3, 3], d.shape), d], -1).astype(np.float32)
    t = rc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return np.where(np.isfinite(t), t, 0.0)


def real_sensor(every: int, fuse_every: int) -> dict:
    """Kinect (7-Scenes) depth against its TSDF-fused surface."""
    import open3d as o3d

    from slc2.data import open_dataset

    ds = open_dataset(SEVEN)
    f0 = ds[0]
    K = f0.K
    h, w = f0.depth.shape
    n = len(ds)
    import open3d.core as o3c

    vbg = o3d.t.geometry.VoxelBlockGrid(attr_names=("tsdf", "weight"), attr_dtypes=(o3c.float32, o3c.float32),
                                        attr_channels=((1), (1)), voxel_size=0.01, block_resolution=16,
                                        block_count=60000)
    intr = o3c.Tensor(np.asarray(K, np.float64))
    for i in range(0, n, fuse_every):
        f = ds[i]
        depth = o3d.t.geometry.Image(o3c.Tensor(np.rint(f.depth * 1000.0).astype(np.uint16)))
        extr = o3c.Tensor(np.linalg.inv(f.pose))
        blocks = vbg.compute_unique_block_coordinates(depth, intr, extr, 1000.0, 6.0)
        vbg.integrate(blocks, depth, intr, extr, 1000.0, 6.0)
    mesh = vbg.extract_triangle_mesh().to_legacy()
    rc = _raycaster(np.asarray(mesh.vertices), np.asarray(mesh.triangles))
    st = Stats()
    ranges, colour = [], []
    for i in range(0, n, every):
        f = ds[i]
        st.add(f.depth, _zdepth(rc, K, f.pose, w, h))
        colour.append(colour_noise(f.rgb))
        ok = f.depth[f.depth > 0]
        ranges.append([float(np.percentile(ok, 1)), float(np.percentile(ok, 99)), float(ok.max())])
    r = np.asarray(ranges)
    return {"source": "7-Scenes RedKitchen (Kinect v1), 640x480", "frames": len(range(0, n, every)),
            "fused_frames": len(range(0, n, fuse_every)), "bins": st.summary(),
            "depth_p1_p99_max_m": [round(float(v), 2) for v in r.mean(axis=0)],
            "colour_noise_sigma": round(float(np.median(colour)), 2)}


def synthetic_sensor(scenario: str, preset: str, frames: int, every: int) -> dict:
    """A scenario's frames with noise ``preset`` against the exact depth of the same rays."""
    from slc2.data.synth import PRESETS
    from slc2.data.synth.render import Renderer
    from slc2.data.synth.scenarios import scenario_config
    from slc2.data.synth.writer import scene_and_path

    cfg = scenario_config(scenario, noise=preset)
    scene, poses = scene_and_path(cfg)
    poses = poses[:frames]
    rend = Renderer(scene, cfg.intrinsics(), cfg.width, cfg.height, ssaa=1, blur_sigma=cfg.blur_sigma)
    rng = np.random.default_rng(0)
    st = Stats()
    colour = []
    for i in range(0, len(poses), every):
        exact = rend.render(poses[i])[1]
        exact[exact > 6.0] = 0.0  # the real surface is fused from readings up to 6 m
        rgb, depth, _ = rend.render(poses[i], PRESETS[preset], rng, prev_c2w=poses[max(i - 1, 0)])
        colour.append(colour_noise(rgb))
        st.add(depth, exact)
    return {"source": f"slc2 synth --scenario {scenario} --noise {preset}, {cfg.width}x{cfg.height}",
            "frames": len(range(0, len(poses), every)), "bins": st.summary(),
            "colour_noise_sigma": round(float(np.median(colour)), 2)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--every", type=int, default=20, help="compare every N-th frame (default 20)")
    ap.add_argument("--fuse-every", type=int, default=2, help="fuse every N-th 7-Scenes frame (default 2)")
    ap.add_argument("--presets", default="kinect,realistic", help="synthetic noise presets to measure")
    ap.add_argument("--scenario", default="multiroom", help="the synthetic scenario rendered")
    ap.add_argument("--json", default=str(result_path("bench_sensor")), help="result file")
    args = ap.parse_args(argv)
    meta = run_metadata("bench_sensor")
    out = {"real": real_sensor(args.every, args.fuse_every) if SEVEN.is_dir() else None, "synthetic": {}}
    for p in filter(None, args.presets.split(",")):
        out["synthetic"][p] = synthetic_sensor(args.scenario, p, 600, args.every)
    for name, r in [("real", out["real"])] + list(out["synthetic"].items()):
        if r is None:
            continue
        print(f"{name}: {r['source']}; colour noise sigma {r['colour_noise_sigma']}")
        for b in r["bins"]:
            print(f"  z {b['z_lo']:.1f}-{b['z_hi']:.1f} m: sigma {b['sigma_mm']} mm (plane {b['plane_sigma_mm']}), holes {b['holes']:.3f} "
                  f"(edges {b['holes_at_edges']:.3f}, elsewhere {b['holes_elsewhere']:.3f}), {b['pixels']} px")
    write_result(args.json, meta, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
