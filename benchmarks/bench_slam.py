"""The SLAM end to end: ``slc2 run --preset cpu --no-loop`` on the default synthetic scene (300 frames) and on
the real 7-Scenes RedKitchen sequence (1000 frames) beside Open3D's frame-to-model SLAM, each in its own
process (so peak memory is the run's).

Records per sequence: ATE (after SE(3) alignment and unaligned), frames/s (frames / wall seconds from the
first frame read to the last pose written), peak RSS, mesh metrics where the dataset has a GT mesh, and the
per-phase milliseconds per frame.

Usage::

    PYTHONPATH=python python benchmarks/bench_slam.py [--quick] [--json PATH (benchmarks/results/bench_slam.json)]
        [--only synth|7scenes|open3d|scaling ...] [--preset cpu] [--seeds 0 1 ...] [--out DIR] [--extra ARG ...]

Parts: ``synth`` (default synthetic scene, 300 frames), ``7scenes`` (1000 frames), ``open3d`` (Open3D's
frame-to-model SLAM on the same 7-Scenes frames at 640x480, right after ours: ``summary.open3d`` and
``summary.vs_open3d``), ``scaling`` (the first 300 7-Scenes frames at 160, 320 and 640 pixels wide:
``summary.scaling``). ``--quick``: 60 synthetic and 100 7-Scenes frames (a smoke run, not the recorded figures).
``--seeds``: the synthetic and 7-Scenes runs once per seed (the full-sequence ATE moves by up to 0.4 cm between
seeds, benchmarks/RESULTS.md); ``results.NAME`` stays the first seed's run, ``results.NAME_seeds`` lists them all,
``summary.NAME`` gains ``ate_cm_seeds`` and ``ate_cm_mean``, and ``summary.vs_open3d`` compares the mean.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import result_path, run_metadata, write_result  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SEVEN = ROOT.parent / "shared" / "data" / "7scenes-redkitchen"


def _load() -> str:
    return " ".join(f"{v:.2f}" for v in os.getloadavg())


def run_one(name: str, dataset: Path, frames: str | None, out: Path, preset: str, extra: list[str],
            env: dict | None = None) -> dict:
    """One ``slc2 run`` in its own process (``env``: its environment, default this one's)."""
    cmd = [sys.executable, "-m", "slc2", "run", str(dataset), "--preset", preset, "--no-loop", "--out", str(out),
           "--overwrite", "--quiet", *extra]
    if frames:
        cmd += ["--frames", frames]
    load_before = _load()
    r = subprocess.run(cmd, capture_output=True, text=True, env=env)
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


def run_open3d(dataset: Path, frames: str | None, width: int) -> dict:
    cmd = [sys.executable, str(ROOT / "benchmarks" / "open3d_f2m.py"), str(dataset), "--width", str(width)]
    if frames:
        cmd += ["--frames", frames]
    load_before = _load()
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"bench_slam: open3d baseline failed:\n{r.stderr[-2000:]}")
    res = json.loads(r.stdout.strip().splitlines()[-1])
    res.update(command=" ".join(cmd[1:]), load_before=load_before, load_after=_load())
    print(f"open3d {res['size'][0]}x{res['size'][1]}: {res['frames']} frames, ATE {res['ate_cm']:.2f} cm, "
          f"{res['fps']:.2f} fps, peak {res['peak_rss_mb']:.0f} MB (load {load_before} -> {res['load_after']})",
          file=sys.stderr)
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="60 synthetic / 100 7-Scenes frames (smoke run)")
    ap.add_argument("--json", metavar="PATH", default=result_path("bench_slam"),
                    help="write the results here (benchmarks/results/bench_slam.json; git keeps its history)")
    ap.add_argument("--only", choices=["synth", "7scenes", "open3d", "scaling"], action="append",
                    help="run only these parts (repeatable; default: all four)")
    ap.add_argument("--preset", default="cpu", help="SLAM preset (cpu)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="seeds of the synth and 7scenes runs (0)")
    ap.add_argument("--out", default=str(ROOT / "out" / "bench_slam"), help="work folder (out/bench_slam)")
    ap.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="further `slc2 run` arguments")
    args = ap.parse_args()
    meta = run_metadata("slam")
    parts = set(args.only or ["synth", "7scenes", "open3d", "scaling"])
    work = Path(args.out)
    work.mkdir(parents=True, exist_ok=True)
    results: dict = {}
    seven_frames = "0:100" if args.quick else None
    if "synth" in parts:
        scene = work / "synth-default"
        if not (scene / "scene.json").is_file():
            from slc2.data.synth import SynthConfig, synthesize

            synthesize(scene, SynthConfig(), overwrite=True)
        _seeded(results, "synth", scene, "0:60" if args.quick else None, work, args)
    if parts & {"7scenes", "open3d", "scaling"} and not SEVEN.is_dir():
        print(f"bench_slam: {SEVEN} not found, 7-Scenes parts skipped", file=sys.stderr)
        parts -= {"7scenes", "open3d", "scaling"}
    # slc2 and Open3D one after the other on the same frames, so that the comparison is one of the same time.
    if "7scenes" in parts:
        _seeded(results, "7scenes", SEVEN, seven_frames, work, args)
    if "open3d" in parts:
        results["open3d"] = run_open3d(SEVEN, seven_frames, 640)
    if "scaling" in parts:
        # The cost of resolution: the first 300 frames at three image sizes (rays per iteration stay fixed,
        # so what grows is reading, the keyframe store and the depth kept per keyframe).
        frames = "0:50" if args.quick else "0:300"
        results["scaling"] = {}
        for width in (160, 320, 640):
            r = run_one(f"7scenes@{width}", SEVEN, frames, work / f"run-7scenes-{width}", args.preset,
                        [*args.extra, "--config", str(_width_config(work, width))])
            results["scaling"][str(width)] = {k: r[k] for k in ("frames", "ate_cm", "fps", "peak_rss_mb", "command")}
    summary = {name: {"ate_cm": r["ate_cm"], "fps": r["fps"], "peak_rss_mb": r["peak_rss_mb"],
                      **({"phases_ms_per_frame": r["phases_ms_per_frame"]} if "phases_ms_per_frame" in r else {})}
               for name, r in results.items() if name in ("synth", "7scenes")}
    for name in ("synth", "7scenes"):
        if f"{name}_seeds" in results:
            ates = [r["ate_cm"] for r in results[f"{name}_seeds"]]
            summary[name].update(ate_cm_seeds=ates, ate_cm_mean=sum(ates) / len(ates))
    if "open3d" in results:
        o = results["open3d"]
        summary["open3d"] = {"ate_cm": o["ate_cm"], "fps": o["fps"], "peak_rss_mb": o["peak_rss_mb"],
                             "size": o["size"], "tracking_failures": o["tracking_failures"]}
        if "7scenes" in results:
            s7 = results["7scenes"]
            ate = summary["7scenes"].get("ate_cm_mean", s7["ate_cm"])
            summary["vs_open3d"] = {"ate_ratio": ate / o["ate_cm"], "fps_ratio": s7["fps"] / o["fps"],
                                    "ate_not_worse": ate <= o["ate_cm"]}
    if "scaling" in results:
        summary["scaling"] = {w: {"fps": r["fps"], "peak_rss_mb": r["peak_rss_mb"], "ate_cm": r["ate_cm"]}
                              for w, r in results["scaling"].items()}
    out = write_result(args.json, meta, {"quick": args.quick, "results": results, "summary": summary})
    print(json.dumps(out, indent=2))
    return 0


def _seeded(results: dict, name: str, dataset: Path, frames: str | None, work: Path, args) -> None:
    """``results[name]``: the run of ``args.seeds[0]`` in ``work/run-NAME`` (with the one seed 0, ``--seed`` is
    left to its default, so that the one-seed output is what it always was); with several seeds also
    ``results[name + "_seeds"]``, the others in ``work/run-NAME-seedS``."""
    if args.seeds == [0]:
        results[name] = run_one(name, dataset, frames, work / f"run-{name}", args.preset, args.extra)
        return
    runs = [run_one(f"{name} seed {seed}", dataset, frames, work / f"run-{name}{'' if i == 0 else f'-seed{seed}'}",
                    args.preset, [*args.extra, "--seed", str(seed)]) for i, seed in enumerate(args.seeds)]
    results[name], results[f"{name}_seeds"] = runs[0], runs


def _width_config(work: Path, width: int) -> Path:
    p = work / f"width-{width}.yaml"
    p.write_text(f"image_width: {width}\n")
    return p


if __name__ == "__main__":
    sys.exit(main())
