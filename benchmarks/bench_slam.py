"""The SLAM end to end: ``slc2 run --preset cpu --no-loop`` on the default synthetic scene (300 frames) and on
the real 7-Scenes RedKitchen sequence (1000 frames), each in its own process (so peak memory is the run's).

Records per sequence: ATE (after SE(3) alignment and unaligned), frames/s (frames / wall seconds from the
first frame read to the last pose written), peak RSS, mesh metrics where the dataset has a GT mesh, and the
per-phase milliseconds per frame.

Usage::

    PYTHONPATH=python python benchmarks/bench_slam.py [--quick] [--json PATH] [--only synth|7scenes]
        [--preset cpu] [--out DIR] [--extra ARG ...]

``--quick``: 60 synthetic and 100 7-Scenes frames (a smoke run, not the recorded figures).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SEVEN = ROOT.parent / "shared" / "data" / "7scenes-redkitchen"


def _load() -> str:
    return " ".join(f"{v:.2f}" for v in os.getloadavg())


def run_one(name: str, dataset: Path, frames: str | None, out: Path, preset: str, extra: list[str]) -> dict:
    cmd = [sys.executable, "-m", "slc2", "run", str(dataset), "--preset", preset, "--no-loop", "--out", str(out),
           "--overwrite", "--quiet", *extra]
    if frames:
        cmd += ["--frames", frames]
    load_before = _load()
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"bench_slam: {name} failed:\n{r.stderr[-2000:]}")
    rep = json.loads((out / "run.json").read_text())
    m = rep.get("metrics", {})
    res = {
        "dataset": str(dataset), "frames": rep["frames"], "command": " ".join(cmd[1:]),
        "ate_cm": m.get("ate_rmse_cm"), "ate_cm_unaligned": m.get("ate_rmse_cm_unaligned"),
        "fps": rep["fps"], "seconds": rep["seconds"], "peak_rss_mb": rep["peak_rss_mb"],
        "phases_ms_per_frame": {k: v["ms_per_frame"] for k, v in rep["phases"].items()},
        "tracking_iters_mean": rep["tracking_iters_mean"], "threads": rep["threads"], "mesh": m.get("mesh"),
        "load_before": load_before, "load_after": _load(),
    }
    print(f"{name}: {res['frames']} frames, ATE {res['ate_cm']:.2f} cm, {res['fps']:.2f} fps, "
          f"peak {res['peak_rss_mb']:.0f} MB (load {load_before} -> {res['load_after']})", file=sys.stderr)
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="60 synthetic / 100 7-Scenes frames (smoke run)")
    ap.add_argument("--json", metavar="PATH", help="write the results as JSON")
    ap.add_argument("--only", choices=["synth", "7scenes"], help="run one sequence")
    ap.add_argument("--preset", default="cpu", help="SLAM preset (cpu)")
    ap.add_argument("--out", default=str(ROOT / "out" / "bench_slam"), help="work folder (out/bench_slam)")
    ap.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="further `slc2 run` arguments")
    args = ap.parse_args()
    work = Path(args.out)
    work.mkdir(parents=True, exist_ok=True)
    results: dict = {}
    if args.only in (None, "synth"):
        scene = work / "synth-default"
        if not (scene / "scene.json").is_file():
            from slc2.data.synth import SynthConfig, synthesize

            synthesize(scene, SynthConfig(), overwrite=True)
        results["synth"] = run_one("synth", scene, "0:60" if args.quick else None, work / "run-synth",
                                   args.preset, args.extra)
    if args.only in (None, "7scenes"):
        if SEVEN.is_dir():
            results["7scenes"] = run_one("7scenes", SEVEN, "0:100" if args.quick else None, work / "run-7scenes",
                                         args.preset, args.extra)
        else:
            print(f"bench_slam: {SEVEN} not found, 7-Scenes skipped", file=sys.stderr)
    summary = {name: {"ate_cm": r["ate_cm"], "fps": r["fps"], "peak_rss_mb": r["peak_rss_mb"]}
               for name, r in results.items()}
    out = {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
           "machine": {"cpus": os.cpu_count(), "platform": platform.platform()}, "quick": args.quick,
           "results": results, "summary": summary}
    text = json.dumps(out, indent=2)
    if args.json:
        Path(args.json).write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
