"""Per-frame camera motion of the synthetic sequences (``slc2 synth`` path) next to a real handheld sequence.

For each configuration: translation and rotation between consecutive frames (mean, 95th percentile, max), the
loop's extent, the frame where the first lap closes (the first return within 3 cm of frame 0 after leaving it
by 0.2 m), and the number of revisit pairs (frames more than 30 apart within 0.5 m and 30 degrees). The poses are those
``slc2 synth`` writes to ``traj.txt`` (same function, same arguments). The reference is 7-Scenes RedKitchen's
ground truth (1000 frames at 30 Hz), when present.

Usage::

    PYTHONPATH=python python benchmarks/bench_synth_motion.py [--frames 300] [--rooms 2]
        [--json PATH (benchmarks/results/bench_synth_motion.json)]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import result_path, run_metadata, write_result  # noqa: E402

from slc2.data.synth import SceneLayout, camera_path  # noqa: E402
from slc2.data.synth.path import FAST, HANDHELD  # noqa: E402
from slc2.geometry import rotation_angle_deg  # noqa: E402


def describe(p: np.ndarray) -> dict:
    c = p[:, :3, 3]
    step = np.linalg.norm(np.diff(c, axis=0), axis=1) * 100
    turn = rotation_angle_deg(np.einsum("nji,njk->nik", p[:-1, :3, :3], p[1:, :3, :3]))
    d0 = np.linalg.norm(c - c[0], axis=1)
    left = int(np.argmax(d0 > 0.2)) if (d0 > 0.2).any() else len(p)
    back = np.where(d0[left:] < 0.03)[0]
    closes = int(left + back[0]) if len(back) else None
    d = np.linalg.norm(c[:, None] - c[None], axis=-1)
    ang = rotation_angle_deg(np.einsum("aji,bjk->abik", p[:, :3, :3], p[:, :3, :3]))
    gap = np.arange(len(p))[None, :] - np.arange(len(p))[:, None]
    out = {"frames": len(p)}
    for name, v in (("step_cm", step), ("turn_deg", turn)):
        out[name] = {"mean": round(float(v.mean()), 2), "p95": round(float(np.percentile(v, 95)), 2),
                     "max": round(float(v.max()), 2)}
    out["x_range_m"] = [round(float(c[:, 0].min()), 2), round(float(c[:, 0].max()), 2)]
    out["lap_closes_at"] = closes
    out["revisit_pairs"] = int(((d < 0.5) & (ang < 30) & (gap > 30)).sum())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--rooms", type=int, default=2)
    ap.add_argument("--dataset", default=str(Path(__file__).resolve().parents[2] / "shared/data/7scenes-redkitchen"))
    ap.add_argument("--json", default=result_path("bench_synth_motion"),
                    help="write the results here (benchmarks/results/bench_synth_motion.json)")
    args = ap.parse_args()
    meta = run_metadata("synth_motion")
    lay = SceneLayout(rooms=args.rooms)
    runs = {
        "default": dict(HANDHELD),
        "--second-pass": dict(HANDHELD, second_pass=True),
        "--fast": dict(FAST),
        "--fast --second-pass": dict(FAST, second_pass=True),
    }
    res = {"rooms": args.rooms}
    for name, kw in runs.items():
        res[name] = describe(camera_path(lay, args.frames, **kw))
    ref = Path(args.dataset)
    if (ref / "frame-000000.pose.txt").is_file():
        poses = np.stack([np.loadtxt(f) for f in sorted(ref.glob("frame-*.pose.txt"))])
        res["7scenes-redkitchen"] = describe(poses)
    print(json.dumps(write_result(args.json, meta, res), indent=2))


if __name__ == "__main__":
    main()
