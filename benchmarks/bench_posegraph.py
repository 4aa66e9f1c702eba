"""Pose-graph optimisation speed and agreement: ceres vs the torch fallback vs PyPose, and vs GTSAM, in one process.

Every backend on smallGrid3D, parking-garage and sphere2500 and the 2-D MIT, CSAIL and city10000 from
``../shared/data/posegraph`` (PyPose only on smallGrid3D, where its dense Jacobian is affordable, see
``slc2.ops.posegraph.pypose_memory_mb``), from the files' initial values, first pose fixed, the same tolerances
for all. Also Ceres with auto-diff Jacobians (``ceres_autodiff``), to compare against the analytic default.
Times are the median wall time of ``optimize`` (set-up included) over the repeats; ``solver_seconds`` is the
backend's own time, ``cpu_seconds`` the process CPU time.

``vs_gtsam`` (where the benchmark-only extra is installed: ``pip install .[bench]``): GTSAM 4.3's
Levenberg-Marquardt (default parameters, at most 100 iterations, the factors of ``gtsam.readG2o``, first pose
fixed by a prior of sigma 1e-6) against the default backend on the same graphs, the two run alternately
(back to back, so both see the same machine load), median of the repeats. GTSAM's time is that of building
its optimiser and ``optimize()``; slc2's that of ``optimize`` (validation included). Both solutions are scored
under slc2's cost (``slc2_cost``, ``gtsam_cost``); ``gtsam_error`` is GTSAM's own. slc2 uses its default
(chordal) start; ``slc2_no_init`` is the same solve from the file's poses, in the same alternation. Both GTSAM
and slc2 receive the file's poses.

    python benchmarks/bench_posegraph.py [--quick] [--json PATH (benchmarks/results/bench_posegraph.json)] [--data DIR] [--no-gtsam | --only-gtsam]
                                         [--gtsam-graphs A,B] [--initial-radius R]

``--quick``: one repeat per case (PyPose still runs once on smallGrid3D, ~1 minute). JSON::

    {"benchmark": "posegraph", "date", "commit", "command", "machine", "load_before", "config": {...},
     "cases": [{"graph", "nodes", "edges", "backend", "seconds", "solver_seconds", "cpu_seconds",
                "iterations", "initial_cost", "final_cost", "termination"} | {"graph", "backend", "skipped"}],
     "summary": {"ceres_vs_torch_speedup": torch / ceres seconds on parking-garage,
                 "ceres_vs_pypose_speedup": pypose / ceres seconds on smallGrid3D,
                 "parking_garage_seconds", "sphere2500_seconds": ceres,
                 "cost_agreement": max relative final-cost difference between backends on any graph,
                 "torch_fixed_overhead": {"first_call_s", "zero_iterations_s", "second_call_s", ...}: the
                     torch backend's first call on tinyGrid3D in a fresh process with torch preloaded,
                 "vs_gtsam": {graph: {"slc2_s", "gtsam_s", "slc2_cost", "gtsam_cost", "speedup",
                                      "slc2_iterations", "gtsam_iterations", "slc2_termination",
                                      "gtsam_error", "slc2_s_all", "gtsam_s_all", "slc2_cpu_s",
                                      "gtsam_cpu_s", "slc2_initialization",
                                      "slc2_no_init": {"seconds", "cost", "iterations"}}}}}
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import result_path, run_metadata, write_result  # noqa: E402

from slc2 import _backend  # noqa: E402
from slc2.ops.posegraph import PoseGraph, SolverOptions, optimize, pypose_memory_mb

GRAPHS = ("smallGrid3D", "parking-garage", "sphere2500", "MIT", "CSAIL", "city10000")
GTSAM_GRAPHS = ("parking-garage", "sphere2500", "MIT", "CSAIL", "city10000")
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


def gtsam_problem(gtsam, path: Path, graph: PoseGraph):
    """GTSAM's factor graph of ``path`` with the first pose fixed by a tight prior, and initial values (slc2's
    where the file has none: the chained odometry of an edges-only 2-D file)."""
    factors, initial = gtsam.readG2o(str(path), not graph.planar)
    first = int(graph.node_ids[0])
    values = gtsam.Values()
    for k, nid in enumerate(graph.node_ids.tolist()):
        if graph.planar:
            x, y, t = graph.poses[k]
            values.insert(nid, gtsam.Pose2(x, y, t))
        else:
            t, q = graph.poses[k, :3], graph.poses[k, 3:]
            values.insert(nid, gtsam.Pose3(gtsam.Rot3.Quaternion(q[3], q[0], q[1], q[2]), gtsam.Point3(*t)))
    if graph.planar:
        factors.add(gtsam.PriorFactorPose2(first, values.atPose2(first), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
    else:
        factors.add(gtsam.PriorFactorPose3(first, values.atPose3(first), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    return factors, values


def gtsam_poses(graph: PoseGraph, values):
    """slc2 pose array ``[N, 7]`` / ``[N, 3]`` of GTSAM values."""
    import numpy as np

    out = np.zeros_like(graph.poses)
    for k, nid in enumerate(graph.node_ids.tolist()):
        if graph.planar:
            p = values.atPose2(nid)
            out[k] = [p.x(), p.y(), p.theta()]
        else:
            p = values.atPose3(nid)
            q = p.rotation().toQuaternion()
            out[k, :3] = p.translation()
            out[k, 3:] = [q.x(), q.y(), q.z(), q.w()]
    return out


def run_gtsam(gtsam, factors, values):
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    t0 = time.perf_counter()
    opt = gtsam.LevenbergMarquardtOptimizer(factors, values, params)
    result = opt.optimize()
    return time.perf_counter() - t0, result, opt.iterations()


def vs_gtsam(data: Path, reps: int, opts: SolverOptions, graphs=GTSAM_GRAPHS) -> dict:
    """GTSAM and the default backend alternately on ``graphs`` (see the module docstring)."""
    import gtsam

    out = {}
    for gname in graphs:
        graph = PoseGraph.from_g2o(data / f"{gname}.g2o")
        factors, values = gtsam_problem(gtsam, data / f"{gname}.g2o", graph)
        gt_s, sl_s, gt_cpu, sl_cpu, raw_s = [], [], [], [], []
        # The same solve started from the file's poses (initialization "none"): the chordal start's lever,
        # measured in the same alternation.
        raw_opts = dataclasses.replace(opts, initialization="none")
        for _ in range(reps):
            c0 = time.process_time()
            t, result, gt_iters = run_gtsam(gtsam, factors, values)
            gt_cpu.append(time.process_time() - c0)
            gt_s.append(t)
            c0 = time.process_time()
            res = optimize(graph, options=opts)
            sl_cpu.append(time.process_time() - c0)
            sl_s.append(res.seconds)
            raw = optimize(graph, options=raw_opts)
            raw_s.append(raw.seconds)
        gt_cost = graph.cost(gtsam_poses(graph, result))
        entry = {
            "slc2_s": statistics.median(sl_s), "gtsam_s": statistics.median(gt_s),
            "slc2_cost": res.final_cost, "gtsam_cost": gt_cost,
            "speedup": statistics.median(gt_s) / statistics.median(sl_s),
            "slc2_backend": res.backend, "slc2_iterations": res.iterations, "gtsam_iterations": gt_iters,
            "slc2_termination": f"{res.termination}: {res.message}", "gtsam_error": factors.error(result),
            "slc2_s_all": sl_s, "gtsam_s_all": gt_s,
            # CPU time of the process: less disturbed than wall time when other jobs share the cores.
            "slc2_cpu_s": statistics.median(sl_cpu), "gtsam_cpu_s": statistics.median(gt_cpu),
            "slc2_initialization": res.initialization,
            "slc2_no_init": {"seconds": statistics.median(raw_s), "cost": raw.final_cost,
                             "iterations": raw.iterations, "initialization": raw.initialization},
        }
        log(f"vs gtsam {gname:15s} slc2 {entry['slc2_s']:7.3f} s (cpu {entry['slc2_cpu_s']:.3f}) {res.iterations:3d} it "
            f"cost {res.final_cost:.10g} | gtsam {entry['gtsam_s']:7.3f} s (cpu {entry['gtsam_cpu_s']:.3f}) "
            f"{gt_iters:3d} it cost {gt_cost:.10g} | slc2 from the file's poses {entry['slc2_no_init']['seconds']:.3f} s "
            f"{raw.iterations} it cost {raw.final_cost:.10g}")
        out[gname] = entry
    return out


_FIRST_CALL = """
import json, sys, time
import torch  # the SLAM has torch loaded: its import is not the pose graph's overhead
t0 = time.perf_counter()
from slc2.ops.posegraph import PoseGraph, optimize
g = PoseGraph.from_g2o(sys.argv[1])
t1 = time.perf_counter()
first = optimize(g, backend="torch")
t2 = time.perf_counter()
zero = optimize(g, backend="torch", max_iters=0)
t3 = time.perf_counter()
again = optimize(g, backend="torch")
t4 = time.perf_counter()
print(json.dumps({"import_and_read_s": t1 - t0, "first_call_s": t2 - t1, "zero_iterations_s": t3 - t2,
                  "second_call_s": t4 - t3, "iterations": first.iterations,
                  "scipy_imported": any(m.split(".")[0] == "scipy" for m in sys.modules)}))
"""


def torch_fixed_overhead(data: Path, reps: int) -> dict:
    """The torch backend's first call in a fresh process with torch already imported (what the SLAM pays at
    its first loop closure), on tinyGrid3D (9 nodes); medians over ``reps`` processes."""
    import subprocess

    runs = []
    for _ in range(reps):
        out = subprocess.run([sys.executable, "-c", _FIRST_CALL, str(data / "tinyGrid3D.g2o")], check=True,
                             capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT / "python")})
        runs.append(json.loads(out.stdout))
    keys = ("import_and_read_s", "first_call_s", "zero_iterations_s", "second_call_s")
    res = {k: statistics.median(r[k] for r in runs) for k in keys}
    res.update(iterations=runs[0]["iterations"], scipy_imported=runs[0]["scipy_imported"])
    log(f"torch fixed overhead (tinyGrid3D, torch preloaded): first call {res['first_call_s']:.3f} s, "
        f"0 iterations {res['zero_iterations_s']:.4f} s, second call {res['second_call_s']:.4f} s")
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="one repeat per case")
    ap.add_argument("--no-gtsam", action="store_true", help="skip the GTSAM comparison")
    ap.add_argument("--only-gtsam", action="store_true", help="only the GTSAM comparison")
    ap.add_argument("--gtsam-graphs", default=",".join(GTSAM_GRAPHS),
                    help="comma-separated graphs of the GTSAM comparison (e.g. torus3D, ~1 minute per run)")
    ap.add_argument("--initial-radius", type=float, default=None, help="slc2's initial trust-region radius")
    ap.add_argument("--json", metavar="PATH", default=result_path("bench_posegraph"),
                    help="write the results here, atomically (benchmarks/results/bench_posegraph.json)")
    ap.add_argument("--data", metavar="DIR", default=os.environ.get("SLC2_SHARED_DATA") and
                    str(Path(os.environ["SLC2_SHARED_DATA"]) / "posegraph") or str(ROOT.parent / "shared/data/posegraph"))
    args = ap.parse_args(argv)

    data = Path(args.data)
    if not data.is_dir():
        print(f"bench_posegraph: data folder not found: {data}", file=sys.stderr)
        return 2
    meta = run_metadata("posegraph")
    avail = _backend.available("posegraph")
    backends = [b for b in ("ceres", "ceres_autodiff", "torch", "pypose") if b.split("_")[0] in avail]
    reps = 1 if args.quick else 3
    opts = SolverOptions()
    if args.initial_radius is not None:
        opts.initial_trust_region_radius = args.initial_radius
    cases = []
    for gname in GRAPHS if not args.only_gtsam else ():
        graph = PoseGraph.from_g2o(data / f"{gname}.g2o")
        for b in backends:
            entry = {"graph": gname, "nodes": graph.num_nodes, "edges": graph.num_edges}
            need = pypose_memory_mb(graph.num_nodes, graph.num_edges, 1, graph.planar)
            if b == "pypose" and (need > opts.pypose_max_memory_mb or gname != "smallGrid3D"):
                entry.update(backend=b, skipped=f"dense Jacobian needs ~{need:.0f} MB" if gname == "smallGrid3D"
                             or need > opts.pypose_max_memory_mb else "dense Jacobian: minutes per solve")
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
    summary["torch_fixed_overhead"] = torch_fixed_overhead(data, reps)
    gtsam_available = importlib.util.find_spec("gtsam") is not None
    if not args.no_gtsam and gtsam_available:
        summary["vs_gtsam"] = vs_gtsam(data, reps, opts, [g for g in args.gtsam_graphs.split(",") if g])
    elif not args.no_gtsam:
        log("vs gtsam skipped: gtsam is not installed (pip install .[bench])")
    result = {
        "config": {
            "quick": args.quick,
            "repeats": reps,
            "tolerances": {k: getattr(opts, k) for k in ("function_tolerance", "gradient_tolerance", "parameter_tolerance")},
            "initial_trust_region_radius": opts.initial_trust_region_radius,
            "threads": os.cpu_count(),
            "available": avail,
        },
        "cases": cases,
        "summary": summary,
    }
    write_result(args.json, meta, result)
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
