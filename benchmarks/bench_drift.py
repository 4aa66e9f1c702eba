"""Does the world drift? Tracking error at short lags and at the revisits of the benchmark scenarios, for the
SLAM without loop closure and for Open3D's frame-to-model baseline, in one run.

For each scenario (``slc2 synth --scenario NAME``, generated into ``--work`` when missing; world seed 0):
``slc2 run --preset cpu --no-loop --align-first-gt --seed S`` for each SLAM seed, and Open3D's frame-to-model
SLAM (``benchmarks/open3d_f2m.py``; deterministic, so once) at the scene's full size and at the SLAM's input
width. ``--align-first-gt`` gives the runs the scene's bounds (the unbounded case is the loop-closure
issue's); no run reads any other GT.

Per run: ATE (RMSE, max; SE(3)-aligned), RPE (RMS translation of the relative-pose error of all pairs
``(k, k + lag)``) at lags 5, 30, 300, and the error at the revisits: the relative-pose error of every pair of
``revisits.json`` (GT overlap >= 0.3, > 300 frames apart), grouped by lag (a new group where the lags jump by
> 100 frames). A scenario is a drift benchmark when, for both systems, the error at its longest revisit lag is
>= 3x RPE_5 and the no-loop ATE is >= 3 cm (``summary.SCENARIO.drift_benchmark``).

Runs already in ``--work`` with the same command are read back, not rerun, so a benchmark can be finished in
parts (``--seeds 0``, then ``--seeds 1 2``); the JSON always covers every run found for the seeds asked.

    PYTHONPATH=python python benchmarks/bench_drift.py [--scenarios multiroom multiroom-twin] [--seeds 0 1 2]
        [--work /tmp/slc2-drift] [--frames N] [--no-open3d] [--json benchmarks/results/bench_drift.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import result_path, run_metadata, write_result  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LAGS = (5, 30, 300)


def _log(msg: str) -> None:
    print(f"bench_drift: {msg}", file=sys.stderr, flush=True)


def make_scene(name: str, work: Path, frames: int | None) -> Path:
    out = work / (name if frames is None else f"{name}-{frames}")
    if not (out / "scene.json").is_file():
        cmd = [sys.executable, "-m", "slc2", "synth", "--scenario", name, "--out", str(out), "--force", "--quiet"]
        if frames is not None:
            cmd += ["--frames", str(frames)]
        _log(f"generating {out} ...")
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True)
        _log(f"generated in {time.perf_counter() - t0:.0f} s")
    return out


def revisit_groups(pairs: list, gap: int = 100) -> list[list]:
    """``pairs [[i, j, overlap], ...]`` split into groups of similar lag ``j - i`` (sorted by lag; a new group
    where consecutive lags differ by more than ``gap`` frames)."""
    pairs = sorted(pairs, key=lambda p: p[1] - p[0])
    groups: list[list] = []
    for p in pairs:
        if groups and (p[1] - p[0]) - (groups[-1][-1][1] - groups[-1][-1][0]) <= gap:
            groups[-1].append(p)
        else:
            groups.append([p])
    return groups


def drift_metrics(est_poses: np.ndarray, data: Path) -> dict:
    """ATE, RPE at :data:`LAGS` and the error at each revisit group of ``est_poses [N, 4, 4]`` (frame k =
    dataset frame k) against the dataset's GT."""
    from slc2.data import open_dataset
    from slc2.data.trajectory import Trajectory
    from slc2.eval.trajectory import evaluate_trajectory, relative_pose_errors

    ds = open_dataset(data, check="exists")
    gt = ds.poses()[: len(est_poses)]
    stamps = ds.timestamps()[: len(est_poses)]
    ev = evaluate_trajectory(Trajectory(stamps, est_poses), Trajectory(stamps, gt))
    if len(ev.est_aligned) != len(est_poses):
        raise SystemExit(f"bench_drift: {data}: {len(est_poses) - len(ev.est_aligned)} frames did not associate")
    est, ref = ev.est_aligned, ev.gt
    out = {"frames": len(est), "ate_cm": 100 * ev.result.ate_rmse_m, "ate_max_cm": 100 * ev.result.ate_max_m}
    for lag in LAGS:
        if lag < len(est):
            k = np.arange(len(est) - lag)
            t, _ = relative_pose_errors(est, ref, np.stack([k, k + lag], 1))
            out[f"rpe_{lag}_cm"] = 100 * float(np.sqrt(np.mean(t ** 2)))
    if not (data / "revisits.json").is_file():  # not a scenario of slc2 synth (7-Scenes): no revisit groups
        return out
    rev = json.loads((data / "revisits.json").read_text())["pairs"]
    rev = [p for p in rev if p[1] < len(est)]
    groups = []
    for g in revisit_groups(rev):
        ij = np.array([[p[0], p[1]] for p in g])
        t, r = relative_pose_errors(est, ref, ij)
        lags = ij[:, 1] - ij[:, 0]
        groups.append({"pairs": len(g), "lag_min": int(lags.min()), "lag_median": int(np.median(lags)),
                       "lag_max": int(lags.max()), "error_cm": 100 * float(np.sqrt(np.mean(t ** 2))),
                       "error_deg": float(np.sqrt(np.mean(r ** 2)))})
    out["revisits"] = groups
    return out


def _run_cached(out: Path, cmd: list[str], label: str, record) -> dict:
    """``cmd``'s record (``{"argv", **record(stdout)}``), read back from ``out/bench_drift_run.json`` when an
    earlier run had the same command, else from running it now."""
    f = out / "bench_drift_run.json"
    if f.is_file():
        rec = json.loads(f.read_text())
        if rec.get("argv") == cmd[1:]:
            return rec
    _log(f"{label} ...")
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"bench_drift: {' '.join(cmd)} failed:\n{r.stderr[-2000:]}")
    rec = {"argv": cmd[1:], **record(r.stdout)}
    f.write_text(json.dumps(rec, indent=1) + "\n")
    return rec


def run_slam(data: Path, seed: int, work: Path, frames: int | None) -> dict:
    from slc2.data.trajectory import read_tum

    out = work / f"{data.name}-slam-s{seed}"
    cmd = [sys.executable, "-m", "slc2", "run", str(data), "--preset", "cpu", "--no-loop", "--align-first-gt",
           "--seed", str(seed), "--out", str(out), "--overwrite", "--quiet", "--no-mesh", "--no-report"]
    def record(_stdout: str) -> dict:
        run = json.loads((out / "run.json").read_text())
        return {k: run[k] for k in ("fps", "seconds", "peak_rss_mb", "threads")}

    rec = _run_cached(out, cmd, f"slam {data.name} seed {seed}", record)
    traj = read_tum(out / "trajectory.txt")
    res = {**drift_metrics(traj.poses, data), "seed": seed, "command": " ".join(cmd[1:]),
           **{k: rec[k] for k in ("fps", "seconds", "peak_rss_mb", "threads")}}
    _log(f"slam {data.name} seed {seed}: ATE {res['ate_cm']:.2f} cm, RPE_5 {res['rpe_5_cm']:.2f}, "
         f"revisits {[round(g['error_cm'], 2) for g in res['revisits']]} cm")
    return res


def run_open3d(data: Path, width: int, work: Path) -> dict:
    from slc2.data.trajectory import read_tum

    out = work / f"{data.name}-open3d-w{width}"
    out.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, str(ROOT / "benchmarks" / "open3d_f2m.py"), str(data), "--width", str(width),
           "--trajectory", str(out / "trajectory.txt")]
    rec = _run_cached(out, cmd, f"open3d {data.name} width {width}",
                      lambda stdout: json.loads(stdout.strip().splitlines()[-1]))
    traj = read_tum(out / "trajectory.txt")
    res = {**drift_metrics(traj.poses, data), "width": width, "command": " ".join(cmd[1:]),
           **{k: rec[k] for k in ("fps", "seconds", "peak_rss_mb", "tracking_failures", "size")}}
    _log(f"open3d {data.name} {res['size'][0]}x{res['size'][1]}: ATE {res['ate_cm']:.2f} cm, "
         f"RPE_5 {res['rpe_5_cm']:.2f}, revisits {[round(g['error_cm'], 2) for g in res['revisits']]} cm")
    return res


def _stat(vals: list[float]) -> dict:
    return {"mean": round(statistics.fmean(vals), 3), "min": round(min(vals), 3), "max": round(max(vals), 3),
            "n": len(vals)}


def is_drift_benchmark(run: dict) -> bool:
    """The scenario's criterion for one system: error at the longest revisit lag >= 3x RPE_5, ATE >= 3 cm."""
    if not run["revisits"]:
        return False
    return run["revisits"][-1]["error_cm"] >= 3 * run["rpe_5_cm"] and run["ate_cm"] >= 3.0


def summarise(slam: list[dict], o3d: list[dict]) -> dict:
    keys = ["ate_cm", "ate_max_cm", *[f"rpe_{lag}_cm" for lag in LAGS if f"rpe_{lag}_cm" in slam[0]]]
    s = {"slam": {k: _stat([r[k] for r in slam]) for k in keys}}
    s["slam"]["revisit_error_cm"] = [_stat([r["revisits"][g]["error_cm"] for r in slam])
                                     for g in range(len(slam[0]["revisits"]))]
    s["slam"]["revisit_lag_median"] = [g["lag_median"] for g in slam[0]["revisits"]]
    s["slam"]["fps"] = _stat([r["fps"] for r in slam])
    s["slam"]["seeds"] = [r["seed"] for r in slam]
    s["slam"]["drift_benchmark_seeds"] = [is_drift_benchmark(r) for r in slam]
    for r in o3d:
        s[f"open3d_w{r['width']}"] = {**{k: round(r[k], 3) for k in keys},
                                      "revisit_error_cm": [round(g["error_cm"], 3) for g in r["revisits"]],
                                      "drift_benchmark": is_drift_benchmark(r), "fps": round(r["fps"], 2)}
    s["drift_benchmark"] = all(s["slam"]["drift_benchmark_seeds"]) and all(
        s[f"open3d_w{r['width']}"]["drift_benchmark"] for r in o3d)
    return s


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", nargs="+", default=["multiroom", "multiroom-twin"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="SLAM seeds (default 0 1 2)")
    ap.add_argument("--work", default="/tmp/slc2-drift", help="scenes and runs (kept for reuse)")
    ap.add_argument("--frames", type=int, default=None, help="only the tour's first N frames (a smoke run)")
    ap.add_argument("--widths", nargs="+", type=int, default=[320, 160],
                    help="Open3D input widths (default 320 = the scene's size, 160 = the SLAM's input)")
    ap.add_argument("--no-open3d", action="store_true")
    ap.add_argument("--json", default=str(result_path("bench_drift")))
    args = ap.parse_args(argv)
    meta = run_metadata("bench_drift")
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    results, summary = {}, {}
    for name in args.scenarios:
        data = make_scene(name, work, args.frames)
        slam = [run_slam(data, s, work, args.frames) for s in args.seeds]
        o3d = [] if args.no_open3d else [run_open3d(data, w, work) for w in args.widths]
        results[name] = {"data": str(data), "slam": slam, "open3d": o3d}
        summary[name] = summarise(slam, o3d)
        _log(f"{name}: drift benchmark: {summary[name]['drift_benchmark']}")
    write_result(args.json, meta, {"summary": summary, "results": results})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
