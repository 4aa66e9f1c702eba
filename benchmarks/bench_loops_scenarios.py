"""Loop detection where it matters (issue 28): the multi-room scenario, its twin, 7-Scenes and the default scene,
under all three ground truths (``paper`` 1 m / 35 deg, ``strict`` 0.3 m / 30 deg, ``overlap`` >= 0.3), and the
paper's place-recognition setup (its Table III: sparse places at least ``--place-spacing`` apart, every other
keyframe a query, recall@1/2/3).

Per sequence the keyframes are read once. random, hsv and orb-bow see only images (no run), so they are scored
once; ``latent`` and ``latent-random`` read a finished ``slc2 run`` (its final map at its estimated poses), one
row per run given (the SLAM seeds), with the run's ATE beside it: latent reads codes at *estimated* positions,
so its figures move with the run's drift. The summary gives each latent figure's mean and spread over the runs.

Usage::

    PYTHONPATH=python python benchmarks/bench_loops_scenarios.py --sequence NAME=DATASET RUN [RUN ...]
        [--sequence ...] [--place-spacing NAME=M ...] [--json PATH (benchmarks/results/bench_loops_scenarios.json)]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import result_path, run_metadata, write_result  # noqa: E402
from bench_drift import drift_metrics  # noqa: E402
from loop_diagnostics import _trajectory  # noqa: E402

from slc2.eval.baselines import make_method  # noqa: E402
from slc2.eval.datasets import load_keyframes  # noqa: E402
from slc2.eval.loops import (  # noqa: E402
    CRITERIA, LoopProtocol, evaluate_method_criteria, evaluation_set_from_frames, split_frames,
)

CLASSIC = ("random", "hsv", "orb-bow")
LATENT = ("latent", "latent-random")


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _metrics(res: dict) -> dict:
    return {c: res[c].to_json() | {"threshold": res[c].threshold} for c in res if c is not None}


def bench(dataset: Path, runs: list[Path], spacing: float, vocab: int = 2000) -> dict:
    """Every method on one sequence: the overlap-selected places (the SLC2-SLAM protocol) and, with
    ``spacing`` > 0, sparse places (the place-recognition setup)."""
    from slc2.app.pipeline import load_run
    from slc2.eval.latent import LatentMethod

    frames = load_keyframes(dataset, 5, progress=log)
    setups = {"protocol": LoopProtocol()}
    if spacing > 0:
        setups["place_recognition"] = LoopProtocol(place_spacing_m=spacing)
    out: dict = {"dataset": str(dataset), "setups": {}, "runs": []}
    for name, proto in setups.items():
        t0 = time.perf_counter()
        es = evaluation_set_from_frames(frames, proto, log)
        places, queries = split_frames(frames, es)
        setup = {"places": int(len(es.place_ids)), "queries": int(len(es.query_ids)),
                 "positives": {c: int(t.any(axis=1).sum()) for c, t in es.truths.items()},
                 "eval_set_s": time.perf_counter() - t0, "methods": {}}
        for m in CLASSIC:
            method = make_method(m, vocab_size=vocab, seed=0)
            res = evaluate_method_criteria(method, places, queries, es, fit_frames=frames)
            setup["methods"][m] = _metrics(res)
            log(f"{dataset.name} {name} {m}: F1 " + ", ".join(f"{c} {res[c].f1:.3f}" for c in CRITERIA))
        for k, run in enumerate(runs):
            slam, _ = load_run(run, str(dataset))
            for m in LATENT:
                method = LatentMethod(slam, source="random" if m == "latent-random" else "auto", name=m)
                res = evaluate_method_criteria(method, places, queries, es, fit_frames=frames)
                setup["methods"].setdefault(m, []).append(_metrics(res))
                log(f"{dataset.name} {name} {m} [{run}]: F1 " + ", ".join(f"{c} {res[c].f1:.3f}" for c in CRITERIA))
            del slam
        setup["summary"] = summarise(setup["methods"])
        out["setups"][name] = setup
    for run in runs:
        rj = json.loads((run / "run.json").read_text())
        ate = rj.get("metrics", {}).get("ate_rmse_cm")
        # latent reads the codes at the map-frame poses: with loop.correct: trajectory that frame's drift is
        # the one beside its figures (the run's reported ATE is after the loop corrections).
        tm = run / "trajectory_map.txt"
        ate_map = drift_metrics(_trajectory(tm), dataset)["ate_cm"] if tm.is_file() else ate
        out["runs"].append({"dir": str(run), "seed": rj.get("seed"), "ate_cm": ate, "ate_map_frame_cm": ate_map,
                            "loops_accepted": rj.get("loops_accepted"), "command": rj.get("command")})
    return out


def summarise(methods: dict) -> dict:
    """Per criterion: F1, precision and recall@1 of each method (latent: mean, min, max over the runs), and
    latent's ratios to orb-bow and to latent-random."""
    out = {}
    for c in CRITERIA:
        row = {}
        for m, res in methods.items():
            runs = res if isinstance(res, list) else [res]
            for key, get in (("f1", lambda r: r["f1"]), ("precision", lambda r: r["precision"]),
                             ("recall_at_1", lambda r: r["recall_at"][0])):
                vals = np.array([get(r[c]) for r in runs])
                row.setdefault(m, {})[key] = {"mean": float(vals.mean()), "min": float(vals.min()),
                                              "max": float(vals.max())} if len(vals) > 1 else float(vals[0])
        if "latent" in row:
            def mean(m, key):
                v = row[m][key]
                return v["mean"] if isinstance(v, dict) else v

            bow = mean("orb-bow", "f1")
            row["latent_f1_over_orb_bow"] = mean("latent", "f1") / bow if bow else None
            lat = [r[c]["f1"] for r in methods["latent"]]
            rnd = [r[c]["f1"] for r in methods["latent-random"]]
            row["latent_above_latent_random_every_run"] = bool(all(a > b for a, b in zip(lat, rnd)))
        out[c] = row
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sequence", nargs="+", action="append", required=True, metavar="NAME=DATASET [RUN ...]",
                    help="a sequence and its finished runs (one per SLAM seed)")
    ap.add_argument("--place-spacing", nargs="*", default=[], metavar="NAME=M",
                    help="the place-recognition setup's spacing per sequence (none: that setup is left out)")
    ap.add_argument("--vocab", type=int, default=2000)
    ap.add_argument("--json", type=Path, default=result_path("bench_loops_scenarios"))
    args = ap.parse_args(argv)
    meta = run_metadata("bench_loops_scenarios")
    spacing = {k: float(v) for k, _, v in (s.partition("=") for s in args.place_spacing)}
    results = {}
    for seq in args.sequence:
        name, _, data = seq[0].partition("=")
        results[name] = bench(Path(data), [Path(r) for r in seq[1:]], spacing.get(name, 0.0), args.vocab)
    summary = {n: {s: r["setups"][s]["summary"] | {"places": r["setups"][s]["places"],
                                                    "positives": r["setups"][s]["positives"]}
                   for s in r["setups"]} | {"runs_ate_cm": [x.get("ate_map_frame_cm", x["ate_cm"]) for x in r["runs"]]}
               for n, r in results.items()}
    write_result(args.json, meta, {"summary": summary, "results": results})
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
