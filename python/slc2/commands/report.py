"""``slc2 report``: one self-contained HTML page from a run folder."""

from __future__ import annotations

import sys
import time


def register(sub) -> None:
    p = sub.add_parser(
        "report",
        help="write a self-contained HTML report of a run folder",
        description="Build one HTML page from a folder written by `slc2 run`: the command and config, metrics "
        "(ATE, mesh, loops, semantics), timings per phase and fps, the trajectory plot, the loop table (when "
        "loops.json is present: query and place with thumbnails, result, overlap, descriptor distance, ICP "
        "correction; every other field behind a fold-out), rendered-vs-input colour/depth/semantics at a few "
        "keyframes (views.npz; with a depth scale bar and a legend of the semantic classes) and mesh previews. "
        "A run of one frame has no trajectory plots (they would be empty). Images are embedded as PNG data "
        "URIs; the page loads nothing from the network.",
    )
    p.add_argument("run_dir", metavar="RUN_DIR",
                   help="a folder written by `slc2 run`, or the --out folder of `slc2 sweep` (its summary table)")
    p.add_argument("--out", metavar="FILE.html", default=None, help="output file (default RUN_DIR/report.html)")
    p.add_argument("--quiet", action="store_true", help="print nothing on success")
    p.set_defaults(func=run)


def run(args) -> int:
    from pathlib import Path

    from . import CLIError
    from .checks import check_out_dir

    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        raise CLIError(f"{run_dir}: run folder not found")
    out = Path(args.out) if args.out else run_dir / "report.html"
    if out.is_dir():
        raise CLIError(f"--out: {out} is a folder, expected a file name such as report.html")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise CLIError(f"--out: folder {parent} does not exist")
    check_out_dir(str(parent), "--out", reuse=True)
    from ..app.run_folder import folder_state, resume_command

    state = folder_state(run_dir)
    if state.kind in ("unfinished", "outputs"):  # a stopped run: say what finishes it, not "not a run"
        what = f"stopped at frame {state.next_frame} of {state.total}" if state.kind == "unfinished" else \
            "stopped before its outputs were written"
        raise CLIError(f"{run_dir}: the run was {what}: `{resume_command(run_dir)}` finishes it (and its report)")
    t0 = time.perf_counter()
    path = make_report(run_dir, out)
    if not args.quiet:
        print(f"slc2 report: wrote {path} ({path.stat().st_size / 1e6:.2f} MB) in {time.perf_counter() - t0:.1f} s",
              file=sys.stderr)
    return 0


def make_report(run_dir, out=None):
    """:func:`slc2.app.report.build_report` with its errors as one CLI line."""
    from . import CLIError
    from ..app.report import ReportError, build_report

    try:
        return build_report(run_dir, out)
    except ReportError as exc:
        raise CLIError(str(exc)) from None
    except OSError as exc:
        raise CLIError(f"{exc.filename or out}: {exc.strerror}") from None
