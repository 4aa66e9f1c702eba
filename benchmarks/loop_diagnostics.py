"""Why loop closure does or does not pay on a real sequence: the diagnostics behind benchmarks/RESULTS.md,
"7-Scenes RedKitchen with loop closure" (issue 14). Ground truth is read here, after the runs, never by the SLAM.

Three reports, each from finished ``slc2 run`` folders and the dataset:

``labels``  agreement of the geometric loop labels (``slc2.loop.sampling.geometric_labels``) between a frame and
            a revisit, on dense pixel correspondences under the run's estimated poses (per factor: the full label,
            orientation) and on sampled points as the loop validation measures it.
``icp``     accuracy of the pairwise point-to-plane ICP loop edge (``slc2.loop.closer.icp_edge``) against the
            ground truth: relative-pose error of the run's estimate before, and of the ICP result after.
``tsdf``    the same pairs with the query tracked frame-to-model against a TSDF of the place's window (its
            first visit fused under the estimate) instead of ICP against one raw frame.
``runs``    ATE, its aligned error per 100 frames, loops accepted and false loops (GT > 1 m or > 35 deg) of runs.
``rpe``     relative pose error per lag (drift against per-frame noise) and, at lag 1, per frame phase modulo
            the keyframe spacing (the step onto a keyframe, which BA moves after tracking).

Usage::

    PYTHONPATH=python python benchmarks/loop_diagnostics.py labels DATASET RUN_DIR [--pairs 30-0,915-270]
    PYTHONPATH=python python benchmarks/loop_diagnostics.py icp DATASET RUN_DIR [--pairs ...] [--scale 0.25]
        [--voxels 0.08,0.04,0.02,0.01] [--neighbors K | --fused W]
    PYTHONPATH=python python benchmarks/loop_diagnostics.py tsdf DATASET RUN_DIR [--pairs ...] [--scale 0.25]
        [--window 6] [--voxel 0.01]
    PYTHONPATH=python python benchmarks/loop_diagnostics.py runs DATASET RUN_DIR [RUN_DIR ...]
    PYTHONPATH=python python benchmarks/loop_diagnostics.py rpe DATASET RUN_DIR [RUN_DIR ...] [--start A]
        [--lags 1,5,30]

``RUN_DIR`` for ``labels`` / ``icp`` should be a ``--no-loop`` run (its poses are the estimate a loop would
correct). Frame indices are positions in the sequence.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

PAIRS = "30-0,100-0,915-270,930-270"
ICP_PAIRS = "40-0,55-0,75-0,95-0,110-0,125-0,140-0,165-115,180-115,700-185,745-185,935-290,955-290,970-290"


def _trajectory(run: Path) -> np.ndarray:
    """``[N, 4, 4]`` c2w of a run's trajectory.txt, or of a TUM file itself (t tx ty tz qx qy qz qw)."""
    from slc2.geometry.se3 import pose_from_tq

    t = np.loadtxt(run if run.is_file() else run / "trajectory.txt")
    return pose_from_tq(t[:, 1:4], t[:, 4:8])


def _pairs(text: str) -> list[tuple[int, int]]:
    return [tuple(int(x) for x in p.split("-")) for p in text.split(",") if p]


def _rel_error(est: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    from slc2.geometry.se3 import rotation_angle_deg

    d = np.linalg.inv(gt) @ est
    return 100.0 * float(np.linalg.norm(d[:3, 3])), float(rotation_angle_deg(d[:3, :3]))


def _correspond(fq, pq, fp, pp, tol=0.05):
    """Pixels of ``fq`` whose back-projection under ``pq`` lands in ``fp`` (under ``pp``) at a consistent depth:
    ``(mask [H, W], rows, cols)`` of the partner pixel."""
    from slc2.geometry.camera import backproject_depth

    cam = backproject_depth(fq.depth.astype(np.float64), fq.K)
    c = (cam @ pq[:3, :3].T + pq[:3, 3] - pp[:3, 3]) @ pp[:3, :3]
    z = c[..., 2]
    zs = np.maximum(z, 1e-6)
    u = np.round(fp.K[0, 0] * c[..., 0] / zs + fp.K[0, 2]).astype(int)
    v = np.round(fp.K[1, 1] * c[..., 1] / zs + fp.K[1, 2]).astype(int)
    h, w = fp.depth.shape
    inb = (fq.depth > 0) & (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    d = np.zeros_like(z)
    d[inb] = fp.depth[v[inb], u[inb]]
    return inb & (d > 0) & (np.abs(d - z) < tol), v, u


def report_labels(args) -> None:
    import torch

    from slc2.data import open_dataset
    from slc2.geometry.camera import backproject_depth
    from slc2.loop.detector import semantic_agreement
    from slc2.loop.sampling import dominant_azimuth, geometric_labels, stratified_sample

    ds = open_dataset(args.dataset, scale=args.scale)
    est = _trajectory(Path(args.run))
    up = -est[0][:3, 1]  # as slc2.slam.loops: frame 0's camera -y
    az0 = dominant_azimuth(ds[0].depth, ds[0].K, est[0], up)
    variants = {"first session (colour, raw normals, x-aligned)": dict(colour=True, smooth=1, azimuth0=0.0),
                "default (no colour, 5x5 normals, aligned)": dict(azimuth0=az0)}
    for name, kw in variants.items():
        print(name)
        for q, p in _pairs(args.pairs):
            fq, fp = ds[q], ds[p]
            lq = geometric_labels(fq.depth, fq.rgb / 255.0, fq.K, est[q], up, **kw)
            lp = geometric_labels(fp.depth, fp.rgb / 255.0, fp.K, est[p], up, **kw)
            good, v, u = _correspond(fq, est[q], fp, est[p])
            dense = float(np.mean(lq[good] == lp[v[good], u[good]]))
            orient_div = 24 if kw.get("colour") else 4  # label = (orientation * 4 + band) [* 6 + colour]
            orient = float(np.mean(lq[good] // orient_div == lp[v[good], u[good]] // orient_div))

            def samples(f, lab, pose, seed):
                uv = stratified_sample(lab, f.depth > 0, 1024, 16, seed)
                cam = backproject_depth(f.depth.astype(np.float64), f.K)[uv[:, 1], uv[:, 0]]
                return torch.from_numpy(cam @ pose[:3, :3].T + pose[:3, 3]), torch.from_numpy(lab[uv[:, 1], uv[:, 0]])

            wq, sq = samples(fq, lq, est[q], q)
            wp, sp = samples(fp, lp, est[p], p)
            sem, n = semantic_agreement(wq, sq, wp, sp, 0.1)
            print(f"  {q}-{p}: dense label {dense:.2f}, orientation {orient:.2f} ({int(good.sum())} pixels); "
                  f"sampled agreement {sem:.2f} ({n} points)")



def report_icp(args) -> None:
    import dataclasses

    from slc2.data import open_dataset
    from slc2.geometry.camera import backproject_depth
    from slc2.loop.closer import icp_edge
    from slc2.loop.config import LoopConfig

    ds = open_dataset(args.dataset, scale=args.scale)
    gt = ds.poses()
    est = _trajectory(Path(args.run))
    cfg = LoopConfig()
    if args.voxels:
        cfg = dataclasses.replace(cfg, icp_voxels=tuple(float(v) for v in args.voxels.split(",")))

    def single(i):
        f = ds[i]
        return backproject_depth(f.depth.astype(np.float64), f.K)[f.depth > 0]

    def cloud(i):
        """Frame i's points, with --neighbors K: fused with keyframes i-5K .. i+5K (every 5th frame) under the
        run's estimated poses, in frame i's camera coordinates (a local submap)."""
        if not args.neighbors:
            return single(i)
        parts = []
        for j in range(i - 5 * args.neighbors, i + 5 * args.neighbors + 1, 5):
            if 0 <= j < len(est):
                rel = np.linalg.inv(est[i]) @ est[j]
                parts.append(single(j) @ rel[:3, :3].T + rel[:3, 3])
        return np.concatenate(parts)

    def fused(q, p):
        """The loop layer's ``edge_target: fused``: keyframes (every 5th frame, in step with p) within W of p
        and ``exclude_recent`` frames before the query, fused under the estimate, the surface inside the
        query's view, in the place camera's frame."""
        from slc2.loop.fusion import fuse_window, fused_surface

        keyframes = list(range(p % 5, len(est), 5))
        window = [keyframes[k] for k in fuse_window(keyframes, p // 5, q, args.fused, cfg.exclude_recent)]
        pts = fused_surface([ds[j].depth for j in window], est[window], ds.K, est[q], cfg.fuse_voxel)
        rel = np.linalg.inv(est[p]) @ est[q]
        return pts @ rel[:3, :3].T + rel[:3, 3]

    print(f"scale {args.scale}, voxels {cfg.icp_voxels}, neighbours {args.neighbors}, fused window {args.fused}")
    errs = []
    for q, p in _pairs(args.pairs):
        init = np.linalg.inv(est[p]) @ est[q]
        rg = np.linalg.inv(gt[p]) @ gt[q]
        r = icp_edge(single(q) if args.fused else cloud(q), fused(q, p) if args.fused else cloud(p), init, cfg)
        e0, a0 = _rel_error(init, rg)
        e1, a1 = _rel_error(r.transform, rg)
        errs.append((e0, a0, e1, a1))
        print(f"  {q}-{p}: estimate {e0:.1f} cm {a0:.2f} deg -> ICP {e1:.1f} cm {a1:.2f} deg "
              f"(fitness {r.fitness:.2f}, RMSE {100 * r.rmse:.2f} cm){'; ' + r.rejected if r.rejected else ''}")
    m = np.mean(errs, 0)
    print(f"  mean: estimate {m[0]:.2f} cm {m[1]:.2f} deg -> ICP {m[2]:.2f} cm {m[3]:.2f} deg")


def report_tsdf(args) -> None:
    """The query tracked (Open3D's projective point-to-plane frame-to-model ICP) against a TSDF fused from the
    place frame's window (frames p - 5W .. p + 5W, every 5th, under the run's estimated poses), i.e. a loop
    edge against a fused surface of the first visit instead of one raw frame."""
    import open3d as o3d
    import open3d.core as o3c

    from slc2.data import open_dataset
    from slc2.eval.open3d_slam import DEPTH_SCALE as mm
    from slc2.eval.open3d_slam import rgbd_images

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    ds = open_dataset(args.dataset, scale=args.scale)
    gt, est = ds.poses(), _trajectory(Path(args.run))
    dev, intr = o3c.Device("CPU:0"), o3c.Tensor(np.asarray(ds.K, np.float64))
    h, w = ds.size

    def load(frame, i):
        depth, color = rgbd_images(ds[i].depth, ds[i].rgb)
        frame.set_data_from_image("depth", depth)
        frame.set_data_from_image("color", color)

    print(f"scale {args.scale}, window +-{5 * args.window} frames, voxel {args.voxel} m")
    err = {"estimate": [], "tsdf": []}
    for q, p in _pairs(args.pairs):
        model = o3d.t.pipelines.slam.Model(args.voxel, 16, 20000, o3c.Tensor(np.eye(4)), dev)
        frame, ray = o3d.t.pipelines.slam.Frame(h, w, intr, dev), o3d.t.pipelines.slam.Frame(h, w, intr, dev)
        for j in range(max(0, p - 5 * args.window), min(len(est) - 1, p + 5 * args.window) + 1, 5):
            load(frame, j)
            model.update_frame_pose(j, o3c.Tensor(est[j]))
            model.integrate(frame, mm, 3.0, 8.0)
        load(frame, q)
        T = est[q].copy()
        for _ in range(3):  # re-raycast at the moved pose
            model.update_frame_pose(q, o3c.Tensor(T))
            model.synthesize_model_frame(ray, mm, 0.1, 3.0, 8.0, False)
            res = model.track_frame_to_model(frame, ray, mm, 3.0, 0.07)
            T = T @ res.transformation.cpu().numpy()
        rg = np.linalg.inv(gt[p]) @ gt[q]
        e0, e1 = _rel_error(np.linalg.inv(est[p]) @ est[q], rg), _rel_error(np.linalg.inv(est[p]) @ T, rg)
        err["estimate"].append(e0)
        err["tsdf"].append(e1)
        print(f"  {q}-{p}: estimate {e0[0]:.1f} cm {e0[1]:.2f} deg -> TSDF {e1[0]:.1f} cm {e1[1]:.2f} deg "
              f"(fitness {res.fitness:.2f})")
    m0, m1 = np.mean(err["estimate"], 0), np.mean(err["tsdf"], 0)
    print(f"  mean: estimate {m0[0]:.2f} cm {m0[1]:.2f} deg -> TSDF {m1[0]:.2f} cm {m1[1]:.2f} deg")


def report_runs(args) -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_loop_closure import _false_loops

    from slc2.data import open_dataset
    from slc2.geometry.align import umeyama

    gt = open_dataset(args.dataset).poses()
    g = gt[:, :3, 3]
    for run in args.runs:
        run = Path(run)
        est = _trajectory(run)[:, :3, 3]
        r, t, _ = umeyama(est, g[: len(est)])
        err = np.linalg.norm((r @ est.T).T + t - g[: len(est)], axis=1)
        bins = " ".join(f"{100 * np.sqrt(np.mean(err[i:i + 100] ** 2)):.1f}" for i in range(0, len(err), 100))
        line = f"{run}: ATE {100 * np.sqrt(np.mean(err ** 2)):.2f} cm, per 100 frames {bins}"
        if (run / "run.json").is_file():
            line += f"; fps {json.loads((run / 'run.json').read_text())['fps']:.2f}"
        loops = run / "loops.json"
        if loops.is_file():
            L = json.loads(loops.read_text())
            acc = [x for x in L["loops"] if x["accepted"]]
            line += (f"; loops accepted {len(acc)}, false {_false_loops(L['loops'], gt)}; detection "
                     f"{L['summary']['detect_ms_per_query']:.1f} ms/query")
        print(line)


def rpe(est: np.ndarray, gt: np.ndarray, lag: int) -> np.ndarray:
    """``[N - lag]`` translation error (m) of the estimated motion over ``lag`` frames against the GT's
    (:func:`slc2.eval.trajectory.relative_pose_errors` on the pairs ``(i, i + lag)``)."""
    from slc2.eval.trajectory import relative_pose_errors

    k = np.arange(max(min(len(est), len(gt)) - lag, 0))
    return relative_pose_errors(est, gt, np.stack([k, k + lag], axis=1))[0]


def report_rpe(args) -> None:
    from slc2.data import open_dataset

    gt = open_dataset(args.dataset).poses()
    lags = [int(x) for x in args.lags.split(",")]
    for run in args.runs:
        est = _trajectory(Path(run))
        g = gt[args.start: args.start + len(est)]
        parts = [f"RPE_{k} {100 * rpe(est, g, k).mean():.2f} cm" for k in lags]
        r1 = rpe(est, g, 1)
        phases = " / ".join(f"{100 * r1[j::args.keyframe_every].mean():.2f}"
                            for j in ((p - args.start) % args.keyframe_every for p in range(args.keyframe_every)))
        print(f"{run}: {', '.join(parts)}; RPE_1 from frame phase 0..{args.keyframe_every - 1}: {phases} cm")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name, fn, pairs in (("labels", report_labels, PAIRS), ("icp", report_icp, ICP_PAIRS),
                            ("tsdf", report_tsdf, ICP_PAIRS)):
        p = sub.add_parser(name)
        p.add_argument("dataset")
        p.add_argument("run", help="a finished slc2 run folder (its trajectory.txt is the estimate)")
        p.add_argument("--pairs", default=pairs, help=f"query-place frame pairs ({pairs})")
        p.add_argument("--scale", type=float, default=0.25, help="image scale (0.25: the cpu preset's 160x120)")
        if name == "icp":
            p.add_argument("--voxels", default=None, help="ICP voxel sizes, m (default: LoopConfig's)")
            p.add_argument("--neighbors", type=int, default=0,
                           help="fuse each frame with K keyframes either side (every 5th frame) under the estimate")
            p.add_argument("--fused", type=int, default=0, metavar="W",
                           help="the place side as the loop layer's fused target (slc2.loop.fusion) of W "
                                "keyframes either side; the query side one frame")
        if name == "tsdf":
            p.add_argument("--window", type=int, default=6, help="keyframes either side of the place fused (6)")
            p.add_argument("--voxel", type=float, default=0.01, help="TSDF voxel, m (0.01)")
        p.set_defaults(func=fn)
    p = sub.add_parser("runs")
    p.add_argument("dataset")
    p.add_argument("runs", nargs="+",
                   help="slc2 run folders or TUM trajectory files (e.g. benchmarks/open3d_f2m.py --trajectory)")
    p.set_defaults(func=report_runs)
    p = sub.add_parser("rpe")
    p.add_argument("dataset")
    p.add_argument("runs", nargs="+", help="slc2 run folders or TUM trajectory files")
    p.add_argument("--start", type=int, default=0, help="sequence position of the runs' first frame (--frames A:)")
    p.add_argument("--lags", default="1,5,30", help="lags in frames (1,5,30)")
    p.add_argument("--keyframe-every", type=int, default=5, help="keyframe spacing of the runs (5)")
    p.set_defaults(func=report_rpe)
    args = ap.parse_args(argv)
    args.func(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
