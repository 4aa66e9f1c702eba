"""``slc2 pgo``: optimise a g2o pose graph from the command line."""

from __future__ import annotations

import json
import os


def register(sub) -> None:
    p = sub.add_parser("pgo", help="optimise an SE(3) pose graph read from a g2o file")
    p.add_argument("input", metavar="IN.g2o", help="g2o file (VERTEX_SE3:QUAT, EDGE_SE3:QUAT, FIX)")
    p.add_argument("--backend", choices=["ceres", "torch", "pypose"], default=None,
                   help="optimiser (default: ceres where built, else torch)")
    p.add_argument("--out", metavar="OUT.g2o", default=None, help="write the optimised graph here")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.add_argument("--max-iters", type=int, default=100, help="most Levenberg-Marquardt iterations (default 100)")
    p.add_argument("--robust", choices=["huber", "cauchy"], default=None, help="robust loss on loop edges")
    p.add_argument("--robust-scale", type=float, default=1.0, help="scale of the robust loss (default 1)")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..cli import CLIError
    from .checks import check_out_file

    if not os.path.isfile(args.input):
        raise CLIError(f"input file not found: {args.input}")
    if args.max_iters < 0:
        raise CLIError(f"--max-iters must be >= 0, got {args.max_iters}")
    if not args.robust_scale > 0:
        raise CLIError(f"--robust-scale must be > 0, got {args.robust_scale}")
    # Checked before solving: a large graph should not be optimised only to fail on the write.
    check_out_file(args.out, "--out")

    from ..data.g2o import G2OFormatError
    from ..ops.posegraph import PoseGraph, optimize

    try:
        graph = PoseGraph.from_g2o(args.input)
        result = optimize(graph, backend=args.backend, max_iters=args.max_iters, robust=args.robust,
                          robust_scale=args.robust_scale)
    except (G2OFormatError, ValueError, OSError, RuntimeError) as exc:
        raise CLIError(str(exc)) from None
    if args.out:
        graph.with_poses(result.poses).to_g2o(args.out)
    out = {
        "backend": result.backend,
        "nodes": graph.num_nodes,
        "edges": graph.num_edges,
        "initial_cost": result.initial_cost,
        "final_cost": result.final_cost,
        "iterations": result.iterations,
        "seconds": result.seconds,
        "termination": result.termination,
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(
            f"{args.input}: {out['nodes']} nodes, {out['edges']} edges; {out['backend']}: cost "
            f"{out['initial_cost']:.6g} -> {out['final_cost']:.6g} in {out['iterations']} iterations, "
            f"{out['seconds']:.3f} s ({out['termination']})"
        )
        if args.out:
            print(f"wrote {args.out}")
    return 0
