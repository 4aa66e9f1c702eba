"""What loop closure did in finished runs, against the same runs without it (issue 27): ATE and the error at the
scenario's revisits with and without loops, and per accepted loop its kind (a revisit after the camera has left,
or a neighbour of the last place frame), its edge's error against the ground truth, the correction it made and
that correction's size against the edge's uncertainty (``icp_correction_chi2``), and whether it is false (GT
relative pose beyond 1 m or 35 deg). Ground truth is read here, after the runs.

A run with ``loop.correct: trajectory`` carries its own "without": its map frame (``trajectory_map.txt``, or
``trajectory.txt`` itself when it closed no loop) is the tracking of the same run with ``--no-loop``, bit for bit
(tests/test_loop_e2e.py). A run with ``correct: map`` needs ``RUN:WITHOUT_RUN``. ``--mesh-iters N`` also compares
meshes where the dataset has a GT mesh, on each sequence's first run (two refits of a long run take minutes): the
run's map refitted from scratch for N iterations at the world poses and, the same way, at the map-frame poses
(the same fit, so only the poses differ), beside the online map's.

Usage::

    python benchmarks/loop_payoff.py --sequence NAME=DATASET RUN[:WITHOUT] [RUN ...] [--sequence ...]
        [--mesh-iters N] [--json PATH (benchmarks/results/loop_payoff.json)]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import result_path, run_metadata, write_result  # noqa: E402
from bench_drift import drift_metrics  # noqa: E402
from loop_diagnostics import _trajectory  # noqa: E402

#: A loop whose frames are at least this many frames apart is counted as a revisit (the multi-room scenario's
#: first revisit group starts at 325 frames; neighbours of the last place frame are 30-75 frames apart).
REVISIT_LAG = 300


def loop_rows(dataset: Path, run: Path) -> list[dict]:
    """One row per accepted loop of ``run``."""
    from slc2.data import open_dataset
    from slc2.geometry.se3 import invert_pose, rotation_angle_deg

    gt = open_dataset(dataset, check="exists").poses()
    recs = json.loads((run / "loops.json").read_text())["loops"]
    rows = []
    for r in recs:
        if not r.get("accepted"):
            continue
        q, p = r["query_frame"], r["place_frame"]
        rel = invert_pose(gt[p]) @ gt[q]
        row = {"query": q, "place": p, "lag": q - p, "kind": "revisit" if q - p >= REVISIT_LAG else "neighbour",
               "travel_m": r.get("travel_m"), "gt_m": float(np.linalg.norm(rel[:3, 3])),
               "gt_deg": float(rotation_angle_deg(rel[:3, :3])), "correction_m": r["icp_correction_m"],
               "correction_deg": r["icp_correction_deg"], "chi2": r.get("icp_correction_chi2"),
               "icp_ms": r["icp_ms"], "pgo_update_ms": r["pgo_update_ms"], "ba_ms": r["ba_ms"]}
        row["false"] = row["gt_m"] > 1.0 or row["gt_deg"] > 35.0
        if "icp_transform" in r:
            err = invert_pose(rel) @ np.asarray(r["icp_transform"])
            row["edge_error_m"] = float(np.linalg.norm(err[:3, 3]))
            row["edge_error_deg"] = float(rotation_angle_deg(err[:3, :3]))
        rows.append(row)
    return rows


def payoff(dataset: Path, with_loops: Path, without: Path | None) -> dict:
    a = drift_metrics(_trajectory(with_loops), dataset)
    if without is None:
        without = with_loops / "trajectory_map.txt"
        if not without.is_file():
            import yaml

            correct = (yaml.safe_load((with_loops / "config.yaml").read_text()).get("loop") or {}).get("correct")
            if correct != "trajectory":
                raise SystemExit(f"loop_payoff: {with_loops} ran loop.correct: {correct}: give RUN:WITHOUT_RUN")
            without = with_loops / "trajectory.txt"  # closed no loop: its trajectory is the map frame's
    b = drift_metrics(_trajectory(without), dataset)
    rows = loop_rows(dataset, with_loops)
    summary = json.loads((with_loops / "loops.json").read_text())["summary"]
    return {"dataset": str(dataset), "with": str(with_loops), "without": str(without),
            "ate_cm": {"with": a["ate_cm"], "without": b["ate_cm"], "ratio": a["ate_cm"] / b["ate_cm"]},
            "revisits_cm": {"with": [g["error_cm"] for g in a.get("revisits", [])],
                            "without": [g["error_cm"] for g in b.get("revisits", [])]},
            "loops": {"accepted": len(rows), "revisits": sum(r["kind"] == "revisit" for r in rows),
                      "neighbours": sum(r["kind"] == "neighbour" for r in rows),
                      "false": sum(r["false"] for r in rows)},
            "timing": summary, "rows": rows}


def mesh_payoff(run: Path, iters: int) -> dict:
    """Mesh accuracy / completion of the online map and of the map refitted (``SLAM.refit``, ``iters``
    iterations) at the map-frame and at the world poses."""
    import tempfile
    import time

    from slc2.app.pipeline import load_run, mesh_metrics, run_mesh
    from slc2.model.mesh import write_ply

    slam, ds = load_run(run)
    ids, out = slam.frame_ids, {}
    fits = {"online": lambda: (slam.field, slam.kf_poses),
            "refit_map": lambda: (slam.refit(iters, world=False), slam.kf_poses),
            "refit_world": lambda: (slam.refit(iters, world=True), slam.world_kf_poses())}
    with tempfile.TemporaryDirectory() as tmp:
        for name, fit in fits.items():
            t0 = time.perf_counter()
            field, kf = fit()
            t1 = time.perf_counter()
            path = Path(tmp) / f"{name}.ply"
            write_ply(path, run_mesh(slam, field, kf.double().numpy(), slam.cfg))
            first = slam.poses()[0] if name == "refit_world" else slam.map_poses()[0]
            m = mesh_metrics(ds, ids, first, path)
            out[name] = {**m, "fit_s": t1 - t0}
            print(f"  mesh {name:12s} accuracy {m['accuracy_cm']:.2f} cm, completion {m['completion_cm']:.2f} cm, "
                  f"ratio {m['completion_ratio_pct']:.1f} % (fit {t1 - t0:.0f} s)", flush=True)
    out["iters"] = iters
    return out


def summarise(rows: list[dict]) -> dict:
    """One sequence's runs: mean ATE with and without, their ratio, every run lower, loops and timings."""
    w = np.array([r["ate_cm"]["with"] for r in rows])
    wo = np.array([r["ate_cm"]["without"] for r in rows])
    loops = [x for r in rows for x in r["rows"]]

    def mean(key):
        v = [r["timing"].get(key) for r in rows if r["timing"].get(key) is not None]
        return float(np.mean(v)) if v else None

    out = {"runs": len(rows), "ate_with_cm": w.tolist(), "ate_without_cm": wo.tolist(),
           "ate_with_mean_cm": float(w.mean()), "ate_without_mean_cm": float(wo.mean()),
           "ratio_of_means": float(w.mean() / wo.mean()), "every_run_lower": bool((w < wo).all()),
           "loops_accepted": int(sum(r["loops"]["accepted"] for r in rows)),
           "revisit_loops": int(sum(r["loops"]["revisits"] for r in rows)),
           "false_loops": int(sum(r["loops"]["false"] for r in rows)),
           "detect_ms_per_query": mean("detect_ms_per_query"), "detect_ms_max": mean("detect_ms_max"),
           "pgo_update_ms_per_loop": mean("pgo_update_ms_per_loop"), "icp_ms_per_loop": mean("icp_ms_per_loop"),
           "ba_ms_per_loop": mean("ba_ms_per_loop"),
           "correction_chi2_median": float(np.median([x["chi2"] for x in loops])) if loops else None,
           "edge_error_cm_median": float(100 * np.median([x["edge_error_m"] for x in loops if "edge_error_m" in x]))
           if any("edge_error_m" in x for x in loops) else None}
    meshes = [r["mesh"] for r in rows if "mesh" in r]
    if meshes:
        out["mesh"] = {k: {"accuracy_cm": float(np.mean([m[k]["accuracy_cm"] for m in meshes])),
                           "completion_cm": float(np.mean([m[k]["completion_cm"] for m in meshes])),
                           "completion_ratio_pct": float(np.mean([m[k]["completion_ratio_pct"] for m in meshes]))}
                       for k in ("online", "refit_map", "refit_world")}
    return out


def print_run(out: dict) -> None:
    a = out["ate_cm"]
    print(f"{out['with']}: ATE {a['with']:.2f} cm with loops, {a['without']:.2f} cm without ({a['ratio']:.3f}x); "
          f"revisit errors {' / '.join(f'{x:.1f}' for x in out['revisits_cm']['with'])} vs "
          f"{' / '.join(f'{x:.1f}' for x in out['revisits_cm']['without'])} cm; loops {out['loops']}", flush=True)
    for r in out["rows"]:
        edge = f" edge err {100 * r['edge_error_m']:.1f} cm {r['edge_error_deg']:.1f} deg" if "edge_error_m" in r else ""
        chi2 = f" chi2 {r['chi2']:.0f}" if r.get("chi2") is not None else ""
        print(f"  {r['query']:5d} -> {r['place']:5d} {r['kind']:9s} GT {r['gt_m']:.2f} m {r['gt_deg']:4.1f} deg, "
              f"correction {100 * r['correction_m']:.1f} cm {r['correction_deg']:.1f} deg{chi2}{edge}"
              f"{'  FALSE' if r['false'] else ''}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sequence", nargs="+", action="append", required=True, metavar="NAME=DATASET RUN[:WITHOUT]",
                    help="a sequence and its finished runs (one per SLAM seed)")
    ap.add_argument("--mesh-iters", type=int, default=0,
                    help="also compare meshes refitted for this many iterations (each sequence's first run)")
    ap.add_argument("--json", type=Path, default=result_path("loop_payoff"))
    args = ap.parse_args(argv)
    meta = run_metadata("loop_payoff")
    results, summary = {}, {}
    for seq in args.sequence:
        name, _, data = seq[0].partition("=")
        rows = []
        for k, spec in enumerate(seq[1:]):
            run, _, without = spec.partition(":")
            out = payoff(Path(data), Path(run), Path(without) if without else None)
            print_run(out)
            if args.mesh_iters and k == 0 and open_gt_mesh(Path(data)):
                out["mesh"] = mesh_payoff(Path(run), args.mesh_iters)
            rows.append(out)
        results[name], summary[name] = rows, summarise(rows)
        s = summary[name]
        print(f"{name}: ATE {s['ate_with_mean_cm']:.2f} vs {s['ate_without_mean_cm']:.2f} cm "
              f"({s['ratio_of_means']:.3f}x, every run lower: {s['every_run_lower']}), {s['loops_accepted']} loops, "
              f"{s['false_loops']} false", flush=True)
    write_result(args.json, meta, {"summary": summary, "results": results})
    return 0


def open_gt_mesh(dataset: Path) -> bool:
    from slc2.data import open_dataset

    mp = open_dataset(dataset, check="exists").info.mesh_path
    return mp is not None and Path(mp).is_file()


if __name__ == "__main__":
    sys.exit(main())
