"""``slc2 sweep``: run a grid of datasets x seeds x configs on Ray and summarise it (mean +- std)."""

from __future__ import annotations

import sys


def register(sub) -> None:
    p = sub.add_parser(
        "sweep",
        help="run datasets x seeds x configs on Ray; mean +- std tables",
        description="Run every cell (dataset x seed x config) of SPEC as one Ray task: `slc2 run` (and the "
        "SPEC's evaluations) into OUT/<dataset>/<config>/seed-<n>/ with its stdout.txt, stderr.txt and "
        "status.json. A failed cell is recorded and the others go on. At the end, OUT/summary.json and "
        "OUT/summary.md hold mean +- sample std (ddof=1) and n over seeds per dataset and config, and the "
        "average over datasets. Local Ray by default; a cluster with --address (every node must see the "
        "datasets at the same path). Needs Ray: pip install 'slc2[sweep]'. Exit status 1 when a cell failed.",
    )
    p.add_argument("spec", metavar="SPEC.yaml",
                   help="datasets (paths relative to the SPEC's folder, or {path, name, frames, kind, seeds}), "
                   "seeds, configs {name: {preset, no_loop, align_first_gt, skip_bad_frames, <config keys>}}, "
                   "evals (traj, mesh, loops)")
    p.add_argument("--out", default="out/sweep", help="sweep folder (out/sweep); must hold no earlier sweep "
                   "unless --resume or --summary")
    p.add_argument("--address", default=None,
                   help="Ray cluster to join (e.g. HEAD:6379 after `ray start --head`, or 'auto'); default: a "
                   "local Ray started for this sweep")
    p.add_argument("--max-parallel", type=int, default=0,
                   help="at most N cells at once (0: as many as the Ray resources allow)")
    p.add_argument("--resume", action="store_true",
                   help="run only the cells of --out without a complete 'ok' result (failed ones again) or whose "
                   "SPEC entry changed since")
    p.add_argument("--summary", action="store_true",
                   help="only (re)write summary.json and summary.md from the cells in --out (no Ray needed)")
    p.add_argument("--num-cpus", type=int, default=0,
                   help="CPUs of the local Ray (0: all cores); not with --address")
    p.add_argument("--cpus-per-cell", type=int, default=1,
                   help="CPUs each cell declares to Ray and its torch/OpenMP thread count (1)")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"],
                   help="device of every cell (cpu); cuda declares --gpus-per-cell GPUs per cell")
    p.add_argument("--gpus-per-cell", type=float, default=1.0,
                   help="GPUs each cell declares with --device cuda, may be fractional (1)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def _check(args) -> None:
    from . import CLIError
    from .checks import check_range

    check_range("--max-parallel", args.max_parallel, 0)
    check_range("--num-cpus", args.num_cpus, 0)
    check_range("--cpus-per-cell", args.cpus_per_cell, 1)
    check_range("--gpus-per-cell", args.gpus_per_cell, 0, low_open=True)
    if args.address and args.num_cpus:
        raise CLIError("--num-cpus: only for the local Ray (a cluster's CPUs are set by `ray start`)")
    if args.summary and args.resume:
        raise CLIError("--summary: not with --resume (--summary runs nothing)")


def run(args) -> int:
    from pathlib import Path

    from . import CLIError
    from ..app.sweep.spec import SpecError, load_spec

    _check(args)
    try:
        spec = load_spec(args.spec)
    except SpecError as exc:
        raise CLIError(str(exc)) from None
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CLIError(f"--out: {out} is a file, not a folder")
    from ..app.sweep.engine import INSTALL_HINT, SweepError, SweepOptions, collect, run_sweep, write_summary

    if args.summary:
        if not out.is_dir():
            raise CLIError(f"--out: {out}: no sweep folder to summarise")
        summary = write_summary(spec, str(out))
        return _report(summary, out, args.quiet)
    if not args.resume and out.is_dir() and any(r["status"] != "missing" for r in collect(spec, str(out))):
        raise CLIError(f"--out: {out} holds cells of an earlier sweep (use --resume, --summary or another --out)")
    try:
        import ray  # noqa: F401
    except ImportError:
        raise CLIError(INSTALL_HINT) from None
    from .checks import check_out_dir

    check_out_dir(str(out), "--out", reuse=True)
    if args.device == "cuda" and not args.address:
        import torch

        if not torch.cuda.is_available():
            raise CLIError("--device cuda: no CUDA device is available to torch")
    opts = SweepOptions(out=str(out), address=args.address, max_parallel=args.max_parallel, resume=args.resume,
                        quiet=args.quiet, num_cpus=args.num_cpus, cpus_per_cell=args.cpus_per_cell,
                        device=args.device, gpus_per_cell=args.gpus_per_cell)
    try:
        summary = run_sweep(spec, opts)
    except SweepError as exc:
        raise CLIError(str(exc)) from None
    return _report(summary, out, args.quiet)


def _report(summary: dict, out, quiet: bool) -> int:
    cells = summary["cells"]
    ok = sum(r["status"] == "ok" for r in cells)
    failed = sum(r["status"] == "failed" for r in cells)
    missing = len(cells) - ok - failed
    line = f"{ok} of {len(cells)} cells ok, {failed} failed" + (f", {missing} not run" if missing else "")
    print(f"{line}; summary in {out}/summary.md", file=sys.stderr if quiet else sys.stdout)
    return 1 if failed else 0
