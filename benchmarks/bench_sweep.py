"""Ray's overhead in ``slc2 sweep``: a 2 datasets x 2 seeds sweep with ``--max-parallel 1`` and ``2`` against
the same cells run one after another with ``slc2 run`` (+ ``slc2 eval traj``, the sweep's ``evals: [traj]``),
and (``--long``) the table users quote: the default synthetic scene and 7-Scenes RedKitchen frames 0:300 x
3 seeds, ``--max-parallel 1``.

Overhead is reported two ways: the sweep's wall time against the sequential ``slc2 run``s (both include
each child's interpreter start-up), and the sweep's wall time minus the sum of its cells' own seconds
(Ray start-up, scheduling, the summary), each as a share of the work.

Usage::

    OMP_NUM_THREADS=1 PYTHONPATH=python python benchmarks/bench_sweep.py [--quick] [--rounds 2] [--long] [--json PATH]

``--json`` defaults to benchmarks/results/sweep_long.json with ``--long``, else benchmarks/results/sweep_overhead.json.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import result_path, run_metadata, write_result  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
REDKITCHEN = ROOT.parent / "shared" / "data" / "7scenes-redkitchen"


def _env() -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "python"), env.get("PYTHONPATH", "")])
    return env


def slc2(*args: str) -> float:
    """Run ``python -m slc2 ARGS``; wall seconds (raises on failure)."""
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "slc2", *args], capture_output=True, text=True, env=_env())
    if r.returncode != 0:
        raise RuntimeError(f"slc2 {' '.join(args)} failed ({r.returncode}): {r.stderr.strip().splitlines()[-1:]}")
    return time.perf_counter() - t0


def load() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def sequential(scenes: list[Path], seeds: list[int], override: Path, out: Path) -> float:
    """The sweep's cells by hand: ``slc2 run`` then ``slc2 eval traj`` per cell, one after another."""
    t0 = time.perf_counter()
    for s in scenes:
        for seed in seeds:
            cell = out / s.name / f"seed-{seed}"
            slc2("run", str(s), "--out", str(cell), "--preset", "cpu", "--config", str(override), "--seed", str(seed),
                 "--threads", "1", "--quiet")
            slc2("eval", "traj", str(cell / "trajectory.txt"), str(s), "--json")
    return time.perf_counter() - t0


def sweep(spec: Path, out: Path, *extra: str) -> dict:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "slc2", "sweep", str(spec), "--out", str(out), "--quiet", *extra],
                       capture_output=True, text=True, env=_env())
    wall = time.perf_counter() - t0
    summary = json.loads((out / "summary.json").read_text())
    cell_s = [json.loads(p.read_text()).get("seconds", 0.0) for p in out.glob("*/*/seed-*/status.json")]
    return {"wall_s": wall, "cells_s_sum": sum(cell_s), "exit": r.returncode, "summary": summary}


def overhead(scenes_dir: Path, quick: bool, rounds: int, partial: Path | None = None) -> dict:
    frames, size = ("12", "64x48") if quick else ("40", "160x120")
    scenes = []
    for name, seed in (("scene-a", 0), ("scene-b", 1)):
        p = scenes_dir / name
        slc2("synth", "--out", str(p), "--frames", frames, "--size", size, "--seed", str(seed), "--quiet")
        scenes.append(p)
    cfg = {"mesh": {"enabled": False}}
    if quick:
        cfg.update(image_width=32, mapping={"first_iters": 20, "iters": 3}, tracking={"iters": 5})
    override = scenes_dir / "override.yaml"
    override.write_text(yaml.safe_dump(cfg))
    spec = scenes_dir / "spec.yaml"
    spec.write_text(yaml.safe_dump({"datasets": ["scene-a", "scene-b"], "seeds": [0, 1],
                                    "configs": {"c": {"preset": "cpu", **cfg}}, "evals": ["traj"]}))
    res: dict = {"cells": "2 synthetic scenes x 2 seeds x 1 config", "frames": int(frames), "size": size,
                 "config": cfg, "rounds": []}
    for k in range(rounds):
        # Alternate the order so that a load drift during the round does not favour one side.
        order = ("seq", "1", "2") if k % 2 == 0 else ("2", "1", "seq")
        rnd: dict = {"order": list(order)}
        for what in order:
            rnd[f"load_before_{what}"] = load()
            if what == "seq":
                out = scenes_dir / f"seq-{k}"
                rnd["sequential_s"] = sequential(scenes, [0, 1], override, out)
                rnd["sequential_fps"] = [json.loads(p.read_text())["fps"] for p in sorted(out.glob("*/seed-*/run.json"))]
            else:
                out = scenes_dir / f"sweep-{k}-p{what}"
                r = sweep(spec, out, "--max-parallel", what, "--num-cpus", "2")
                rnd[f"max_parallel_{what}"] = {
                    "wall_s": r["wall_s"], "cells_s_sum": r["cells_s_sum"], "exit": r["exit"],
                    "ray_s": r["wall_s"] - r["cells_s_sum"] if what == "1" else None,
                    "fps": [json.loads(p.read_text())["fps"] for p in sorted(out.glob("*/*/seed-*/run.json"))]}
        for what in ("1", "2"):
            m = rnd[f"max_parallel_{what}"]
            m["vs_sequential_pct"] = 100.0 * (m["wall_s"] - rnd["sequential_s"]) / rnd["sequential_s"]
            m["speedup_vs_sequential"] = rnd["sequential_s"] / m["wall_s"]
        m = rnd["max_parallel_1"]
        m["ray_overhead_pct"] = 100.0 * m["ray_s"] / m["cells_s_sum"]
        res["rounds"].append(rnd)
        if partial is not None:  # a long run stopped early keeps its finished rounds
            partial.write_text(json.dumps(res, indent=2) + "\n")
    res["load_after"] = load()
    seq = sum(r["sequential_s"] for r in res["rounds"])
    p1 = sum(r["max_parallel_1"]["wall_s"] for r in res["rounds"])
    ray_s = sum(r["max_parallel_1"]["ray_s"] for r in res["rounds"])
    res["total"] = {"sequential_s": seq, "max_parallel_1_s": p1, "vs_sequential_pct": 100.0 * (p1 - seq) / seq,
                    "ray_s": ray_s, "ray_overhead_pct": 100.0 * ray_s / (p1 - ray_s),
                    "max_parallel_2_s": sum(r["max_parallel_2"]["wall_s"] for r in res["rounds"])}
    return res


def long_sweep(work: Path) -> dict:
    scene = work / "synth-default"
    slc2("synth", "--out", str(scene), "--quiet")
    spec = work / "long.yaml"
    spec.write_text(f"datasets: [{scene}, {{path: {REDKITCHEN}, name: 7scenes-redkitchen, frames: \"0:300\"}}]\n"
                    "seeds: [0, 1, 2]\nconfigs: {cpu: {preset: cpu}}\nevals: [traj, mesh]\n")
    before = load()
    r = sweep(spec, work / "long-out", "--max-parallel", "1")
    md = (work / "long-out" / "summary.md").read_text()
    return {"load_before": before, "load_after": load(), "wall_s": r["wall_s"], "cells_s_sum": r["cells_s_sum"],
            "exit": r["exit"], "table": r["summary"]["table"], "average": r["summary"]["average"],
            "failed": [c for c in r["summary"]["cells"] if c["status"] != "ok"], "summary_md": md}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny cells (12 frames 64x48): checks the script only")
    ap.add_argument("--long", action="store_true",
                    help="also the default synthetic scene + 7-Scenes 0:300 x 3 seeds (about 15 min at 1 thread)")
    ap.add_argument("--rounds", type=int, default=2,
                    help="overhead rounds (2), alternating the order sequential / sweeps to cancel load drift")
    ap.add_argument("--no-overhead", action="store_true", help="skip the overhead measurement")
    ap.add_argument("--json", default=None,
                    help="write the results here (benchmarks/results/sweep_long.json with --long, else "
                         "benchmarks/results/sweep_overhead.json)")
    args = ap.parse_args()
    if args.json is None:
        args.json = str(result_path("sweep_long" if args.long else "sweep_overhead"))
    meta = run_metadata("sweep")
    res: dict = {}
    work = Path(tempfile.mkdtemp(prefix="bench_sweep_"))
    try:
        if not args.no_overhead:
            res["overhead"] = overhead(work, args.quick, args.rounds,
                                       Path(args.json + ".partial") if args.json else None)
        if args.long:
            res["long"] = long_sweep(work)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(write_result(args.json, meta, res), indent=2))


if __name__ == "__main__":
    main()
