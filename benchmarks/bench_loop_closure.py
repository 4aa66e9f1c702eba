"""Loop closure end to end (issue 14): ATE with and without loop closure, loops accepted, false loops, and the
loop layer's timings, on the default synthetic scene, a twin-layout scene and 7-Scenes RedKitchen (cpu preset).

A loop is false when its two frames are more than 1 m or 35 degrees apart in the ground truth (read here, after
the runs). Also times one detection query against a database of 100 place frames (descriptors recomputed from
the map, retrieval, validation of the top-k) and one pose-graph solve + pose update.

(``bench_loops.py`` is the loop-*detection* table of the SLC2-SLAM protocol on keyframes; this script runs the
whole SLAM.)

Usage::

    PYTHONPATH=python python benchmarks/bench_loop_closure.py [--json PATH (benchmarks/results/bench_loop_closure.json)]
        [--scenes synth twin 7scenes]
        [--quick]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import result_path, run_metadata, write_result  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SEVEN = ROOT.parent / "shared" / "data" / "7scenes-redkitchen"


def _false_loops(loops: list[dict], gt: np.ndarray, max_m: float = 1.0, max_deg: float = 35.0) -> int:
    from slc2.geometry.se3 import rotation_angle_deg

    bad = 0
    for r in loops:
        if not r["accepted"]:
            continue
        rel = np.linalg.inv(gt[r["place_frame"]]) @ gt[r["query_frame"]]
        if np.linalg.norm(rel[:3, 3]) > max_m or float(rotation_angle_deg(rel[:3, :3])) > max_deg:
            bad += 1
    return bad


def run_pair(name: str, dataset: Path, work: Path, frames=(0, None), reuse: bool = False) -> dict:
    from slc2.data import open_dataset
    from slc2.app.pipeline import RunOptions, run_slam

    res = {"scene": name, "dataset": str(dataset), "frames": list(frames)}
    for mode in ("no_loop", "loop"):
        t = time.perf_counter()
        done = work / f"{name}_{mode}" / "run.json"
        if reuse and done.is_file():  # a finished run of an earlier invocation (same scene, same code)
            rep = json.loads(done.read_text())
        else:
            rep = run_slam(RunOptions(dataset=str(dataset), out=str(work / f"{name}_{mode}"), preset="cpu",
                                      quiet=True, mesh=False, frames=frames, loop=mode == "loop", overwrite_ok=True))
        res[mode] = {"ate_cm": rep["metrics"]["ate_rmse_cm"], "fps": rep["fps"], "seconds": time.perf_counter() - t,
                     "frames": rep["frames"]}
        if mode == "loop":
            loops = json.loads((work / f"{name}_{mode}" / "loops.json").read_text())
            ds = open_dataset(dataset)
            start = frames[0]
            gt = ds.poses()
            # loops.json carries frame indices of the run (0 = its first frame)
            shifted = [{**r, "query_frame": r["query_frame"] + start, "place_frame": r["place_frame"] + start}
                       for r in loops["loops"]]
            res[mode].update(loops["summary"])
            res[mode]["false_loops_accepted"] = _false_loops(shifted, gt)
            res[mode]["accepted"] = [(r["query_frame"], r["place_frame"], round(r["icp_correction_m"], 4))
                                     for r in shifted if r["accepted"]]
            ph = rep["phases"]
            res[mode]["loop_seconds"] = {k: v["seconds"] for k, v in ph.items() if k.startswith("loop")}
    a, b = res["no_loop"]["ate_cm"], res["loop"]["ate_cm"]
    res["ate_reduction_pct"] = 100.0 * (a - b) / a
    print(f"[bench] {name}: ATE {a:.2f} -> {b:.2f} cm ({res['ate_reduction_pct']:.1f} %), "
          f"{res['loop'].get('loops_accepted')} loops, {res['loop']['false_loops_accepted']} false", file=sys.stderr)
    return res


def micro(n_places: int = 100, reps: int = 20) -> dict:
    """One detection query against ``n_places`` place frames and one pose-graph solve + update, timed."""
    from slc2.loop.closer import IcpResult, close_loop, propagate
    from slc2.loop.config import LoopConfig
    from slc2.loop.detector import (FrameSamples, PlaceDatabase, query_descriptor, shortlist_and_retrieve,
                                    transform, validate)
    from slc2.model.field import FieldConfig, SceneField

    cfg = LoopConfig()
    torch.manual_seed(0)
    field = SceneField(FieldConfig(), np.array([[-3.0, -3, -3], [3.0, 3, 3]]))
    rng = np.random.default_rng(0)
    K = np.array([[120.0, 0, 79.5], [0, 120.0, 59.5], [0, 0, 1]])
    depth = (1.5 + rng.random((120, 160))).astype(np.float32)
    db = PlaceDatabase()
    poses = []
    for p in range(n_places):
        T = np.eye(4)
        T[:3, 3] = rng.normal(scale=0.5, size=3)
        poses.append(T)
        pts = torch.from_numpy(rng.normal(scale=1.0, size=(cfg.samples, 3)).astype(np.float32))
        db.add(p, 10 * p, FrameSamples(np.zeros((cfg.samples, 2), np.int64), pts,
                                       torch.from_numpy(rng.integers(0, 8, cfg.samples))))
    kfp = torch.from_numpy(np.stack(poses)).float()
    t = time.perf_counter()
    db.update_codebook(field, kfp, cfg, 0)
    t_codebook = time.perf_counter() - t
    q = FrameSamples(np.zeros((cfg.samples, 2), np.int64), db.points[: cfg.samples].clone(), db.labels[: cfg.samples])
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        qd = query_descriptor(field, q, kfp[0], db.centres, cfg)
        cands = shortlist_and_retrieve(field, db, qd, kfp, 10 * n_places + 100, cfg)
        qw = transform(q.points, kfp[0])
        for c, _ in cands:
            sel = db.group == c
            validate(depth, depth, K, poses[0], poses[c], qw, q.labels, transform(db.points[sel], kfp[c]),
                     db.labels[sel], cfg)
        times.append(time.perf_counter() - t)
    # a pose graph of 40 covisible frames with a loop edge, then the update of 200 keyframes through anchors
    nodes = np.stack([np.eye(4)] * 40)
    for i in range(40):
        nodes[i, 0, 3] = 0.1 * i
    loop = IcpResult(np.eye(4), 1.0, 0.01, 1000, np.eye(6) * 1000, None)
    kf = np.stack([np.eye(4)] * 200)
    anchors = np.repeat(np.arange(40), 5)
    pg = []
    for _ in range(reps):
        t = time.perf_counter()
        s = close_loop(nodes, loop, cfg)
        propagate(kf, anchors, dict(zip(range(40), s.poses)))
        pg.append(time.perf_counter() - t)
    return {"places": n_places, "samples": cfg.samples, "detect_ms_median": 1000 * float(np.median(times)),
            "detect_ms_max": 1000 * float(np.max(times)), "codebook_ms": 1000 * t_codebook,
            "pgo_update_ms_median": 1000 * float(np.median(pg)), "pgo_nodes": 40, "keyframes_updated": 200}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", default=result_path("bench_loop_closure"),
                    help="write the results here (benchmarks/results/bench_loop_closure.json)")
    ap.add_argument("--scenes", nargs="+", default=["synth", "twin", "7scenes"], choices=["synth", "twin", "7scenes"])
    ap.add_argument("--quick", action="store_true", help="short sequences (synth 150 frames, twin 300, 7-Scenes 200:1000)")
    ap.add_argument("--work", default=None, help="folder for the scenes and runs (default: a temp folder)")
    ap.add_argument("--reuse", action="store_true", help="read finished runs in --work instead of running them again")
    ap.add_argument("--no-micro", action="store_true", help="skip the 100-place detection / pose-graph timing")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from slc2.data.synth import SceneLayout, SynthConfig, synthesize

    work = Path(args.work or tempfile.mkdtemp(prefix="bench_loops_"))
    work.mkdir(parents=True, exist_ok=True)
    meta = run_metadata("loop_closure")
    out = {"micro": None if args.no_micro else micro(), "scenes": {}}
    print(f"[bench] micro: {out['micro']}", file=sys.stderr)
    for name in args.scenes:
        if name == "synth":
            n = 150 if args.quick else 300
            seq = work / f"synth{n}"
            if not seq.is_dir():
                synthesize(seq, SynthConfig(frames=n), quiet=True)
            out["scenes"][name] = run_pair(name, seq, work, reuse=args.reuse)
        elif name == "twin":
            n = 300 if args.quick else 600
            seq = work / f"twin{n}"
            if not seq.is_dir():
                synthesize(seq, SynthConfig(frames=n, layout=SceneLayout(twin=True)), quiet=True)
            out["scenes"][name] = run_pair(name + str(n), seq, work, reuse=args.reuse)
        elif SEVEN.is_dir():
            out["scenes"][name] = run_pair(name, SEVEN, work, (200, 1000) if args.quick else (0, None), args.reuse)
        else:
            print(f"[bench] {SEVEN} not found: 7-Scenes skipped", file=sys.stderr)
    summ = {k: {"ate_no_loop_cm": v["no_loop"]["ate_cm"], "ate_loop_cm": v["loop"]["ate_cm"],
                "ate_reduction_pct": v["ate_reduction_pct"], "loops_accepted": v["loop"]["loops_accepted"],
                "false_loops_accepted": v["loop"]["false_loops_accepted"],
                "detect_ms_per_query": v["loop"]["detect_ms_per_query"],
                "pgo_update_ms_per_loop": v["loop"]["pgo_update_ms_per_loop"]} for k, v in out["scenes"].items()}
    if out["micro"]:
        summ["detect_ms_100_places"] = out["micro"]["detect_ms_median"]
        summ["pgo_update_ms_40_nodes"] = out["micro"]["pgo_update_ms_median"]
    out["summary"] = summ
    write_result(args.json, meta, out)
    print(json.dumps({"summary": summ}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
