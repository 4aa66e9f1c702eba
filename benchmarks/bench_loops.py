"""The 7-Scenes loop-detection table: random, hsv and orb-bow (2000 words) under the SLC2-SLAM protocol,
with the paper's criterion (1 m / 35 deg) and the strict one (0.3 m / 30 deg).

Keyframes are read and every method is fitted and run once; both criteria share the places, queries,
candidates and scores, and differ only in which candidates count as true. ORB-BoW is also run with a few
more k-means seeds (``--seeds``) to show how much the vocabulary alone moves its figures, and the place
selection is repeated with every pixel (``overlap_step=1``) to show the subsampling does not change it.

Usage::

    PYTHONPATH=python python benchmarks/bench_loops.py [--dataset PATH] [--json PATH] [--seeds 0 1 2]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from slc2.eval.baselines import make_method
from slc2.eval.datasets import load_keyframes
from slc2.eval.loops import (
    LoopProtocol,
    build_eval_set,
    expected_random_metrics,
    retrieval_metrics,
    score_method,
    select_places,
    split_frames,
    strip_ground_truth,
)
from slc2.geometry.overlap import make_view

ROOT = Path(__file__).resolve().parents[1]
CRITERIA = {"paper_1m_35deg": (1.0, 35.0), "strict_0.3m_30deg": (0.3, 30.0)}
REFERENCE = {  # the independent implementation, recall@1 (paper / strict)
    "places": 6, "queries": 194,
    "recall_at_1": {"random": [0.56, 0.18], "hsv": [0.85, 0.62], "orb-bow": [0.90, 0.86]},
    "orb-bow_best_f1_paper": 0.88,
}


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", type=Path, default=ROOT.parent / "shared" / "data" / "7scenes-redkitchen")
    ap.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "bench_loops.json")
    ap.add_argument("--vocab", type=int, default=2000)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="ORB-BoW k-means seeds (first: table)")
    args = ap.parse_args()

    t_all = time.perf_counter()
    base = LoopProtocol()
    frames = load_keyframes(args.dataset, base.keyframe_every, progress=log)
    ids = np.array([f.index for f in frames])
    poses = np.stack([f.pose for f in frames])
    t0 = time.perf_counter()
    views = [make_view(f.depth, f.K, f.pose, base.overlap_step) for f in frames]
    places = select_places(views, base.place_overlap, base.depth_tol)
    t_places = time.perf_counter() - t0
    log(f"places (overlap_step {base.overlap_step}): {len(places)} in {t_places:.1f} s")
    views1 = [make_view(f.depth, f.K, f.pose, 1) for f in frames]
    places1 = select_places(views1, base.place_overlap, base.depth_tol)
    del views, views1
    log(f"places (overlap_step 1): {len(places1)}")

    sets = {}
    for name, (d, a) in CRITERIA.items():
        proto = LoopProtocol(true_dist_m=d, true_angle_deg=a)
        sets[name] = build_eval_set(ids, poses, places, proto)
    es0 = sets["paper_1m_35deg"]
    pl, qu = split_frames(frames, es0)

    table: dict = {c: {"places": int(len(es0.place_ids)), "queries": int(len(es0.query_ids)),
                       "positives": int(sets[c].positives.sum()), "methods": {}} for c in CRITERIA}
    timing: dict = {}
    seeds_runs: dict = {c: [] for c in CRITERIA}
    for name in ["random", "hsv", "orb-bow"]:
        for seed in (args.seeds if name == "orb-bow" else [args.seeds[0]]):
            m = make_method(name, vocab_size=args.vocab, seed=seed)
            if hasattr(m, "progress"):
                m.progress = log
            t0 = time.perf_counter()
            m.fit([strip_ground_truth(f) for f in frames])
            t_fit = time.perf_counter() - t0
            scores, ms = score_method(m, pl, qu, es0, fit=False)
            for c, es in sets.items():
                res = expected_random_metrics(es) if name == "random" else retrieval_metrics(scores, es)
                res.ms_per_query = ms
                if seed == args.seeds[0]:
                    table[c]["methods"][name] = res.to_json()
                if name == "orb-bow":
                    seeds_runs[c].append({"seed": seed, "f1": res.f1, "recall_at": res.recall_at})
            if seed == args.seeds[0]:
                timing[name] = {"fit_s": t_fit, "ms_per_query": ms, **getattr(m, "fit_timing", {})}
            log(f"{name} seed {seed}: fit {t_fit:.1f} s, {ms:.1f} ms/query")

    def spread(c):
        r = np.array([s["recall_at"][0] for s in seeds_runs[c]])
        f = np.array([s["f1"] for s in seeds_runs[c]])
        return {"recall_at_1_min": float(r.min()), "recall_at_1_max": float(r.max()),
                "f1_min": float(f.min()), "f1_max": float(f.max()), "runs": seeds_runs[c]}

    result = {
        "benchmark": "loops",
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.python_implementation()} "
                   f"{platform.python_version()}",
        "dataset": str(args.dataset),
        "protocol": {"keyframe_every": base.keyframe_every, "place_overlap": base.place_overlap,
                     "depth_tol": base.depth_tol, "overlap_step": base.overlap_step,
                     "exclude_window": base.exclude_window, "vocab": args.vocab},
        "place_frames": es0.place_ids.tolist(),
        "places_with_overlap_step_1": int(len(places1)),
        "tables": table,
        "orb_bow_seed_spread": {c: spread(c) for c in CRITERIA},
        "timing": {"place_selection_s": t_places, **timing, "total_s": time.perf_counter() - t_all},
        "reference": REFERENCE,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=args.json.parent, prefix=args.json.name, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(result, f, indent=2)
    os.chmod(tmp, 0o644)
    os.replace(tmp, args.json)

    print(f"places {len(es0.place_ids)} {es0.place_ids.tolist()}  queries {len(es0.query_ids)}")
    print("| criterion | positives | method | precision | recall | F1 | R@1 | R@2 | R@3 | ms/query |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for c, t in table.items():
        for name, m in t["methods"].items():
            r = m["recall_at"]
            print(f"| {c} | {t['positives']} | {name} | {m['precision']:.3f} | {m['recall']:.3f} | {m['f1']:.3f} "
                  f"| {r[0]:.3f} | {r[1]:.3f} | {r[2]:.3f} | {m['ms_per_query']:.2f} |")
    for c in CRITERIA:
        s = spread(c)
        print(f"orb-bow seeds {args.seeds} ({c}): R@1 {s['recall_at_1_min']:.3f}-{s['recall_at_1_max']:.3f}, "
              f"F1 {s['f1_min']:.3f}-{s['f1_max']:.3f}")
    print(f"timing: {json.dumps(result['timing'])}")


if __name__ == "__main__":
    main()
