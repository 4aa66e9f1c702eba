"""Pose-graph optimisation speed and agreement: ceres vs the torch fallback vs PyPose, in one process.

Every backend on smallGrid3D, parking-garage and sphere2500 from ``../shared/data/posegraph`` (PyPose only
where its dense Jacobian fits, see ``slc2.ops.posegraph.pypose_memory_mb``), from the files' initial values,
first pose fixed, the same tolerances for all. Also Ceres with auto-diff Jacobians (``ceres_autodiff``), to
compare against the analytic default. Times are the median wall time of ``optimize`` (set-up included) over
the repeats; ``solver_seconds`` is the backend's own time, ``cpu_seconds`` the process CPU time.

    python benchmarks/bench_posegraph.py [--quick] [--json PATH] [--data DIR]

``--quick``: one repeat per case (PyPose still runs once on smallGrid3D, ~1 minute). JSON::

    {"name": "posegraph", "config": {...},
     "cases": [{"graph", "nodes", "edges", "backend", "seconds", "solver_seconds", "cpu_seconds",
                "iterations", "initial_cost", "final_cost", "termination"} | {"graph", "backend", "skipped"}],
     "summary": {"ceres_vs_torch_speedup": torch / ceres seconds on parking-garage,
                 "ceres_vs_pypose_speedup": pypose / ceres seconds on smallGrid3D,
                 "parking_garage_seconds", "sphere2500_seconds": ceres,
                 "cost_agreement": max relative final-cost difference between backends on any graph}}
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

from slc2 import _backend
from slc2.ops.posegraph import PoseGraph, SolverOptions, optimize, pypose_memory_mb

GRAPHS = ("smallGrid3D", "parking-garage", "sphere2500")
ROOT = Path(__file__).resolve().parents[1]


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def run_case(graph: PoseGraph, backend: str, reps: int, opts: SolverOptions) -> dict:
    name = "ceres" if backend == "ceres_autodiff" else backend
    if backend == "ceres_autodiff":
        opts = SolverOptions(**{**opts.__dict__, "jacobian": "autodiff"})
    walls, solver, cpus, res = [], [], [], None
    for _ in range(reps):
        c0 = time.process_time()
        res = optimize(graph, backend=name, options=opts)
        cpus.append(time.process_time() - c0)
        walls.append(res.seconds)
        solver.append(res.solver_seconds)
    return {
        "backend": backend,
        "seconds": statistics.median(walls),
        "seconds_all": walls,
        "solver_seconds": statistics.median(solver),
        "cpu_seconds": statistics.median(cpus),
        "iterations": res.iterations,
        "initial_cost": res.initial_cost,
        "final_cost": res.final_cost,
        "termination": res.termination,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="one repeat per case")
    ap.add_argument("--json", metavar="PATH", help="write the results here (atomically)")
    ap.add_argument("--data", metavar="DIR", default=os.environ.get("SLC2_SHARED_DATA") and
                    str(Path(os.environ["SLC2_SHARED_DATA"]) / "posegraph") or str(ROOT.parent / "shared/data/posegraph"))
    args = ap.parse_args(argv)

    data = Path(args.data)
    if not data.is_dir():
        print(f"bench_posegraph: data folder not found: {data}", file=sys.stderr)
        return 2
    avail = _backend.available("posegraph")
    backends = [b for b in ("ceres", "ceres_autodiff", "torch", "pypose") if b.split("_")[0] in avail]
    reps = 1 if args.quick else 3
    opts = SolverOptions()
    cases = []
    for gname in GRAPHS:
        graph = PoseGraph.from_g2o(data / f"{gname}.g2o")
        for b in backends:
            entry = {"graph": gname, "nodes": graph.num_nodes, "edges": graph.num_edges}
            if b == "pypose" and pypose_memory_mb(graph.num_nodes, graph.num_edges) > opts.pypose_max_memory_mb:
                entry.update(backend=b, skipped=f"dense Jacobian needs ~{pypose_memory_mb(graph.num_nodes, graph.num_edges):.0f} MB")
                log(f"{gname:15s} {b:15s} skipped ({entry['skipped']})")
                cases.append(entry)
                continue
            entry.update(run_case(graph, b, 1 if b == "pypose" else reps, opts))
            log(f"{gname:15s} {b:15s} {entry['seconds']:8.3f} s  {entry['iterations']:3d} it  "
                f"cost {entry['initial_cost']:.6g} -> {entry['final_cost']:.9g}  {entry['termination']}")
            cases.append(entry)

    def get(graph, backend, key="seconds"):
        for c in cases:
            if c["graph"] == graph and c["backend"] == backend and key in c:
                return c[key]
        return None

    agreement = 0.0
    for gname in GRAPHS:
        costs = [c["final_cost"] for c in cases if c["graph"] == gname and "final_cost" in c]
        if len(costs) > 1:
            agreement = max(agreement, (max(costs) - min(costs)) / min(costs))

    def ratio(a, b):
        return a / b if a is not None and b else None

    summary = {
        "ceres_vs_torch_speedup": ratio(get("parking-garage", "torch"), get("parking-garage", "ceres")),
        "ceres_vs_pypose_speedup": ratio(get("smallGrid3D", "pypose"), get("smallGrid3D", "ceres")),
        "parking_garage_seconds": get("parking-garage", "ceres"),
        "sphere2500_seconds": get("sphere2500", "ceres"),
        "cost_agreement": agreement,
    }
    try:
        load = os.getloadavg()
    except OSError:
        load = None
    out = {
        "name": "posegraph",
        "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
        "config": {
            "quick": args.quick,
            "repeats": reps,
            "tolerances": {k: getattr(opts, k) for k in ("function_tolerance", "gradient_tolerance", "parameter_tolerance")},
            "threads": os.cpu_count(),
            "machine": platform.machine(),
            "cpu_count": os.cpu_count(),
            "load_average": load,
            "available": avail,
        },
        "cases": cases,
        "summary": summary,
    }
    text = json.dumps(out, indent=2)
    print(json.dumps(summary, indent=2))
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
        with os.fdopen(fd, "w") as fh:
            fh.write(text + "\n")
        os.replace(tmp, path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
