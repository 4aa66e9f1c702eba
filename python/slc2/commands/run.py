"""``slc2 run``: the SLAM on an RGB-D sequence (tracking, mapping, mesh), writing a run folder."""

from __future__ import annotations

import sys


def register(sub) -> None:
    p = sub.add_parser(
        "run",
        help="run the SLAM on an RGB-D sequence",
        description="Track the camera and reconstruct the scene of an RGB-D sequence (7-Scenes, Replica, "
        "ScanNet, TUM, slc2's synthetic layout or slc2's own folder layout). Writes trajectory.txt (TUM), "
        "trajectory_map.txt (the map frame's, once loop.correct: trajectory closed a loop), keyframes.txt, mesh.ply, mesh_semantic.ply (with semantics), config.yaml, trajectory.png, run.json, "
        "metrics.json (with ground truth), checkpoint.pt, views.npz and report.html into --out. Ground truth "
        "is never read by the SLAM itself (except frame 0's pose under --align-first-gt); it is used afterwards "
        "for metrics.json.",
    )
    p.add_argument("dataset", help="sequence folder")
    p.add_argument("--kind", default=None, help="dataset reader (7scenes, replica, scannet, tum, folder: slc2's own layout, see slc2 convert; slc2 synth writes the replica layout); default: detected")
    p.add_argument("--preset", default="cpu", choices=["cpu", "paper"],
                   help="configuration preset: cpu (2 cores, ~320x240) or paper (Co-SLAM's settings, GPU) (cpu)")
    p.add_argument("--config", metavar="FILE",
                   help="YAML file overriding preset keys (unknown keys are errors; a YAML syntax error names the "
                   "line and column)")
    p.add_argument("--out", default=None,
                   help="output folder (out/run); must be empty or absent, or hold only what a run that failed "
                   "before its first checkpoint left, unless --overwrite; not with --resume")
    p.add_argument("--frames", metavar="A:B", default=None,
                   help="process frames A (inclusive) to B (exclusive) of the sequence; A: or :B allowed (all)")
    p.add_argument("--no-loop", action="store_true",
                   help="disable loop closure (on by default: semantic-guided place recognition from the map's "
                   "latent codes, ICP loop edges, pose-graph correction; writes loops.json, place_frames.txt, "
                   "loops.png). Same as the config key loop.enabled: false")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="torch device (cpu)")
    p.add_argument("--align-first-gt", action="store_true",
                   help="start at frame 0's ground-truth pose (the only GT the SLAM may read) instead of identity")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of every random draw, 0 to 2147483647 (0); CPU runs are deterministic")
    p.add_argument("--resume", metavar="DIR", default=None,
                   help="continue the run in DIR from its last checkpoint (the frame reached at Ctrl-C / SIGTERM "
                   "or at a bad frame, else the last periodic one), or write the outputs a stopped run did not "
                   "finish (mesh, metrics, report); same dataset, the run's own config, frames, seed and "
                   "--no-mesh/--no-report/--quiet choices; --skip-bad-frames may be added")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run in --out")
    p.add_argument("--skip-bad-frames", action="store_true",
                   help="skip frames that cannot be used (listed in run.json 'skipped') instead of stopping")
    p.add_argument("--threads", type=int, default=0,
                   help="torch CPU threads (0: the preset's: 1 for cpu, torch's default for paper); more than "
                   "the machine's cores is capped at the cores, with a warning")
    p.add_argument("--no-mesh", action="store_true", help="skip mesh extraction at the end")
    p.add_argument("--no-report", action="store_true",
                   help="do not write report.html (see `slc2 report`) and views.npz (rendered-vs-input keyframes)")
    p.add_argument("--viewer", action="store_true",
                   help="stream the run to a spawned rerun viewer (current frame, renders, trajectory, keyframes, "
                   "mesh at checkpoints); needs the optional extra: pip install 'slc2[viewer]'")
    p.add_argument("--viewer-connect", metavar="ADDR", default=None,
                   help="stream to a running rerun viewer at ADDR, e.g. rerun+http://127.0.0.1:9876/proxy")
    p.add_argument("--record", metavar="FILE.rrd", default=None,
                   help="save the same stream to a rerun recording (open it with `rerun FILE.rrd`)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.add_argument("--profile", action="store_true",
                   help="write profile.json: ms per frame and share of wall time per phase, and per op "
                        "(ray generation, encode, MLP, rendering, losses, optimiser; forward and backward) "
                        "from torch.profiler on 5 frames in every 50; also printed at the end")
    p.set_defaults(func=run)


def parse_frames(text: str | None) -> tuple[int, int | None]:
    """``--frames A:B`` -> ``(A, B)`` (:func:`slc2.data.frame_range.parse_frame_range`), CLIError naming it."""
    from ..data.frame_range import parse_frame_range
    from . import CLIError

    try:
        return parse_frame_range(text)
    except ValueError as exc:
        raise CLIError(f"--frames: {exc}") from None


def _open_stream(args):
    """The rerun stream of --viewer / --viewer-connect / --record (CLIError naming the flag)."""
    from pathlib import Path

    from . import CLIError

    flag = "--viewer" if args.viewer else "--viewer-connect" if args.viewer_connect else "--record"
    if args.record is not None:
        rec = Path(args.record)
        if rec.suffix != ".rrd":
            raise CLIError(f"--record: expected a file name ending in .rrd, got {args.record!r}")
        if not (rec.parent if str(rec.parent) else Path(".")).is_dir():
            raise CLIError(f"--record: folder {rec.parent} does not exist")
    from ..app.viewer import RerunStream, ViewerError

    try:
        return RerunStream(spawn=args.viewer, connect=args.viewer_connect, record=args.record)
    except ViewerError as exc:
        msg = str(exc)
        raise CLIError(msg if msg.startswith("--") else f"{flag}: {msg}") from None


#: ``--preset paper`` on a CPU, measured 2026-12-21 on the default synthetic scene (320 x 240) on the 2-core AMD
#: EPYC VM with a benchmark running beside it: the first frame's mapping 380 s, then about 3 s a frame.
PAPER_CPU_NOTE = ("--preset paper is Co-SLAM's GPU setting: on a 2-core CPU its first frame takes about 6 min and "
                  "each later frame about 3 s (--preset cpu: 0.4 s a frame); use --device cuda or --preset cpu")


def run(args) -> int:
    import os
    from pathlib import Path

    from . import CLIError

    frames = parse_frames(args.frames)
    if args.threads < 0:
        raise CLIError(f"--threads: must be >= 0, got {args.threads}")
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if args.threads > cores:
        print(f"slc2 run: warning: --threads {args.threads} is more than this machine's {cores} cores: using "
              f"{cores}", file=sys.stderr)
        args.threads = cores
    from ..app.pipeline import RunError, check_seed

    from .. import _backend

    try:
        check_seed(args.seed)  # before the dataset is opened or --out made
        _backend.field_choice()  # a bad SLC2_FIELD, named (without loading the native module yet)
    except (RunError, ValueError) as exc:
        raise CLIError(str(exc)) from None
    if not Path(args.dataset).exists():
        raise CLIError(f"{args.dataset}: dataset folder not found")
    if args.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise CLIError("--device cuda: no CUDA device is available to torch")
    from .checks import check_out_dir

    out = Path(args.resume) if args.resume else Path(args.out or "out/run")
    if args.resume:
        given = [f for f, v in (("--config", args.config), ("--frames", args.frames), ("--overwrite", args.overwrite),
                                ("--align-first-gt", args.align_first_gt), ("--no-loop", args.no_loop),
                                ("--out", args.out)) if v]
        if given:
            raise CLIError(f"{given[0]}: not allowed with --resume (the run continues in its own folder with its "
                           "own settings)")
        check_out_dir(args.resume, "--resume", reuse=True)
    else:
        from ..app.run_folder import folder_state, refusal

        why = None if args.overwrite else refusal(out, folder_state(out))
        if why:
            raise CLIError(f"--out: {why}")
    made = [p for p in (out, *out.parents) if not p.exists()]  # removed again if the run leaves nothing
    if not args.resume:
        check_out_dir(str(out), "--out", reuse=True)
    if args.preset == "paper" and args.device == "cpu":
        print(f"slc2 run: note: {PAPER_CPU_NOTE}", file=sys.stderr)

    stream = _open_stream(args) if (args.viewer or args.viewer_connect or args.record) else None
    from ..app.pipeline import USER_ERRORS, RunOptions, run_slam
    from .._atomic import is_disk_full
    from ..app.run_folder import disk_full_message, folder_state, resume_command

    opts = RunOptions(
        dataset=args.dataset, out=str(out), kind=args.kind, preset=args.preset, config=args.config, frames=frames,
        device=args.device, seed=args.seed, align_first_gt=args.align_first_gt, resume=bool(args.resume),
        skip_bad_frames=args.skip_bad_frames, threads=args.threads, quiet=args.quiet, mesh=not args.no_mesh,
        overwrite_ok=args.overwrite, command=getattr(args, "argv", None), views=0 if args.no_report else 4,
        observer=stream, profile=args.profile, loop=not args.no_loop,
    )
    ok = False
    try:
        try:
            rep = run_slam(opts)
            ok = True
        except BaseException:
            # the folders the --out check made, innermost first, once the run has removed its own (empty) one
            for p in made[1:] if not out.exists() else ():
                try:
                    p.rmdir()
                except OSError:
                    break
            raise
    except USER_ERRORS as exc:
        raise CLIError(str(exc)) from None
    except (OSError, RuntimeError) as exc:
        if not is_disk_full(exc):
            if isinstance(exc, OSError):
                raise CLIError(f"{exc.filename or out}: {exc.strerror}") from None
            raise
        st = folder_state(out)
        where = getattr(exc, "filename", None) or out
        tail = (f"; the run is saved at frame {st.next_frame}: free some space and run `{resume_command(out)}`"
                if st.kind == "unfinished" else
                f"; free some space and run `{resume_command(out)}` to write the rest" if st.kind == "outputs"
                else "")
        raise CLIError(disk_full_message(Path(where)) + tail) from None
    finally:
        if stream is not None:
            stream.close(ok=ok)  # the .rrd gets its name only after a finished run
    report = bool(rep.get("report", not args.no_report))
    if report:
        from .report import make_report

        make_report(out)
    print(summary_line(rep, out, report), file=sys.stderr if rep.get("quiet", args.quiet) else sys.stdout)
    return 0


def summary_line(rep: dict, out, report: bool) -> str:
    """The end-of-run line: frames this process ran (and the run's total when resumed), time, frame rate,
    ATE and mesh metrics where there is GT, loops accepted, frames skipped, and where the outputs are
    (``report``: report.html was written)."""
    from pathlib import Path

    from ..app.report import plural

    ran = rep.get("frames_run", rep["frames"])
    line = plural(ran, "frame")
    if ran != rep["frames"]:
        line += f" (of the run's {rep['frames']}; resumed)"
    line += f" in {rep['seconds']:.1f} s ({rep['fps']:.2f} fps)"
    m = rep.get("metrics")
    if m:
        line += f", ATE {m['ate_rmse_cm']:.2f} cm"
        if m.get("frames_without_gt"):
            line += f" ({plural(m['frames_without_gt'], 'frame')} without GT left out)"
        if "mesh" in m:
            mm = m["mesh"]
            line += (f", mesh acc {mm['accuracy_cm']:.2f} cm comp {mm['completion_cm']:.2f} cm "
                     f"({mm['completion_ratio_pct']:.1f} % < 5 cm)")
    if "loops_accepted" in rep:
        line += f", {plural(rep['loops_accepted'], 'loop')} closed"
    if rep.get("frames_skipped"):
        line += f", {plural(rep['frames_skipped'], 'frame')} skipped (run.json 'skipped')"
    if report:
        line += "; report.html"
    mesh = Path(out) / "mesh.ply"
    line += f"; results in {out}" + (f" (mesh: {mesh})" if rep.get("mesh") and mesh.is_file() else "")
    return line
