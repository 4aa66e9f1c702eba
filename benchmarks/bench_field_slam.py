"""The fused field in the whole SLAM: ``slc2 run --preset cpu --no-loop --no-mesh`` with ``SLC2_FIELD=native``
and with ``SLC2_FIELD=torch`` (the twin), the two runs of each seed side by side (started together, one thread
each, so they share the machine's load alike), on 7-Scenes RedKitchen and the default synthetic scene.

Records per run what ``bench_slam.run_one`` does (ATE, frames/s, peak RSS, per-phase ms per frame) and per
sequence ``summary.NAME``: ``fps`` and ``ate_cm`` per backend and seed, ``fps_ratio`` (native / twin per seed, and
their mean), ``ate_cm_mean``, ``peak_rss_mb`` (max over the seeds).

Usage::

    python benchmarks/bench_field_slam.py [--seeds 0 1 2] [--frames-7scenes 0:300] [--synth DIR]
        [--json PATH (benchmarks/results/bench_field_slam.json)] [--out DIR (out/bench_field_slam)]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import threading
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import result_path, run_metadata, write_result  # noqa: E402
from bench_slam import ROOT, SEVEN, run_one  # noqa: E402

BACKENDS = ("native", "torch")


def pair(name: str, dataset: Path, frames: str | None, seed: int, out: Path) -> dict:
    """Both backends on one seed, at the same time."""
    res: dict = {}

    def one(be: str) -> None:
        env = {**os.environ, "SLC2_FIELD": be}
        res[be] = run_one(f"{name} {be} s{seed}", dataset, frames, out / f"{name}-{be}-s{seed}", "cpu",
                          ["--seed", str(seed), "--no-mesh", "--no-report"], env=env)

    threads = [threading.Thread(target=one, args=(be,)) for be in BACKENDS]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if set(res) != set(BACKENDS):
        raise SystemExit(f"bench_field_slam: a {name} run of seed {seed} failed")
    return res


def summarise(runs: list[dict]) -> dict:
    ratios = [r["native"]["fps"] / r["torch"]["fps"] for r in runs]
    return {
        "fps": {be: [r[be]["fps"] for r in runs] for be in BACKENDS},
        "ate_cm": {be: [r[be]["ate_cm"] for r in runs] for be in BACKENDS},
        "ate_cm_mean": {be: statistics.mean(r[be]["ate_cm"] for r in runs) for be in BACKENDS},
        "fps_ratio": ratios, "fps_ratio_mean": statistics.mean(ratios),
        "peak_rss_mb": {be: max(r[be]["peak_rss_mb"] for r in runs) for be in BACKENDS},
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="SLAM seeds (0 1 2)")
    ap.add_argument("--frames-7scenes", default="0:300", help="7-Scenes frames A:B (0:300)")
    ap.add_argument("--synth", default=None, help="the default synthetic scene's folder (made with slc2 synth if "
                    "absent; default: the work folder's synth/)")
    ap.add_argument("--json", default=str(result_path("bench_field_slam")), help="result file")
    ap.add_argument("--out", default=str(ROOT / "out" / "bench_field_slam"), help="work folder")
    args = ap.parse_args(argv)
    meta = run_metadata("bench_field_slam")
    out = Path(args.out)
    synth = Path(args.synth) if args.synth else out / "synth"
    if not (synth / "traj.txt").exists():
        subprocess.run([sys.executable, "-m", "slc2", "synth", "--out", str(synth), "--force", "--quiet"], check=True)
    seqs = {"7scenes": (SEVEN, args.frames_7scenes), "synth": (synth, None)}
    results, summary = {}, {}
    for name, (dataset, frames) in seqs.items():
        results[name] = [pair(name, dataset, frames, s, out) for s in args.seeds]
        summary[name] = summarise(results[name])
        print(f"{name}: native / twin frames/s {summary[name]['fps_ratio_mean']:.3f} "
              f"({', '.join(f'{r:.3f}' for r in summary[name]['fps_ratio'])}); ATE mean native "
              f"{summary[name]['ate_cm_mean']['native']:.2f}, twin {summary[name]['ate_cm_mean']['torch']:.2f} cm",
              file=sys.stderr, flush=True)
    write_result(args.json, meta, {"summary": summary, "results": results, "seeds": args.seeds,
                                   "frames_7scenes": args.frames_7scenes})
    return 0


if __name__ == "__main__":
    sys.exit(main())
