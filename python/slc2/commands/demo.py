"""``slc2 demo``: the main job on the built-in synthetic scene.

Generates the default synthetic sequence (a furnished two-room scene, handheld camera speed, 300 frames that
close a lap), runs the SLAM on it with the ``cpu`` preset (``slc2 run``), and prints the trajectory error,
the mesh accuracy/completion against the scene's ground-truth mesh and the frame rate. The SLAM reads no
ground truth at all: it starts at the identity and estimates the scene bounds from the first frame; the
metrics are computed afterwards.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="run the main job on the built-in synthetic scene",
        description=__doc__.split("\n\n")[1].replace("\n", " "),
    )
    p.add_argument("--out", default="out/demo", help="output folder (default out/demo): scene/ holds the sequence "
                   "(reused when it was made with the same settings), run/ the SLAM's outputs, demo.json the summary")
    p.add_argument("--frames", type=int, default=300, help="frames of the synthetic sequence, >= 10 (default 300)")
    p.add_argument("--size", default="320x240", help="image size WxH of the sequence (default 320x240; the cpu "
                   "preset works at 160 pixels wide)")
    p.add_argument("--seed", type=int, default=0, help="seed of the scene and the SLAM (default 0)")
    p.add_argument("--preset", default="cpu", choices=["cpu", "paper"], help="SLAM preset (default cpu)")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: the preset's; the cpu preset uses 1)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def _log(msg: str, quiet: bool = False) -> None:
    if not quiet:
        print(f"[slc2 demo] {msg}", file=sys.stderr, flush=True)


def _parse_size(text: str) -> tuple[int, int]:
    from . import CLIError

    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise CLIError(f"--size: expected WxH such as 320x240, got {text!r}") from None
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise CLIError(f"--size: width and height must be in [16, 4096], got {text!r}")
    return w, h


def run(args) -> int:
    from . import CLIError
    from .checks import check_out_dir

    if args.frames < 10:
        raise CLIError(f"--frames: must be at least 10 (got {args.frames})")
    if args.seed < 0:
        raise CLIError(f"--seed: must be >= 0 (got {args.seed})")
    if args.threads < 0:
        raise CLIError(f"--threads: must be >= 0 (got {args.threads})")
    w, h = _parse_size(args.size)
    check_out_dir(args.out, "--out", reuse=True)  # the demo writes into its folder and reuses its scene
    out = Path(args.out)

    from .._atomic import atomic_write
    from ..data.synth import SynthConfig, synthesize
    from ..data.synth.writer import GENERATOR_VERSION
    from ..app.pipeline import USER_ERRORS, RunOptions, run_slam

    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CLIError(f"--out {out}: cannot create ({exc.strerror})") from None
    scene = out / "scene"
    cfg = SynthConfig(seed=args.seed, frames=args.frames, width=w, height=h)
    stamp = out / "scene-config.json"
    stamp_text = json.dumps({"seed": args.seed, "frames": args.frames, "size": [w, h],
                             "generator": GENERATOR_VERSION}, sort_keys=True)
    t0 = time.perf_counter()
    try:
        if scene.exists() and stamp.exists() and stamp.read_text() == stamp_text:
            _log(f"reusing the synthetic scene in {scene}", args.quiet)
        else:
            _log(f"1/2 generating the synthetic scene ({args.frames} frames, {w}x{h}) into {scene}", args.quiet)
            synthesize(scene, cfg, overwrite=True, quiet=args.quiet)
            atomic_write(stamp, stamp_text)
        _log(f"2/2 slc2 run {scene} --preset {args.preset} --out {out / 'run'}", args.quiet)
        rep = run_slam(RunOptions(dataset=str(scene), out=str(out / "run"), preset=args.preset, seed=args.seed,
                                  threads=args.threads, quiet=args.quiet, overwrite_ok=True,
                                  command=getattr(args, "argv", None)))
    except (*USER_ERRORS, ValueError) as exc:  # ValueError: synthesize's config checks
        raise CLIError(str(exc)) from None
    except OSError as exc:
        raise CLIError(f"{exc.filename or out}: {exc.strerror}") from None
    from .report import make_report

    report = make_report(out / "run")
    m = rep.get("metrics", {})
    summary = {
        "scene": str(scene),
        "run": str(out / "run"),
        "frames": rep["frames"],
        "fps": rep["fps"],
        "ate_rmse_cm": m.get("ate_rmse_cm"),
        "mesh": m.get("mesh"),
        "peak_rss_mb": rep["peak_rss_mb"],
        "seconds": time.perf_counter() - t0,
    }
    atomic_write(out / "demo.json", json.dumps(summary, indent=2) + "\n")
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(f"scene: {scene} ({rep['frames']} frames)")
    print(f"SLAM ({args.preset} preset): {rep['fps']:.2f} frames/s, peak memory {rep['peak_rss_mb']:.0f} MB")
    if summary["ate_rmse_cm"] is not None:
        print(f"trajectory: ATE {summary['ate_rmse_cm']:.2f} cm (RMSE after SE(3) alignment)")
    if summary["mesh"]:
        mm = summary["mesh"]
        print(f"mesh: accuracy {mm['accuracy_cm']:.2f} cm, completion {mm['completion_cm']:.2f} cm, "
              f"{mm['completion_ratio_pct']:.1f} % of the scene within 5 cm")
    print(f"outputs: {out / 'run'}; report: {report}; summary: {out / 'demo.json'} ({summary['seconds']:.0f} s in all)")
    return 0
