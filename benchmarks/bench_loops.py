"""The loop-detection table: random, hsv, orb-bow (2000 words), latent-random and latent under the SLC2-SLAM
protocol, with the paper's criterion (1 m / 35 deg) and the strict one (0.3 m / 30 deg), on 7-Scenes RedKitchen
and on the default synthetic scene (``slc2 synth`` defaults: 300 frames, 320x240).

Per sequence the keyframes are read once and every method is fitted and run once; both criteria share the
places, queries, candidates and scores, and differ only in which candidates count as true. The latent methods
(:mod:`slc2.eval.latent`) read a finished ``slc2 run`` (cpu preset): ``--run-7scenes`` / ``--run-synth`` name
one (several: ``NAME=DIR``, each gets its own rows), else the benchmark runs ``slc2 run --preset cpu`` itself
into ``--work``. ``latent`` uses the default semantics source (``auto``: SemNet's rendered labels where the
run has them, else geometric); every other source the data allows is a row ``latent-<source>``.
Reference rows rank the places by geometric overlap under the GT poses and under each run's estimated
poses (:class:`OverlapReference`): the ceiling of a descriptor of which surfaces a frame sees, which is what
codes read at world positions can at best encode. ``--ablate`` adds rows for other codebook sizes and sample
counts (the figures behind RESULTS.md's reading).
ORB-BoW can be repeated with more k-means seeds (``--seeds``) to show how much the vocabulary alone moves it.

Usage::

    PYTHONPATH=python python benchmarks/bench_loops.py [--only 7scenes|synth] [--run-7scenes [NAME=]DIR ...]
        [--run-synth [NAME=]DIR ...] [--work DIR] [--json PATH (benchmarks/results/bench_loops_latent.json)]
        [--seeds 0 1 2] [--ablate]
        [--synth-place-overlap 0.6 ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import result_path, run_metadata, write_result  # noqa: E402

from slc2.eval.baselines import make_method  # noqa: E402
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
from slc2.data.trajectory import read_tum, trajectory_from_frames
from slc2.geometry.overlap import frame_overlap, make_view

ROOT = Path(__file__).resolve().parents[1]
SEVEN = ROOT.parent / "shared" / "data" / "7scenes-redkitchen"
CRITERIA = {"paper_1m_35deg": (1.0, 35.0), "strict_0.3m_30deg": (0.3, 30.0)}
REFERENCE = {  # the independent implementation on 7-Scenes, recall@1 (paper / strict)
    "places": 6, "queries": 194,
    "recall_at_1": {"random": [0.56, 0.18], "hsv": [0.85, 0.62], "orb-bow": [0.90, 0.86]},
    "orb-bow_best_f1_paper": 0.88,
}
ABLATIONS = [("codebook_size", 16), ("codebook_size", 256), ("samples", 256), ("samples", 4096),
             ("kmeans_iters", 50), ("levels", tuple(range(8))), ("levels", tuple(range(8, 16)))]


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def ensure_run(dataset: Path, out: Path) -> Path:
    """A finished cpu-preset run of ``dataset`` in ``out`` (made with ``slc2 run`` when absent)."""
    if (out / "run.json").is_file():
        log(f"reusing the run in {out}")
        return out
    cmd = [sys.executable, "-m", "slc2", "run", str(dataset), "--preset", "cpu", "--out", str(out), "--no-mesh",
           "--no-report", "--overwrite"]
    log("running " + " ".join(cmd[2:]))
    subprocess.run(cmd, check=True)
    return out


def _runs(spec: list[str] | None, default: Path) -> dict[str, Path]:
    if not spec:
        return {"": default}
    out = {}
    for s in spec:
        name, _, path = s.rpartition("=")
        out[name] = Path(path)
    return out


def _row(res, ms: float) -> dict:
    res.ms_per_query = ms
    return res.to_json()


def descriptor_noise(slam, source: str, frames, poses: np.ndarray, ids: np.ndarray, window: int, loop=None) -> dict:
    """How much of a latent descriptor is the pixel draw: the mean VLAD distance between a keyframe described
    twice (two sampling seeds, one codebook) against the mean distance between keyframes that revisit each
    other (GT centres within 0.3 m, more than ``window`` frames apart) and that do not (0.3 m or more).
    ``loop``: the loop settings (default the run's)."""
    from slc2.eval.latent import LatentMethod

    a = LatentMethod(slam, source=source, loop=loop)
    a.fit(frames)
    b = LatentMethod(slam, source=source, seed=12345, loop=loop)
    b.centres = a.centres
    A = np.stack([a.describe(f) for f in frames])
    B = np.stack([b.describe(f) for f in frames])
    D = np.linalg.norm(A[:, None] - A[None], axis=-1)
    gt = np.linalg.norm(poses[:, None, :3, 3] - poses[None, :, :3, 3], axis=-1)
    apart = np.abs(ids[:, None] - ids[None]) > window
    iu = np.triu_indices(len(frames), 1)
    return {"source": a.source, "same_frame_other_draw": float(np.linalg.norm(A - B, axis=1).mean()),
            "revisit_lt_0.3m": float(D[apart & (gt < 0.3)].mean()) if (apart & (gt < 0.3)).any() else None,
            "other_ge_0.3m": float(D[gt >= 0.3].mean()), "corr_with_gt_distance": float(np.corrcoef(D[iu], gt[iu])[0, 1])}


class OverlapReference:
    """A reference row, not a descriptor: ranks the places by their geometric overlap with the query
    (:func:`slc2.geometry.overlap.frame_overlap`, the loop validation's measure) under the poses of a
    ``trajectory`` (:class:`slc2.eval.trajectory.Trajectory`, matched to the frames by timestamp): a finished
    run's estimate, or the ground truth. The latent codes are a function of world position, so a latent
    descriptor can at best tell which surfaces a frame sees; this computes that exactly, the ceiling of any
    such descriptor under the protocol's criteria."""

    def __init__(self, trajectory, name: str, step: int, depth_tol: float) -> None:
        self.trajectory, self.name, self.step, self.depth_tol = trajectory, name, step, depth_tol
        self.views: dict[int, object] = {}

    def fit(self, frames) -> None:
        stamps = self.trajectory.timestamps
        for f in frames:
            k = int(np.argmin(np.abs(stamps - f.timestamp)))
            if abs(stamps[k] - f.timestamp) > 1e-6:
                raise ValueError(f"{self.name}: frame {f.index} (t={f.timestamp}) has no pose here")
            self.views[int(f.index)] = make_view(f.depth, f.K, self.trajectory.poses[k], self.step)

    def describe(self, frame) -> np.ndarray:
        return np.array([frame.index], np.float64)

    def score(self, query: np.ndarray, places: np.ndarray) -> np.ndarray:
        q = self.views[int(query[0])]
        return np.array([frame_overlap(q, self.views[int(p[0])], self.depth_tol) for p in places])


def bench_sequence(dataset: Path, runs: dict[str, Path], seeds: list[int], vocab: int, ablate: bool,
                   place_overlap: float = 0.3) -> dict:
    """Every method on one sequence, both criteria (places at ``place_overlap``; the paper's 0.3 by default)."""
    from slc2.eval.latent import LatentMethod
    from slc2.app.pipeline import load_run

    t_all = time.perf_counter()
    base = LoopProtocol(place_overlap=place_overlap)
    frames = load_keyframes(dataset, base.keyframe_every, progress=log)
    ids = np.array([f.index for f in frames])
    poses = np.stack([f.pose for f in frames])
    t0 = time.perf_counter()
    views = [make_view(f.depth, f.K, f.pose, base.overlap_step) for f in frames]
    places = select_places(views, base.place_overlap, base.depth_tol)
    del views
    t_places = time.perf_counter() - t0
    log(f"{dataset.name}: {len(places)} places of {len(frames)} keyframes ({t_places:.1f} s)")
    sets = {name: build_eval_set(ids, poses, places, LoopProtocol(place_overlap=place_overlap, true_dist_m=d,
                                                                  true_angle_deg=a))
            for name, (d, a) in CRITERIA.items()}
    es0 = sets["paper_1m_35deg"]
    pl, qu = split_frames(frames, es0)
    stripped = [strip_ground_truth(f) for f in frames]
    table = {c: {"places": int(len(es0.place_ids)), "queries": int(len(es0.query_ids)),
                 "positives": int(sets[c].positives.sum()), "methods": {}} for c in CRITERIA}
    timing: dict = {"place_selection_s": t_places}
    seed_runs: dict = {c: [] for c in CRITERIA}

    def record(name, method, fit=True, seed_list=None):
        t0 = time.perf_counter()
        if fit:
            method.fit(stripped)
        t_fit = time.perf_counter() - t0
        scores, ms = score_method(method, pl, qu, es0, fit=False)
        strict = None
        for c, es in sets.items():
            res = expected_random_metrics(es) if name == "random" else retrieval_metrics(scores, es)
            strict = res if c == "strict_0.3m_30deg" else strict
            if seed_list is None or seed_list == "first":
                table[c]["methods"][name] = _row(res, ms)
            if seed_list is not None:
                seed_runs[c].append({"f1": res.f1, "recall_at": res.recall_at})
        if seed_list != "more":
            timing[name] = {"fit_s": t_fit, "ms_per_query": ms, **getattr(method, "fit_timing", {})}
        log(f"{name}: fit {t_fit:.1f} s, {ms:.1f} ms/query, strict F1 {strict.f1:.3f} R@1 {strict.recall_at[0]:.3f}")

    for name in ["random", "hsv"]:
        record(name, make_method(name, vocab_size=vocab, seed=seeds[0]))
    name = "overlap under the GT poses (reference)"
    record(name, OverlapReference(trajectory_from_frames(frames), name, base.overlap_step, base.depth_tol))
    for k, seed in enumerate(seeds):
        m = make_method("orb-bow", vocab_size=vocab, seed=seed)
        m.progress = log
        record("orb-bow", m, seed_list="first" if k == 0 else "more")

    run_info = {}
    for run_name, run_dir in runs.items():
        slam, _ = load_run(run_dir, str(dataset))
        sfx = f" [{run_name}]" if run_name else ""
        rj = json.loads((run_dir / "run.json").read_text())
        run_info[run_name or "run"] = {"dir": str(run_dir), "ate_rmse_cm": rj.get("metrics", {}).get("ate_rmse_cm"),
                                       "loops_accepted": rj.get("loops_accepted"), "frames": rj.get("frames")}
        sources = ["random", "auto"]
        if slam.field.sem is not None:
            sources += ["rendered"]
        if slam.view.class_names:
            sources += ["input"]
        sources += ["geometric"]
        for src in sources:
            name = {"random": "latent-random", "auto": "latent"}.get(src, f"latent-{src}") + sfx
            m = LatentMethod(slam, source=src, name=name)
            record(name, m)
            if src == "auto":
                run_info[run_name or "run"]["latent_source"] = m.source
                run_info[run_name or "run"]["latent_place_frames"] = [int(slam.frame_ids[i]) for i in m.place_positions]
        name = "overlap under the run's estimated poses (reference)" + sfx
        record(name, OverlapReference(read_tum(run_dir / "trajectory.txt"), name, base.overlap_step, base.depth_tol))
        for seed in seeds[1:]:  # how much the pixel draws and the codebook's initial centres alone move it
            for src in ("random", "auto"):
                name = {"random": "latent-random", "auto": "latent"}[src]
                m = LatentMethod(slam, source=src, name=f"{name} seed={seed}{sfx}", seed=seed)
                record(m.name, m)
        for seed in seeds:  # the codebook fitted on a second pixel draw of the place frames (not the run's way)
            for src in ("random", "auto"):
                name = {"random": "latent-random", "auto": "latent"}[src] + " codebook=fresh-pixels"
                name += (f" seed={seed}" if seed != seeds[0] else "") + sfx
                record(name, LatentMethod(slam, source=src, name=name, seed=seed if seed != seeds[0] else None,
                                          codebook_pixels="fresh"))
        run_info[run_name or "run"]["descriptor_noise"] = {
            f"samples={n}": {src: descriptor_noise(slam, src, stripped, poses, ids, base.exclude_window)
                             for src in ("auto", "random")} for n in (slam.cfg.loop.samples,)}
        if ablate:
            big = dataclasses.replace(slam.cfg.loop, samples=4096)
            run_info[run_name or "run"]["descriptor_noise"]["samples=4096"] = {
                src: descriptor_noise(slam, src, stripped, poses, ids, base.exclude_window, loop=big)
                for src in ("auto", "random")}
            for key, val in ABLATIONS:
                for src in ("auto", "random"):
                    cfg = dataclasses.replace(slam.cfg.loop, **{key: val})
                    name = f"{'latent' if src == 'auto' else 'latent-random'} {key}={val}{sfx}"
                    record(name, LatentMethod(slam, source=src, name=name, loop=cfg))
        del slam

    def spread(c):
        r = np.array([s["recall_at"][0] for s in seed_runs[c]])
        f = np.array([s["f1"] for s in seed_runs[c]])
        return {"seeds": seeds, "recall_at_1_min": float(r.min()), "recall_at_1_max": float(r.max()),
                "f1_min": float(f.min()), "f1_max": float(f.max())}

    timing["total_s"] = time.perf_counter() - t_all
    return {"dataset": str(dataset), "place_frames": es0.place_ids.tolist(), "tables": table,
            "orb_bow_seed_spread": {c: spread(c) for c in CRITERIA}, "runs": run_info, "timing": timing}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=["7scenes", "synth"], action="append")
    ap.add_argument("--dataset", type=Path, default=SEVEN, help="the 7-Scenes sequence")
    ap.add_argument("--run-7scenes", nargs="+", metavar="[NAME=]DIR", help="finished cpu runs of --dataset")
    ap.add_argument("--run-synth", nargs="+", metavar="[NAME=]DIR", help="finished cpu runs of the synthetic scene")
    ap.add_argument("--work", type=Path, default=ROOT / "out" / "bench_loops", help="scene and runs made here")
    ap.add_argument("--json", type=Path, default=result_path("bench_loops_latent"),
                    help="write the results here (benchmarks/results/bench_loops_latent.json; issue 7's "
                         "baseline-only figures are in bench_loops.json, from this script's first version)")
    ap.add_argument("--vocab", type=int, default=2000)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0],
                    help="ORB-BoW k-means seeds (first: table); the latent methods get rows for the others")
    ap.add_argument("--ablate", action="store_true", help="latent rows with other K, M, k-means iterations")
    ap.add_argument("--synth-place-overlap", type=float, nargs="*", default=[],
                    help="also the synthetic scene with places at these overlaps (0.3 gives it a single place)")
    args = ap.parse_args()
    parts = args.only or ["7scenes", "synth"]

    meta = run_metadata("loops")
    result = {
        "protocol": dataclasses.asdict(LoopProtocol()) | {"vocab": args.vocab},
        "sequences": {},
        "reference": REFERENCE,
    }
    if "7scenes" in parts:
        runs = _runs(args.run_7scenes, args.work / "run-7scenes")
        for d in runs.values():
            ensure_run(args.dataset, d)
        result["sequences"]["7scenes"] = bench_sequence(args.dataset, runs, args.seeds, args.vocab, args.ablate)
    if "synth" in parts:
        scene = args.work / "synth-default"
        if not (scene / "scene.json").is_file():
            from slc2.data.synth import SynthConfig, synthesize

            log(f"writing the default synthetic scene to {scene}")
            synthesize(scene, SynthConfig(), overwrite=True)
        runs = _runs(args.run_synth, args.work / "run-synth")
        for d in runs.values():
            ensure_run(scene, d)
        result["sequences"]["synth"] = bench_sequence(scene, runs, args.seeds, args.vocab, args.ablate)
        for po in args.synth_place_overlap:
            result["sequences"][f"synth place_overlap={po:g}"] = bench_sequence(scene, runs, args.seeds, args.vocab,
                                                                                False, place_overlap=po)
    result = write_result(args.json, meta, result)

    for seq, r in result["sequences"].items():
        t = r["tables"]["paper_1m_35deg"]
        print(f"\n{seq}: places {t['places']} {r['place_frames']}  queries {t['queries']}  runs {json.dumps(r['runs'])}")
        print("| criterion | positives | method | precision | recall | F1 | R@1 | R@2 | R@3 | ms/query |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        for c, t in r["tables"].items():
            for name, m in t["methods"].items():
                q = m["recall_at"]
                print(f"| {c} | {t['positives']} | {name} | {m['precision']:.3f} | {m['recall']:.3f} | "
                      f"{m['f1']:.3f} | {q[0]:.3f} | {q[1]:.3f} | {q[2]:.3f} | {m['ms_per_query']:.2f} |")
        for c, s in r["orb_bow_seed_spread"].items():
            print(f"orb-bow seeds {s['seeds']} ({c}): R@1 {s['recall_at_1_min']:.3f}-{s['recall_at_1_max']:.3f}, "
                  f"F1 {s['f1_min']:.3f}-{s['f1_max']:.3f}")
        print(f"timing: {json.dumps(r['timing'])}")
        for rn, info in r["runs"].items():
            for k, v in info.get("descriptor_noise", {}).items():
                print(f"descriptor noise {rn} {k}: {json.dumps(v)}")


if __name__ == "__main__":
    main()
