"""Open3D's tensor frame-to-model dense SLAM on a sequence (the classical CPU baseline of issue 13), in its own
process so that its peak memory is its own. Prints one JSON object.

Usage::

    PYTHONPATH=python python benchmarks/open3d_f2m.py DATASET [--frames A:B] [--width 640] [--voxel 0.01]
        [--trajectory OUT.txt]
"""

from __future__ import annotations

import argparse
import json
import resource
import sys


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--frames", default=None, help="A:B (default: all)")
    ap.add_argument("--width", type=int, default=0, help="downscale to this width (0: full resolution)")
    ap.add_argument("--voxel", type=float, default=0.01, help="TSDF voxel size in metres (0.01)")
    ap.add_argument("--trajectory", default=None, metavar="OUT.txt",
                    help="also write the estimated trajectory here (TUM format), e.g. for benchmarks/loop_diagnostics.py")
    args = ap.parse_args()
    import open3d as o3d

    from slc2.data import open_dataset
    from slc2.eval.open3d_slam import Open3DSLAMOptions, track_frame_to_model
    from slc2.data.trajectory import Trajectory, write_tum
    from slc2.eval.trajectory import evaluate_trajectory

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    start, stop = 0, None
    if args.frames:
        a, b = args.frames.split(":")
        start, stop = int(a or 0), (int(b) if b else None)
    opts = {"start": start, "max_frames": None if stop is None else stop - start}
    if args.width:
        full = open_dataset(args.dataset, check="exists", max_frames=1).size[1]
        opts["scale"] = min(1.0, args.width / full)
    ds = open_dataset(args.dataset, **opts)
    res = track_frame_to_model(ds, ds.K, Open3DSLAMOptions(voxel_size=args.voxel))
    stamps = ds.timestamps()
    ev = evaluate_trajectory(Trajectory(stamps, res.poses), Trajectory(stamps, ds.poses()))
    if args.trajectory:
        write_tum(args.trajectory, Trajectory(stamps, res.poses))
    h, w = ds.size
    out = {
        "method": "open3d frame-to-model (t.pipelines.slam)", "frames": len(res.poses), "size": [w, h],
        "voxel_size": args.voxel, "ate_cm": 100.0 * ev.result.ate_rmse_m,
        "fps": len(res.poses) / (res.seconds + res.read_seconds),
        "fps_without_reading": len(res.poses) / res.seconds, "seconds": res.seconds + res.read_seconds,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "tracking_failures": len(res.failures), "open3d": o3d.__version__,
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
