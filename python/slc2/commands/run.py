"""``slc2 run``: the SLAM on an RGB-D sequence (tracking, mapping, mesh), writing a run folder."""

from __future__ import annotations

import sys


def register(sub) -> None:
    p = sub.add_parser(
        "run",
        help="run the SLAM on an RGB-D sequence",
        description="Track the camera and reconstruct the scene of an RGB-D sequence (7-Scenes, Replica, "
        "ScanNet, TUM, slc2's synthetic layout or slc2's own folder layout). Writes trajectory.txt (TUM), "
        "keyframes.txt, mesh.ply, mesh_semantic.ply (with semantics), config.yaml, trajectory.png, run.json, "
        "metrics.json (with ground truth), checkpoint.pt, views.npz and report.html into --out. Ground truth "
        "is never read by the SLAM itself (except frame 0's pose under --align-first-gt); it is used afterwards "
        "for metrics.json.",
    )
    p.add_argument("dataset", help="sequence folder")
    p.add_argument("--kind", default=None, help="dataset reader (7scenes, replica, scannet, tum, folder: slc2's own layout, see slc2 convert; slc2 synth writes the replica layout); default: detected")
    p.add_argument("--preset", default="cpu", choices=["cpu", "paper"],
                   help="configuration preset: cpu (2 cores, ~160x120) or paper (Co-SLAM's settings, GPU) (cpu)")
    p.add_argument("--config", metavar="FILE", help="YAML file overriding preset keys (unknown keys are errors)")
    p.add_argument("--out", default="out/run", help="output folder (out/run); must be empty or absent unless --resume/--overwrite")
    p.add_argument("--frames", metavar="A:B", default=None,
                   help="process frames A (inclusive) to B (exclusive) of the sequence; A: or :B allowed (all)")
    p.add_argument("--no-loop", action="store_true",
                   help="disable loop closure (on by default: semantic-guided place recognition from the map's "
                   "latent codes, ICP loop edges, pose-graph correction; writes loops.json, place_frames.txt, "
                   "loops.png). Same as the config key loop.enabled: false")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="torch device (cpu)")
    p.add_argument("--align-first-gt", action="store_true",
                   help="start at frame 0's ground-truth pose (the only GT the SLAM may read) instead of identity")
    p.add_argument("--seed", type=int, default=0, help="seed of every random draw (0); CPU runs are deterministic")
    p.add_argument("--resume", metavar="DIR", default=None,
                   help="continue the run in DIR from its last checkpoint (same dataset; its config is reused)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run in --out")
    p.add_argument("--skip-bad-frames", action="store_true",
                   help="skip frames that cannot be used (listed in run.json 'skipped') instead of stopping")
    p.add_argument("--threads", type=int, default=0,
                   help="torch CPU threads (0: the preset's: 1 for cpu, torch's default for paper)")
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


def run(args) -> int:
    from pathlib import Path

    from . import CLIError

    frames = parse_frames(args.frames)
    if args.threads < 0:
        raise CLIError(f"--threads: must be >= 0, got {args.threads}")
    if not Path(args.dataset).exists():
        raise CLIError(f"{args.dataset}: dataset folder not found")
    if args.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise CLIError("--device cuda: no CUDA device is available to torch")
    from .checks import check_out_dir

    out = Path(args.resume) if args.resume else Path(args.out)
    if args.resume:
        given = [f for f, v in (("--config", args.config), ("--frames", args.frames), ("--overwrite", args.overwrite),
                                ("--align-first-gt", args.align_first_gt), ("--no-loop", args.no_loop)) if v]
        if given:
            raise CLIError(f"{given[0]}: not allowed with --resume (the run continues with its own settings)")
        check_out_dir(args.resume, "--resume", reuse=True)
    else:
        if out.is_dir() and any(out.iterdir()) and not args.overwrite:
            raise CLIError(f"--out: {out} is not empty (use --overwrite, --resume {out}, or another --out)")
        check_out_dir(args.out, "--out", reuse=True)

    stream = _open_stream(args) if (args.viewer or args.viewer_connect or args.record) else None
    from ..app.pipeline import USER_ERRORS, RunOptions, run_slam

    opts = RunOptions(
        dataset=args.dataset, out=str(out), kind=args.kind, preset=args.preset, config=args.config, frames=frames,
        device=args.device, seed=args.seed, align_first_gt=args.align_first_gt, resume=bool(args.resume),
        skip_bad_frames=args.skip_bad_frames, threads=args.threads, quiet=args.quiet, mesh=not args.no_mesh,
        overwrite_ok=args.overwrite, command=getattr(args, "argv", None), views=0 if args.no_report else 4,
        observer=stream, profile=args.profile, loop=not args.no_loop,
    )
    ok = False
    try:
        rep = run_slam(opts)
        ok = True
    except USER_ERRORS as exc:
        raise CLIError(str(exc)) from None
    except OSError as exc:
        raise CLIError(f"{exc.filename or out}: {exc.strerror}") from None
    finally:
        if stream is not None:
            stream.close(ok=ok)  # the .rrd gets its name only after a finished run
    line = f"{rep['frames']} frames in {rep['seconds']:.1f} s ({rep['fps']:.2f} fps)"
    m = rep.get("metrics")
    if m:
        line += f", ATE {m['ate_rmse_cm']:.2f} cm"
        if "mesh" in m:
            mm = m["mesh"]
            line += f", mesh acc {mm['accuracy_cm']:.2f} cm comp {mm['completion_cm']:.2f} cm ({mm['completion_ratio_pct']:.1f} % < 5 cm)"
    if not args.no_report:
        from .report import make_report

        make_report(out)
        line += "; report.html"
    print(f"{line}; results in {out}", file=sys.stderr if args.quiet else sys.stdout)
    return 0
