"""``slc2 pgo``: optimise a g2o pose graph from the command line."""

from __future__ import annotations

import json
import math
import os
import sys


def register(sub) -> None:
    p = sub.add_parser("pgo", help="optimise an SE(3) or SE(2) pose graph read from a g2o file")
    p.add_argument("input", metavar="IN.g2o",
                   help="g2o file (VERTEX_SE3:QUAT, EDGE_SE3:QUAT, or VERTEX_SE2, EDGE_SE2; FIX); a 2-D file "
                        "without vertex lines starts from poses chained along its odometry edges")
    p.add_argument("--backend", choices=["ceres", "torch", "pypose"], default=None,
                   help="optimiser (default: ceres where built, else torch)")
    p.add_argument("--out", metavar="OUT.g2o", default=None, help="write the optimised graph here")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.add_argument("--max-iters", type=int, default=100, help="most Levenberg-Marquardt iterations (default 100)")
    p.add_argument("--robust", choices=["huber", "cauchy"], default=None, help="robust loss on loop edges")
    p.add_argument("--robust-scale", type=float, default=1.0, help="scale of the robust loss (default 1)")
    p.add_argument("--repair-information", action="store_true",
                   help="project indefinite information matrices to the nearest positive-definite ones "
                        "(eigenvalues clamped) instead of refusing the file; the count is reported")
    p.add_argument("--initial-radius", type=float, default=None, metavar="R",
                   help="initial trust-region radius (default 1e11, near Gauss-Newton; 1e4, Ceres' own default, "
                        "is safer from a poor initial guess)")
    p.add_argument("--init", choices=["auto", "chordal", "none"], default="auto",
                   help="start of the solve: chordal (rotations, then translations, by linear least squares; "
                        "fewer iterations and often a lower minimum from a drifted odometry start), none (the "
                        "file's poses), auto (default: chordal unless --robust is set and the graph has loop "
                        "edges)")
    p.add_argument("--pypose-max-memory-mb", type=float, default=None, metavar="MB",
                   help="refuse --backend pypose when its dense Jacobian needs more (default 2048)")
    p.add_argument("--verbose", action="store_true",
                   help="per-iteration progress and the solver's own messages on stderr")
    p.set_defaults(func=run)


def _options(args):
    from ..ops.posegraph import SolverOptions

    opts = SolverOptions(verbose=args.verbose, initialization=args.init)
    if args.initial_radius is not None:
        if not (math.isfinite(args.initial_radius) and args.initial_radius > 0):
            raise ValueError(f"--initial-radius must be finite and > 0, got {args.initial_radius}")
        opts.initial_trust_region_radius = args.initial_radius
    if args.pypose_max_memory_mb is not None:
        if not args.pypose_max_memory_mb > 0:
            raise ValueError(f"--pypose-max-memory-mb must be > 0, got {args.pypose_max_memory_mb}")
        opts.pypose_max_memory_mb = args.pypose_max_memory_mb
    return opts


def run(args) -> int:
    from . import CLIError
    from .checks import check_out_file

    if not os.path.isfile(args.input):
        raise CLIError(f"input file not found: {args.input}")
    if args.max_iters < 0:
        raise CLIError(f"--max-iters must be >= 0, got {args.max_iters}")
    if not args.robust_scale > 0:
        raise CLIError(f"--robust-scale must be > 0, got {args.robust_scale}")
    try:
        opts = _options(args)
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    # Checked before solving: a large graph should not be optimised only to fail on the write.
    check_out_file(args.out, "--out")

    from ..data.g2o import G2OFormatError, read_g2o
    from ..ops.posegraph import PoseGraph, optimize

    repaired = 0
    try:
        parsed = read_g2o(args.input)
        if parsed.chained:
            print(f"note: {args.input} has no vertex lines: initial poses chained along the edges between "
                  f"consecutive ids", file=sys.stderr)
        graph = PoseGraph.from_g2o_graph(parsed)
        if args.repair_information:
            graph, repaired = graph.repaired()
        result = optimize(graph, backend=args.backend, max_iters=args.max_iters, robust=args.robust,
                          robust_scale=args.robust_scale, options=opts)
    except (G2OFormatError, ValueError, OSError, RuntimeError) as exc:
        raise CLIError(str(exc)) from None
    if args.out:
        graph.with_poses(result.poses).to_g2o(args.out)
    out = {
        "backend": result.backend,
        "nodes": graph.num_nodes,
        "edges": graph.num_edges,
        "dimension": 2 if graph.planar else 3,
        "initial_cost": result.initial_cost,
        "final_cost": result.final_cost,
        "iterations": result.iterations,
        "initialization": result.initialization,
        "seconds": result.seconds,
        "termination": result.termination,
        "message": result.message,
        "initial_from_odometry": parsed.chained,
        "repaired_information": repaired,
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(
            f"{args.input}: {out['nodes']} nodes, {out['edges']} edges ({out['dimension']}-D); {out['backend']}: "
            f"cost {out['initial_cost']:.6g} -> {out['final_cost']:.6g} in {out['iterations']} iterations "
            f"({out['initialization']} start), "
            f"{out['seconds']:.3f} s ({out['termination']}: {out['message']})"
        )
        if repaired:
            print(f"repaired {repaired} indefinite information matrices")
        if args.out:
            print(f"wrote {args.out}")
    return 0
