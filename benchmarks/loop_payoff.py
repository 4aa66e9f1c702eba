"""What loop closure did in a finished run, against the same run without it (issue 27): ATE and the error at the
scenario's revisits with and without loops, and per accepted loop its kind (a revisit after the camera has left,
or a neighbour of the last place frame), its edge's error against the ground truth, the correction it made and
that correction's size against the edge's uncertainty (``icp_correction_chi2``), and whether it is false (GT
relative pose beyond 1 m or 35 deg). Ground truth is read here, after the runs.

Usage::

    PYTHONPATH=python python benchmarks/loop_payoff.py DATASET --with RUN_DIR --without RUN_DIR [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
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


def payoff(dataset: Path, with_loops: Path, without: Path) -> dict:
    a = drift_metrics(_trajectory(with_loops), dataset)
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--with", dest="with_loops", type=Path, required=True, help="the run with loop closure")
    ap.add_argument("--without", type=Path, required=True, help="the same run with --no-loop")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    out = payoff(args.dataset, args.with_loops, args.without)
    if args.json:
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    a = out["ate_cm"]
    print(f"ATE {a['with']:.2f} cm with loops, {a['without']:.2f} cm without ({a['ratio']:.3f}x); revisit errors "
          f"{' / '.join(f'{x:.1f}' for x in out['revisits_cm']['with'])} vs "
          f"{' / '.join(f'{x:.1f}' for x in out['revisits_cm']['without'])} cm")
    print(f"loops: {out['loops']}")
    for r in out["rows"]:
        edge = f" edge err {100 * r['edge_error_m']:.1f} cm {r['edge_error_deg']:.1f} deg" if "edge_error_m" in r else ""
        chi2 = f" chi2 {r['chi2']:.0f}" if r.get("chi2") is not None else ""
        print(f"  {r['query']:5d} -> {r['place']:5d} {r['kind']:9s} GT {r['gt_m']:.2f} m {r['gt_deg']:4.1f} deg, "
              f"correction {100 * r['correction_m']:.1f} cm {r['correction_deg']:.1f} deg{chi2}{edge}"
              f"{'  FALSE' if r['false'] else ''}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
