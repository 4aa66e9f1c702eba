"""``slc2 eval``: trajectory (ATE/RPE), mesh (accuracy/completion) and loop-detection metrics."""

from __future__ import annotations

import json
import sys
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("eval", help="evaluate trajectories, meshes and loop detection")
    esub = p.add_subparsers(dest="eval_command", metavar="WHAT", required=True)

    t = esub.add_parser("traj", help="ATE and RPE of an estimated trajectory (TUM file)",
                        description="ATE and RPE of an estimated trajectory (TUM file) against a TUM file or a "
                        "dataset folder. An estimate that is a run folder's trajectory.txt is checked against "
                        "the dataset its run.json records: a ground truth of another dataset folder (given, or "
                        "holding the GT file) is a warning on stderr, not a refusal, since the stamps of a copy "
                        "(slc2 convert) line up legitimately; the metrics are printed either way.")
    t.add_argument("est", help="estimated trajectory, TUM format (timestamp tx ty tz qx qy qz qw)")
    t.add_argument("gt", help="ground truth: a TUM file or a dataset folder")
    g = t.add_mutually_exclusive_group()
    g.add_argument("--sim3", action="store_true", help="align with scale (Sim(3)) instead of SE(3)")
    g.add_argument("--no-align", action="store_true", help="compare in the given frames, no alignment")
    t.add_argument("--assoc", choices=["timestamp", "index"], default="timestamp",
                   help="pair poses by nearest timestamp (default) or by row index")
    t.add_argument("--max-diff", type=float, default=0.02, help="timestamp association tolerance, s (0.02)")
    t.add_argument("--delta", type=int, default=1, help="RPE frame step (1)")
    t.add_argument("--plot", metavar="FILE.png", help="draw trajectories and the error over time")
    t.add_argument("--up-axis", choices=["x", "y", "z"], default="y", help="vertical world axis for --plot (y)")
    t.add_argument("--json", action="store_true", help="print one JSON object")
    t.set_defaults(func=run_traj)

    m = esub.add_parser("mesh", help="accuracy, completion and completion ratio of a reconstructed mesh",
                        description="Accuracy (reconstruction samples to the GT surface), completion (GT samples "
                        "to the reconstructed surface) and completion ratio, in cm, by exact point-to-triangle "
                        "distance; the two meshes are sampled with independent seeds.")
    m.add_argument("rec", help="reconstructed mesh (ply/obj/...)")
    m.add_argument("gt", help="ground-truth mesh")
    m.add_argument("--dataset", metavar="PATH",
                   help="cull the reconstruction to what this dataset's cameras saw (frustum + occlusion)")
    m.add_argument("--samples", type=int, default=200_000,
                   help="points sampled per mesh (200000); distances are point-to-triangle, so this sets only the "
                   "variance of the means")
    m.add_argument("--seed", type=int, default=0, help="sampling seed (0)")
    m.add_argument("--threshold", type=float, default=0.05, help="completion-ratio distance, m (0.05)")
    m.add_argument("--cull-stride", type=int, default=10, help="use every N-th dataset camera for culling (10)")
    m.add_argument("--no-occlusion", action="store_true", help="cull by frustum only")
    m.add_argument("--json", action="store_true", help="print one JSON object")
    m.set_defaults(func=run_mesh)

    lp = esub.add_parser("loops", help="loop-detection precision/recall/F1 and recall@K (SLC2-SLAM protocol)",
                         description="Loop-detection precision/recall/F1 and recall@K (SLC2-SLAM protocol). A "
                         "sequence without revisits has no positives: the command then warns on stderr and exits 0 "
                         "with \"positives\": 0 and zero recall/F1. Fewer than 3 places leave every method the same "
                         "few candidates (with 1 place every method scores the same F1, 1.000 where it is true, and "
                         "recall@3 needs 3 to mean anything): a warning on stderr then says the protocol cannot "
                         "separate the methods. A --run whose run.json records another dataset folder than DATASET "
                         "is refused (exit 2); where that folder no longer exists (moved), a warning.")
    lp.add_argument("dataset", help="dataset folder with depth and ground-truth poses")
    lp.add_argument("--method", default="all",
                    help="random, hsv, orb-bow, latent (VLAD over the hash-grid latent codes of a finished run's "
                    "map at its estimated poses, semantic-guided sampling), latent-random (the same with plain "
                    "random pixel sampling), latent-rendered / latent-input / latent-geometric (latent with that "
                    "semantics source, to compare sources side by side), or all (random, hsv, orb-bow, and with "
                    "--run also latent-random and latent); comma-separated list allowed")
    lp.add_argument("--run", metavar="RUN_DIR", default=None,
                    help="finished `slc2 run` folder whose final map and estimated poses the latent methods use "
                    "(it must cover every protocol keyframe, and be a run of DATASET: a run.json recording another "
                    "existing dataset folder is refused). Without it a latent method first runs `slc2 run "
                    "DATASET --preset cpu` into --run-out (said on stderr), or reuses the finished run there")
    lp.add_argument("--run-out", metavar="DIR", default=None,
                    help="where a latent method without --run writes (or finds) its run "
                    "(out/eval-loops/<dataset folder name>)")
    lp.add_argument("--semantics-source", default="auto",
                    choices=["auto", "rendered", "input", "geometric"],
                    help="labels guiding the sampling of `latent`: rendered (the map's SemNet), input (the "
                    "dataset's masks), geometric (label-free: orientation x height x colour), auto (rendered when "
                    "the map has SemNet, else geometric; the default). 7-Scenes has no masks: geometric")
    lp.add_argument("--criterion", default="paper", choices=["paper", "strict", "overlap"],
                    help="the ground truth of the printed table and the JSON's top level: paper (GT cameras "
                    "within --true-dist and --true-angle), strict (0.3 m and 30 deg) or overlap (the pair's GT "
                    "depth overlap, the measure loop validation uses, at least --true-overlap: the pairs loop "
                    "closure can use). The JSON's \"criteria\" holds all three (paper)")
    lp.add_argument("--true-dist", type=float, default=1.0,
                    help="paper criterion: a retrieval is correct within this many m (1.0)")
    lp.add_argument("--true-angle", type=float, default=35.0, help="... and this many degrees (35)")
    lp.add_argument("--true-overlap", type=float, default=0.3,
                    help="overlap criterion: a retrieval is correct at this GT depth overlap or more (0.3)")
    lp.add_argument("--place-spacing", type=float, default=0.0, metavar="M",
                    help="select places by GT camera spacing, each at least M metres from every earlier one "
                    "(the paper's place-recognition setup, its Table III: sparse places, every other keyframe "
                    "a query), instead of by --place-overlap; 0 = by overlap (0)")
    lp.add_argument("--keyframe-every", type=int, default=5, help="keyframe spacing in frames (5)")
    lp.add_argument("--exclude-window", type=int, default=30, help="ignore places within N frames of a query (30)")
    lp.add_argument("--place-overlap", type=float, default=0.3,
                    help="a keyframe is a new place when its overlap with every earlier place is below this (0.3)")
    lp.add_argument("--vocab", type=int, default=2000, help="ORB-BoW vocabulary size (2000)")
    lp.add_argument("--seed", type=int, default=0, help="seed for k-means and random (0)")
    lp.add_argument("--stride", type=int, default=1,
                    help="read every N-th dataset frame (1); keyframe spacing and window then count read frames")
    lp.add_argument("--max-frames", type=int, default=None, help="read at most N frames")
    lp.add_argument("--json", action="store_true", help="print one JSON object")
    lp.set_defaults(func=run_loops)

    sm = esub.add_parser("semantics", help="mIoU of the map's rendered labels at a run's keyframes",
                         description="SemNet's labels rendered at the keyframes' estimated poses of a finished "
                         "`slc2 run`, against the dataset's semantic masks: mIoU, per-class IoU and pixel "
                         "accuracy (unknown labels ignored; a class counts when the masks contain it).")
    sm.add_argument("run_dir", metavar="RUN_DIR", help="a finished `slc2 run` output folder")
    sm.add_argument("dataset", metavar="DATASET", nargs="?", default=None,
                    help="the run's dataset folder (default: the path the run recorded)")
    sm.add_argument("--every", type=int, default=1, help="score every N-th keyframe (1: all)")
    sm.add_argument("--max-width", type=int, default=160,
                    help="render every ceil(W / N)-th pixel of a keyframe (160: all pixels of the cpu preset)")
    sm.add_argument("--json", action="store_true",
                    help='print {"miou", "pixel_acc", "classes": {name: iou}, "pixels", "views", "heldout": {the same '
                    'on the frames halfway between keyframes}}')
    sm.set_defaults(func=run_semantics)


def run_semantics(args) -> int:
    import json

    from . import CLIError

    if args.every < 1 or args.max_width < 1:
        raise CLIError(f"--every and --max-width: must be >= 1, got {args.every} and {args.max_width}")
    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        raise CLIError(f"{run_dir}: run folder not found")
    if args.dataset is not None and not Path(args.dataset).is_dir():
        raise CLIError(f"{args.dataset}: dataset folder not found")
    from ..eval.semantics import evaluate_run_semantics
    from ..app.pipeline import USER_ERRORS, load_run

    try:
        slam, ds = load_run(run_dir, args.dataset)
        scores = evaluate_run_semantics(slam, ds, every=args.every, max_width=args.max_width)
    except USER_ERRORS as exc:
        raise CLIError(str(exc)) from None
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    if args.json:
        print(json.dumps(scores.to_json()))
    else:
        held = scores.heldout
        print(f"mIoU {100 * scores.miou:.1f} %, pixel accuracy {100 * scores.pixel_acc:.1f} % over {scores.views} "
              f"keyframes ({scores.pixels} labelled pixels)")
        if held is not None:
            print(f"held-out frames (halfway between keyframes): mIoU {100 * held.miou:.1f} %, pixel accuracy "
                  f"{100 * held.pixel_acc:.1f} % over {held.views} frames ({held.pixels} labelled pixels)")
        for name, iou in scores.classes.items():
            other = "" if held is None or name not in held.classes else f"   held-out {100 * held.classes[name]:5.1f} %"
            print(f"  {name:<20s} IoU {100 * iou:5.1f} %{other}")
    return 0


def _progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _user_errors():
    """The exceptions that mean bad input (files, values), turned into one-line CLI errors."""
    return (ValueError, FileNotFoundError, OSError, KeyError)


def _same_folder(a: str | Path, b: str | Path) -> bool:
    """Whether two paths name the same folder (through links; by resolved path where one is gone)."""
    import os

    pa, pb = Path(a), Path(b)
    try:
        if pa.exists() and pb.exists():
            return os.path.samefile(pa, pb)
    except OSError:
        pass
    return str(pa.resolve()) == str(pb.resolve())


def recorded_dataset(run_dir: Path) -> str | None:
    """The dataset folder a run's ``run.json`` records (an absolute path), or None without a readable one."""
    info = Path(run_dir) / "run.json"
    try:
        recorded = json.loads(info.read_text()).get("dataset") if info.is_file() else None
    except (OSError, ValueError, AttributeError):
        return None
    return recorded if isinstance(recorded, str) and recorded else None


def warn_other_dataset(est: str, gt: str) -> None:
    """Warn (one stderr line) when ``est`` is a run folder's trajectory (a ``run.json`` beside it) and the
    ground truth ``gt`` is another dataset folder than the one the run recorded: a dataset folder given, or the
    dataset folder a GT file sits in. Another dataset's stamps can line up by chance (every synthetic sequence
    is stamped k/30 s), and then the metrics are silently meaningless. A warning, not a refusal: the same frames
    in a copy (``slc2 convert``) are a legitimate ground truth."""
    from ..data import DatasetError
    from ..data.open import detect_kind

    recorded = recorded_dataset(Path(est).parent)
    if recorded is None:
        return
    g = Path(gt)
    if g.is_dir():
        root = g
    else:
        try:
            detect_kind(g.parent)
            root = g.parent
        except (DatasetError, OSError):
            return  # a GT file of its own: nothing to compare
    if not _same_folder(root, recorded):
        print(f"slc2 eval traj: warning: {est} is from a run of {recorded} (its run.json), but the ground truth "
              f"is of {root}: another dataset, whose timestamps may line up by chance", file=sys.stderr)


def load_ground_truth(path: str):
    """A TUM file (invalid rows allowed, excluded later) or a dataset folder read with ``open_dataset``."""
    from ..data.trajectory import read_tum

    p = Path(path)
    if p.is_dir():
        from ..eval.datasets import dataset_trajectory

        return dataset_trajectory(p)
    return read_tum(p, allow_invalid=True)


#: Timestamp association that pairs fewer of the estimate's poses than this is reported on stderr ...
WARN_MATCHED = 0.9
#: ... and below this it is refused: the ATE of a small, arbitrary subset is not the estimate's.
FAIL_MATCHED = 0.5


def check_association(r, args) -> None:
    """Warn (stderr) or refuse (CLIError) an association that matched too few estimate poses."""
    from . import CLIError

    frac = r.matched_fraction
    n = r.pairs + r.excluded + r.unmatched
    what = (f"{r.pairs + r.excluded} of {n} estimate poses ({frac * 100:.1f} %) matched a ground-truth stamp "
            f"within --max-diff {args.max_diff:g} s")
    if frac < FAIL_MATCHED:
        raise CLIError(f"only {what}; check the timestamps, raise --max-diff, or pair rows with --assoc index")
    if frac < WARN_MATCHED:
        print(f"slc2 eval traj: warning: only {what}; the metrics cover those only", file=sys.stderr)


def run_traj(args) -> int:
    from . import CLIError
    from ..data.trajectory import read_tum
    from ..eval.trajectory import DeltaTooLongError, evaluate_trajectory, plot_trajectory
    from .checks import check_out_file, check_range

    check_range("--delta", args.delta, 1)
    check_range("--max-diff", args.max_diff, 0)
    if args.plot is not None:
        check_out_file(args.plot, "--plot")
    align = "sim3" if args.sim3 else ("none" if args.no_align else "se3")
    try:
        est = read_tum(args.est)
        gt = load_ground_truth(args.gt)
        warn_other_dataset(args.est, args.gt)
        ev = evaluate_trajectory(est, gt, align=align, assoc=args.assoc, max_diff=args.max_diff, delta=args.delta)
        check_association(ev.result, args)
        if args.plot:
            plot_trajectory(ev, args.plot, up_axis="xyz".index(args.up_axis), title=Path(args.est).name)
            _progress(f"slc2 eval traj: plot written to {args.plot}")
    except DeltaTooLongError as exc:
        raise CLIError(f"--delta {exc.delta} must be smaller than the {exc.n} associated poses") from None
    except _user_errors() as exc:
        raise CLIError(str(exc)) from None
    r = ev.result
    if args.json:
        print(json.dumps({**r.to_json(), "alignment": align, "scale": ev.scale}, indent=2))
        return 0
    print(f"pairs {r.pairs} (excluded {r.excluded} with invalid ground truth, {r.unmatched} estimate poses "
          f"unmatched), alignment {align}" + (f", scale {ev.scale:.4f}" if align == "sim3" else ""))
    print(f"ATE  rmse {r.ate_rmse_m*100:.3f} cm  mean {r.ate_mean_m*100:.3f}  median {r.ate_median_m*100:.3f}"
          f"  max {r.ate_max_m*100:.3f}")
    print(f"RPE  (delta {args.delta}) trans {r.rpe_trans_m*100:.3f} cm  rot {r.rpe_rot_deg:.3f} deg")
    return 0


#: Peak bytes per requested sample of ``eval mesh``: 148 B measured without culling (/usr/bin/time maxrss,
#: 4M samples 696 MB vs 200k 134 MB, 2026-12-15); culling draws up to 10x the request, hence the margin.
MESH_BYTES_PER_SAMPLE = 600


def run_mesh(args) -> int:
    from . import CLIError
    from ..eval.mesh import CullConfig, evaluate_mesh
    from .checks import check_memory, check_range

    check_range("--samples", args.samples, 1)
    # points, distances and the culling's resampling rounds (up to 10x the request), float64
    check_memory(f"--samples {args.samples}", MESH_BYTES_PER_SAMPLE * args.samples, "use fewer --samples")
    check_range("--threshold", args.threshold, 0, low_open=True)
    check_range("--cull-stride", args.cull_stride, 1)
    try:
        cull = None
        if args.dataset:
            from ..eval.datasets import dataset_cameras

            cams = dataset_cameras(Path(args.dataset), stride=args.cull_stride)  # checks the folder first
            _progress(f"read {len(cams)} cameras of {args.dataset}")
            cull = CullConfig(cameras=cams, occlusion=not args.no_occlusion)
        res = evaluate_mesh(args.rec, args.gt, n_samples=args.samples, seed=args.seed,
                            threshold=args.threshold, cull=cull, progress=_progress)
    except _user_errors() as exc:
        raise CLIError(str(exc)) from None
    if args.json:
        print(json.dumps(res.to_json(), indent=2))
        return 0
    print(f"accuracy {res.accuracy_cm:.3f} cm  completion {res.completion_cm:.3f} cm  "
          f"completion ratio (< {args.threshold*100:g} cm) {res.completion_ratio_pct:.2f} %")
    return 0


def _loop_run_dir(args):
    """The run the latent methods use: --run, else a finished run of DATASET in --run-out, else a new one
    made there with the cpu preset (CLIError for a folder that is neither)."""
    from . import CLIError

    if args.run is not None:
        run = Path(args.run)
        if not run.is_dir():
            raise CLIError(f"--run: {run}: run folder not found")
        return run
    from ..app.checkpoint import CheckpointError, load_checkpoint
    from ..app.pipeline import USER_ERRORS, RunOptions, run_slam
    from .checks import check_out_dir

    run = Path(args.run_out) if args.run_out else Path("out/eval-loops") / Path(args.dataset).resolve().name
    if run.is_dir() and any(run.iterdir()):
        try:
            meta = load_checkpoint(run)["meta"]
        except CheckpointError:
            meta = {}
        if meta.get("finished") and meta.get("dataset") == str(Path(args.dataset).resolve()):
            _progress(f"slc2 eval loops: no --run given: using the finished run of {args.dataset} in {run}")
            return run
        raise CLIError(f"--run-out: {run} is not empty and holds no finished run of {args.dataset} "
                       "(give --run RUN_DIR, or another --run-out)")
    check_out_dir(str(run), "--run-out", reuse=True)
    stop = None if args.max_frames is None else args.max_frames * args.stride
    _progress(f"slc2 eval loops: no --run given: running `slc2 run {args.dataset} --preset cpu --out {run}"
              + (f" --frames 0:{stop}" if stop else "") + "` first (no mesh, no report)")
    try:
        run_slam(RunOptions(dataset=args.dataset, out=str(run), preset="cpu", frames=(0, stop), mesh=False,
                            views=0, command=["slc2", "eval", "loops", "(its own run)"]))
    except USER_ERRORS as exc:
        raise CLIError(str(exc)) from None
    _progress(f"slc2 eval loops: the run is in {run} (reuse it with --run {run})")
    return run


def _latent_methods(args, names: list[str]) -> list:
    """The latent methods of ``names`` on the run of :func:`_loop_run_dir` (CLIError for a bad run, or a
    semantics source its data cannot give)."""
    from . import CLIError
    from ..eval.latent import LatentMethod, latent_source
    from ..app.pipeline import USER_ERRORS, load_run

    run = _loop_run_dir(args)
    recorded = recorded_dataset(run)
    if recorded and not _same_folder(recorded, args.dataset):
        # The run's map and poses with another dataset's frames and ground truth would score nonsense.
        if Path(recorded).is_dir():
            raise CLIError(f"--run: {run} is a run of {recorded}, not of {args.dataset} (evaluate {recorded}, "
                           f"or give a run of {args.dataset})")
        # The recorded folder is gone: most likely moved to DATASET, which is what load_run reads then.
        _progress(f"slc2 eval loops: warning: {run} is a run of {recorded}, which no longer exists (moved?); "
                  f"reading its frames from {args.dataset}")
    try:
        slam, _ = load_run(run, args.dataset)
    except USER_ERRORS as exc:
        raise CLIError(f"--run: {exc}") from None
    methods = []
    for name in names:
        source = latent_source(name, args.semantics_source)
        try:
            methods.append(LatentMethod(slam, source=source, name=name))
        except ValueError as exc:
            flag = f"--semantics-source {args.semantics_source}" if name == "latent" else f"--method {name}"
            raise CLIError(f"{flag}: {exc}") from None
    return methods


def run_loops(args) -> int:
    from . import CLIError
    from .checks import check_range
    from ..eval.baselines import METHOD_NAMES
    from ..eval.latent import LATENT_METHODS
    from ..eval.loop_benchmark import run_loop_benchmark
    from ..eval.loops import MIN_PLACES, LoopProtocol

    if args.method == "all":
        names = METHOD_NAMES + (["latent-random", "latent"] if args.run is not None else [])
    else:
        names = [m.strip() for m in args.method.split(",") if m.strip()]
    known = METHOD_NAMES + list(LATENT_METHODS)
    unknown = [m for m in names if m not in known]
    if unknown or not names:
        raise CLIError(f"--method: unknown method {', '.join(unknown) or repr(args.method)} "
                       f"(choose from {', '.join(known)}, all)")
    if not Path(args.dataset).is_dir():
        raise CLIError(f"{args.dataset}: dataset folder not found")
    check_range("--keyframe-every", args.keyframe_every, 1)
    check_range("--exclude-window", args.exclude_window, 0)
    check_range("--place-overlap", args.place_overlap, 0, 1, low_open=True)
    check_range("--true-dist", args.true_dist, 0, low_open=True)
    check_range("--true-angle", args.true_angle, 0, 180, low_open=True)
    check_range("--true-overlap", args.true_overlap, 0, 1, low_open=True)
    check_range("--place-spacing", args.place_spacing, 0)
    check_range("--vocab", args.vocab, 1)
    check_range("--stride", args.stride, 1)
    check_range("--max-frames", args.max_frames, 1)
    latent = _latent_methods(args, [n for n in names if n in LATENT_METHODS]) \
        if any(n in LATENT_METHODS for n in names) else []
    try:
        proto = LoopProtocol(
            keyframe_every=args.keyframe_every,
            place_overlap=args.place_overlap,
            exclude_window=args.exclude_window,
            true_dist_m=args.true_dist,
            true_angle_deg=args.true_angle,
            true_overlap=args.true_overlap,
            criterion=args.criterion,
            place_spacing_m=args.place_spacing,
        )
        out = run_loop_benchmark(Path(args.dataset), [n for n in names if n not in LATENT_METHODS], proto,
                                 vocab_size=args.vocab, seed=args.seed, stride=args.stride,
                                 max_frames=args.max_frames, progress=_progress, methods=latent)
    except _user_errors() as exc:
        raise CLIError(str(exc)) from None
    if out["places"] < MIN_PLACES:
        n = out["places"]
        _progress(f"slc2 eval loops: warning: only {n} place{'' if n == 1 else 's'} (fewer than {MIN_PLACES}): every "
                  f"query picks among at most {n} candidate{'' if n == 1 else 's'}, so the protocol cannot separate "
                  "the methods (with 1 place all score the same F1); raise --place-overlap (now "
                  f"{args.place_overlap:g}) or use a longer sequence")
    if out["positives"] == 0:
        _progress(f"slc2 eval loops: warning: no query has a true place (within --true-dist {args.true_dist:g} m and "
                  f"--true-angle {args.true_angle:g} deg, beyond --exclude-window {args.exclude_window}), so recall "
                  "and F1 are 0 by definition: the sequence needs to revisit places")
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    rule = {"paper": f"within {args.true_dist:g} m / {args.true_angle:g} deg", "strict": "within 0.3 m / 30 deg",
            "overlap": f"GT depth overlap >= {args.true_overlap:g}"}
    print(f"places {out['places']}  queries {out['queries']}  positives {out['positives']}  "
          f"(criterion {args.criterion}: true {rule[args.criterion]})")
    print(f"{'method':16s} {'prec':>6s} {'recall':>6s} {'F1':>6s} {'R@1':>6s} {'R@2':>6s} {'R@3':>6s} {'ms/q':>8s}")
    for name, m in out["methods"].items():
        r = m["recall_at"]
        print(f"{name:16s} {m['precision']:6.3f} {m['recall']:6.3f} {m['f1']:6.3f} "
              f"{r[0]:6.3f} {r[1]:6.3f} {r[2]:6.3f} {m['ms_per_query']:8.2f}")
    others = [c for c in out["criteria"] if c != args.criterion]
    if others:
        print("F1 under the other criteria: " + "; ".join(
            f"{c} ({out['criteria'][c]['positives']} positives): " + ", ".join(
                f"{n} {m['f1']:.3f}" for n, m in out["criteria"][c]["methods"].items()) for c in others))
    return 0
