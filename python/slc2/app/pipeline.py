"""A whole run into a folder: the SLAM over a sequence, then the outputs, metrics and checkpoints.

Folder contents (every file written under a temp name, then renamed, so an interrupted run leaves complete
files only): ``config.yaml`` (resolved configuration), ``checkpoint.pt`` (every ``checkpoint_every`` frames
and at the end; ``--resume`` continues from it), and at the end ``trajectory.txt`` (TUM), ``keyframes.txt``,
``mesh.ply`` / ``mesh_semantic.ply``, ``trajectory.png``, ``run.json``, with loop closure ``loops.json``,
``place_frames.txt`` and ``loops.png`` (``app/loop_outputs.py``), with ground truth ``metrics.json``, and with
``--profile`` ``profile.json`` (:mod:`slc2.slam.profile`).

Ground truth is read only here, after the SLAM has finished, for ``metrics.json`` and the plot.
"""

from __future__ import annotations

import json
import platform
import resource
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import yaml

from .._atomic import atomic_path, atomic_write
from ..data.errors import DatasetError
from ..data.trajectory import Trajectory, write_tum
from ..slam.config import ConfigError, SLAMConfig, config_to_dict, load_config
from ..slam.frames import FrameError, SLAMView
from ..slam.profile import OpProfiler
from ..slam.system import SLAM
from .checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from .loop_outputs import LOOP_OUTPUTS, write_loop_outputs

__all__ = ["OUTPUTS", "USER_ERRORS", "RunOptions", "run_slam", "load_run", "RunError"]

#: Seeds accepted (torch and numpy take any of these; the SLAM adds a counter to the seed).
MAX_SEED = 2**31 - 1
#: A first frame whose median depth lies outside this range (m) is no indoor RGB-D frame: wrong depth_scale.
PLAUSIBLE_DEPTH_M = (0.3, 8.0)

OUTPUTS = ("config.yaml", "checkpoint.pt", "trajectory.txt", "trajectory_map.txt", "keyframes.txt", "mesh.ply",
           "mesh_semantic.ply", "trajectory.png", "run.json", "metrics.json", "views.npz", "report.html",
           "profile.json") + LOOP_OUTPUTS


class RunError(ValueError):
    """A run that cannot start or continue (message names the file, folder or option)."""


# What a run raises for bad input (one line for the user, naming the file, frame or key).
USER_ERRORS = (CheckpointError, ConfigError, DatasetError, FrameError, RunError)


@dataclass
class RunOptions:
    """Options of :func:`run_slam` (the ``slc2 run`` flags).

    Attributes:
        dataset: sequence folder. kind: reader kind or None (detected).
        out: output folder.
        preset, config: configuration preset and optional YAML override file.
        frames: ``(start, stop)`` of the sequence (stop exclusive, None = to the end).
        device: ``"cpu"`` or ``"cuda"``. seed: seeds all randomness.
        align_first_gt: start from frame 0's ground-truth pose (the only GT the SLAM may read).
        resume: continue the run in ``out`` from its checkpoint.
        skip_bad_frames: skip (and name in run.json) frames that cannot be used, instead of stopping.
        threads: torch CPU threads (0: the config's ``threads``).
        quiet: no progress output.
        mesh: extract the mesh at the end.
        overwrite_ok: replace the files of an earlier run in ``out`` (else ``out`` must be empty or absent).
        profile: write ``profile.json`` (per phase and per op; :mod:`slc2.slam.profile`).
        command: the command line that started the run (recorded in run.json for the report).
        observer: optional object with ``frame(slam, record)`` (after every frame) and ``finish(slam, out)``
            methods, e.g. :class:`slc2.app.viewer.RerunStream`; its ``report()`` dict goes into run.json
            ``viewer``. The SLAM does not depend on it.
        views: keyframes rendered against their input into ``views.npz`` (0: none).
        loop: loop closure (False: ``--no-loop``, i.e. ``loop.enabled: false``).
    """

    dataset: str
    out: str = "out/run"
    kind: str | None = None
    preset: str = "cpu"
    config: str | None = None
    frames: tuple[int, int | None] = (0, None)
    device: str = "cpu"
    seed: int = 0
    align_first_gt: bool = False
    resume: bool = False
    skip_bad_frames: bool = False
    threads: int = 0
    quiet: bool = False
    mesh: bool = True
    overwrite_ok: bool = False
    profile: bool = False
    command: list[str] | None = None
    observer: object | None = None
    views: int = 4
    loop: bool = True


class Progress:
    """One status line on stderr: a live bar on a terminal, a line every ``every`` frames otherwise, with the
    frame rate since ``start`` (the frame this process began at) and the time left at that rate."""

    def __init__(self, total: int, quiet: bool, every: int = 25, start: int = 0) -> None:
        self.total, self.quiet, self.every, self.start = total, quiet, every, start
        self.tty = sys.stderr.isatty()
        self.t0 = time.perf_counter()
        self.open = False

    def update(self, done: int, loss: float | None) -> None:
        if self.quiet or (not self.tty and done % self.every and done != self.total):
            return
        fps = (done - self.start) / max(time.perf_counter() - self.t0, 1e-9)
        frac = done / max(self.total, 1)
        bar = "#" * int(30 * frac)
        loss_s = "" if loss is None else f" loss {loss:.4f}"
        eta = f" ETA {format_duration((self.total - done) / fps)}" if fps > 0 and done < self.total else ""
        line = f"[slc2 run] [{bar:<30s}] frame {done}/{self.total} {fps:.2f} fps{eta}{loss_s}"
        print(("\r" + line) if self.tty else line, end="" if self.tty else "\n", file=sys.stderr, flush=True)
        self.open = self.tty

    def close(self) -> None:
        if self.open and not self.quiet:
            print(file=sys.stderr, flush=True)
        self.open = False


def format_duration(seconds: float) -> str:
    """``"42 s"``, ``"3 min 05 s"``, ``"1 h 02 min"``."""
    s = int(round(seconds))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"


def log(msg: str, quiet: bool = False) -> None:
    if not quiet:
        print(f"[slc2 run] {msg}", file=sys.stderr, flush=True)


def _open(opts: RunOptions, cfg: SLAMConfig):
    from ..data import open_dataset

    start, stop = opts.frames
    max_frames = None if stop is None else stop - start
    scale = cfg.scale
    if cfg.image_width:
        width = open_dataset(opts.dataset, kind=opts.kind, check="exists", max_frames=1).size[1]
        scale = min(1.0, cfg.image_width / width)
    ds = open_dataset(
        opts.dataset, kind=opts.kind, scale=scale, start=start, max_frames=max_frames,
        on_bad_frame="skip" if opts.skip_bad_frames else "error",
    )
    have = ds.info.frames_available
    if stop is not None and have is not None and stop > have and not opts.resume:
        log(f"warning: --frames {start}:{stop} reaches past the sequence's {have} frames: running {start}:{have}",
            False)
    return ds


def load_run(run_dir: str | Path, dataset: str | None = None, device: str = "cpu"):
    """The SLAM of a finished ``slc2 run`` folder, restored from its final checkpoint (map, keyframe poses),
    over the same frames of its dataset (``dataset`` overrides the path recorded in the run, e.g. after a move).

    Returns:
        ``(slam, ds)``: the :class:`SLAM` (which sees the frames through its GT-free view) and the opened
        dataset itself, for evaluation.

    Raises:
        RunError: the folder holds no finished run. CheckpointError, DatasetError: as for ``--resume``.
    """
    run_dir = Path(run_dir)
    ck = load_checkpoint(run_dir)
    meta = ck["meta"]
    if not meta.get("finished"):
        raise RunError(f"{run_dir}: the run is not finished (resume it first)")
    kind = None
    info = run_dir / "run.json"
    if info.is_file():
        try:
            kind = json.loads(info.read_text()).get("kind")
        except ValueError:
            raise RunError(f"{info}: not readable JSON") from None
    cfg = load_config(meta["preset"], overrides=meta["config"])
    opts = RunOptions(dataset=dataset or meta["dataset"], kind=kind, frames=tuple(meta["frames"]),
                      skip_bad_frames=bool(meta["skip_bad_frames"]))
    ds = _open(opts, cfg)
    slam = SLAM(SLAMView(ds, align_first_gt=bool(meta["align_first_gt"])), cfg, seed=int(meta["seed"]), device=device)
    slam.load_state_dict(ck["state"])
    return slam, ds


def _write_keyframes(path: Path, frames: list[int], sources: list[int], stamps: np.ndarray, poses: np.ndarray) -> None:
    from ..geometry.se3 import pose_to_tq

    t, q = pose_to_tq(poses)
    rows = [" ".join([str(f), str(src)] + [f"{v:.9f}" for v in [st, *tk, *qk]])
            for f, src, st, tk, qk in zip(frames, sources, stamps, t, q)]
    atomic_write(path, "# frame source_index timestamp tx ty tz qx qy qz qw\n" + "\n".join(rows) + "\n")


def _versions() -> dict:
    from .._version import __version__

    return {"slc2": __version__, "torch": torch.__version__, "numpy": np.__version__, "python": platform.python_version()}


def _backends() -> dict:
    from .. import _backend

    rep = _backend.report()
    return {fam: b["default"] for fam, b in rep["backends"].items()}


def corrected_trajectory(slam: SLAM) -> bool:
    """``loop.correct: trajectory`` closed a loop: the world poses are no longer the map frame's."""
    return slam.cfg.loop.correct == "trajectory" and slam.loops is not None and bool(slam.loops.edges)


def mesh_source(slam: SLAM) -> str:
    """Where the run's mesh comes from: ``map`` (the online map, whose frame is the world unless
    ``loop.correct: trajectory`` closed a loop) or ``refit`` (``loop.refit_iters`` after such a loop)."""
    return "refit" if corrected_trajectory(slam) and slam.cfg.loop.refit_iters > 0 else "map"


def run_mesh(slam: SLAM, field, kf_poses: np.ndarray, cfg: SLAMConfig):
    """Marching cubes on ``field``'s SDF inside the keyframes' frusta at ``kf_poses [K, 4, 4]`` (the frame the
    field was fitted in), culled to what their depth observed, coloured by ColorNet (and labelled by SemNet) at
    the final vertices: a :class:`slc2.model.mesh.Mesh`."""
    from ..model.mesh import cull_to_depth, extract_mesh, observed_box

    h, w = slam.view.size
    depths = [d.numpy() for d in slam.kf_depths]
    views = [(slam.view.K, p, (h, w)) for p in kf_poses]
    box = observed_box(depths, slam.view.K, kf_poses, field.bounds, 2 * cfg.truncation)
    with torch.no_grad():
        device = field.lo.device
        mesh = extract_mesh(lambda x: field.sdf(x.float()), box, cfg.mesh.voxel_size, views=views,
                            max_view_depth=cfg.sampling.far, device=device)
        mesh = cull_to_depth(mesh, views, depths, margin=cfg.truncation)
        heads = [{k: v.cpu() for k, v in field(torch.from_numpy(c).float().to(device)).items()} for c in np.array_split(mesh.vertices, max(1, len(mesh.vertices) // 65536 + 1))]
    if len(mesh.vertices):
        rgb = torch.cat([o["rgb"] for o in heads]).numpy()
        mesh.colors = np.rint(np.clip(rgb, 0, 1) * 255).astype(np.uint8)
        if field.sem is not None:
            mesh.labels = torch.cat([o["logits"].argmax(-1) for o in heads]).numpy().astype(np.int32)
    return mesh


def _mesh(slam: SLAM, out: Path, cfg: SLAMConfig, quiet: bool = True) -> dict:
    """``mesh.ply`` (and ``mesh_semantic.ply``) of the online map, or of the map refitted at the world poses
    (:func:`mesh_source`)."""
    from ..model.mesh import label_colors, write_ply

    source = mesh_source(slam)
    if source == "refit":
        log(f"refitting the map to the loop-corrected poses ({cfg.loop.refit_iters} iterations) ...", quiet)
        field, poses = slam.refit(cfg.loop.refit_iters), slam.world_kf_poses().double().numpy()
    else:
        field, poses = slam.field, slam.kf_poses.double().numpy()
    mesh = run_mesh(slam, field, poses, cfg)
    write_ply(out / "mesh.ply", mesh)
    info = {"vertices": int(len(mesh.vertices)), "faces": int(len(mesh.faces)), "source": source}
    if field.sem is not None:
        labels = mesh.labels if mesh.labels is not None else np.zeros(0, np.int32)
        write_ply(out / "mesh_semantic.ply", mesh, colors=label_colors(labels))
        info["semantic"] = True
    return info


def out_of_bounds_fraction(slam: SLAM, step: int = 4, tol: float = 0.05) -> float:
    """Share of the keyframes' back-projected depth points (every ``step``-th pixel) more than ``tol`` metres
    outside the map's bounds: the hash grid clamps those, so a large share means the bounds were too small for
    the sequence (surfaces lying on a tight box, such as the synthetic scene's walls, sit within ``tol``)."""
    from ..geometry.overlap import make_view

    lo, hi = slam.field.bounds
    out = total = 0
    for depth, pose in zip(slam.kf_depths, slam.kf_poses.double().numpy()):
        world = make_view(depth.numpy(), slam.view.K, pose, step=step).points
        out += int((~((world >= lo - tol) & (world <= hi + tol)).all(axis=1)).sum())
        total += len(world)
    return out / max(total, 1)


def _plot_plain(path: Path, poses: np.ndarray) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5, 5))
    ax = fig.subplots()
    c = poses[:, :3, 3]
    ax.plot(c[:, 0], c[:, 2], "r-", lw=1.0, label="estimate")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title("trajectory (top-down, no ground truth)")
    ax.legend(loc="best", fontsize=8)
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=100, format="png")


def _metrics(ds, ids: list[int], stamps: np.ndarray, poses: np.ndarray, mesh_path: Path | None, out: Path, quiet: bool) -> dict | None:
    """ATE (and mesh metrics where the dataset has a GT mesh); None without GT poses."""
    from ..eval.trajectory import evaluate_trajectory, plot_trajectory

    gt_all = ds.poses()
    n_gt = int(np.isfinite(gt_all[ids]).all(axis=(1, 2)).sum())
    if n_gt < 3:
        if n_gt:
            log(f"only {n_gt} frames with ground truth: no metrics (ATE needs at least 3)", quiet)
        return None
    gt = Trajectory(ds.timestamps(), gt_all, source=str(ds.info.root))
    est = Trajectory(stamps, poses, source="estimate")
    ev = evaluate_trajectory(est, gt, align="se3")
    un = evaluate_trajectory(est, gt, align="none")
    m = {"ate_rmse_cm": ev.result.ate_rmse_m * 100.0, "ate_rmse_cm_unaligned": un.result.ate_rmse_m * 100.0,
         "frames": int(ev.result.pairs), "frames_without_gt": int(ev.result.excluded)}
    if ev.result.excluded:
        log(f"warning: {ev.result.excluded} of the {len(ids)} frames have no valid ground-truth pose (NaN or "
            f"infinite in the dataset): the ATE is over the other {ev.result.pairs}", False)
    plot_trajectory(ev, out / "trajectory.png", title=f"ATE {m['ate_rmse_cm']:.2f} cm")
    if mesh_path is not None and ds.info.mesh_path is not None and Path(ds.info.mesh_path).is_file():
        log("evaluating the mesh against the ground-truth mesh ...", quiet)
        m["mesh"] = mesh_metrics(ds, ids, poses[0], mesh_path)
    return m


def mesh_metrics(ds, ids: list[int], first_pose: np.ndarray, mesh_path: Path) -> dict:
    """Accuracy / completion of a run's mesh against the dataset's GT mesh (``evaluate_mesh``'s JSON), culled
    to every 10th frame's GT view; ``first_pose [4, 4]`` is the run's pose of frame ``ids[0]``."""
    from ..eval.datasets import Camera
    from ..eval.mesh import CullConfig, evaluate_mesh, load_mesh

    gt_all = ds.poses()
    rec = load_mesh(mesh_path)
    # The run's world is frame 0's camera (or GT's under --align-first-gt); frame 0's GT pose maps it to
    # GT's world, as Co-SLAM's evaluation does (a trajectory fit is ill-posed on short, straight paths).
    to_gt = gt_all[ids[0]] @ np.linalg.inv(first_pose)
    rec.vertices = (rec.vertices @ to_gt[:3, :3].T + to_gt[:3, 3]).astype(rec.vertices.dtype)
    cams = [Camera(ds.K, gt_all[i], ds.size) for i in ids[::10] if np.isfinite(gt_all[i]).all()]
    return evaluate_mesh(rec, ds.info.mesh_path, cull=CullConfig(cameras=cams)).to_json()


def _profile_table(prof: dict) -> str:
    rows = ["profile (ms per frame, share of wall time):"]
    for k, v in prof["phases"].items():
        rows.append(f"  phase {k:<22s} {v['ms_per_frame']:8.1f} ms  {100 * v['share']:5.1f} %")
    for k, v in prof["ops"].items():
        rows.append(f"  op    {k:<22s} {v['ms_per_frame']:8.1f} ms  {100 * v['share']:5.1f} %  (profiled frames)")
    return "\n".join(rows)


def check_seed(seed: int) -> None:
    """RunError naming ``--seed`` unless ``0 <= seed <= MAX_SEED``."""
    if not 0 <= int(seed) <= MAX_SEED:
        raise RunError(f"--seed: must be in [0, {MAX_SEED}], got {seed}")


def _depth_summary(ds, quiet: bool) -> None:
    """Log the first frame's depth range and median in metres; warn when the median is no indoor depth
    (outside :data:`PLAUSIBLE_DEPTH_M`), naming ``depth_scale`` and the value that would fit."""
    try:
        f = ds[0]
    except Exception:  # a bad first frame is the SLAM's to report, with its own message
        return
    ok = np.asarray(f.depth)[np.isfinite(f.depth) & (np.asarray(f.depth) > 0)]
    scale = getattr(ds.info, "depth_scale", None)
    at = f" at depth_scale {scale:g}" if scale else ""
    if not len(ok):
        log(f"warning: frame {f.index} has no valid depth{at}", False)
        return
    med = float(np.median(ok))
    log(f"depth of frame {f.index}: {ok.min():.2f}-{ok.max():.2f} m, median {med:.2f} m{at}", quiet)
    lo, hi = PLAUSIBLE_DEPTH_M
    if not lo <= med <= hi:
        hint = ""
        if scale:
            # a power of 10 (or TUM's 5000) that puts the median near 2 m
            fits = [c for c in (1.0, 10.0, 100.0, 1000.0, 5000.0, 6553.5, 10000.0) if lo <= med * scale / c <= hi]
            if fits:
                best = min(fits, key=lambda c: abs(np.log(med * scale / c / 2.0)))
                hint = f"; depth_scale {best:g} would give {med * scale / best:.2f} m"
        log(f"warning: the median depth {med:.3g} m{at} is outside the plausible indoor range {lo:g}-{hi:g} m: "
            f"is the dataset's depth_scale right?{hint}", False)


def _remove_leftovers(out: Path, created: bool) -> None:
    """Undo what a run that never reached its first checkpoint wrote (so a rerun finds an empty folder)."""
    from .run_folder import LEFTOVERS

    for name in LEFTOVERS:
        (out / name).unlink(missing_ok=True)
    if created:
        try:
            out.rmdir()
        except OSError:
            pass


def run_slam(opts: RunOptions) -> dict:
    """Run the SLAM as ``slc2 run`` does; returns ``run.json``'s content.

    A run stopped by Ctrl-C or SIGTERM writes the checkpoint of the frame reached and raises
    :class:`~slc2.app.run_folder.RunInterrupted` / ``RunTerminated`` naming the resume command; a bad frame
    after frames were processed leaves the checkpoint of the frames before it; a run that fails before its
    first checkpoint removes what it wrote (:mod:`slc2.app.run_folder`).
    """
    from .run_folder import folder_state, refusal

    out = Path(opts.out)
    ck = None
    command = list(opts.command) if opts.command else None
    if opts.resume:
        ck = load_checkpoint(out)
        meta = ck["meta"]
        cfg = load_config(meta["preset"], overrides=meta["config"])
        if meta["dataset"] != str(Path(opts.dataset).resolve()):
            raise RunError(f"--resume: {out} is a run of {meta['dataset']}, not of {opts.dataset}")
        if meta.get("finished") and (out / "run.json").is_file():
            raise RunError(f"--resume: the run in {out} is complete (nothing to resume)")
        opts.frames = tuple(meta["frames"])
        opts.seed, opts.align_first_gt = int(meta["seed"]), bool(meta["align_first_gt"])
        # --skip-bad-frames may be turned on at a resume (past the frame that stopped the run), not off
        opts.skip_bad_frames = bool(meta["skip_bad_frames"]) or opts.skip_bad_frames
        opts.preset = meta["preset"]
        # the original run's output choices hold for the rest of it
        opts.mesh, opts.views = bool(meta.get("mesh", opts.mesh)), int(meta.get("views", opts.views))
        opts.quiet = bool(meta.get("quiet", opts.quiet))
        commands = list(meta.get("commands", [])) + ([command] if command else [])
    else:
        check_seed(opts.seed)
        cfg = load_config(opts.preset, opts.config)
        if not opts.loop:
            import dataclasses

            cfg = dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop, enabled=False))
        commands = [command] if command else []
        state = folder_state(out)
        if not opts.overwrite_ok and refusal(out, state):
            raise RunError(refusal(out, state))
    threads = opts.threads or cfg.threads
    if threads:
        torch.set_num_threads(int(threads))
    created = not out.exists()
    wrote = False
    try:
        ds = _open(opts, cfg)
        view = SLAMView(ds, align_first_gt=opts.align_first_gt)
        slam = SLAM(view, cfg, seed=opts.seed, device=opts.device)
        n = len(ds)
        meta = {
            "dataset": str(Path(opts.dataset).resolve()), "preset": opts.preset, "config": config_to_dict(cfg),
            "frames": list(opts.frames), "seed": int(opts.seed), "align_first_gt": bool(opts.align_first_gt),
            "skip_bad_frames": bool(opts.skip_bad_frames), "mesh": bool(opts.mesh), "views": int(opts.views),
            "quiet": bool(opts.quiet), "commands": commands, "frames_total": n,
        }
        if ck is not None:
            slam.load_state_dict(ck["state"])
            if ck["meta"].get("finished"):
                log(f"finishing the outputs of {out} (all {n} frames were processed)", opts.quiet)
            else:
                log(f"resuming {out} at frame {slam.next_frame} of {n}", opts.quiet)
        else:
            out.mkdir(parents=True, exist_ok=True)
            for stale in OUTPUTS:
                (out / stale).unlink(missing_ok=True)  # an earlier run's files must not pass for this run's
            for tmp in out.glob(".*.tmp") if out.is_dir() else ():
                tmp.unlink(missing_ok=True)  # temp files of a killed run
            wrote = True
            atomic_write(out / "config.yaml", yaml.safe_dump(config_to_dict(cfg), sort_keys=False))
            _depth_summary(ds, opts.quiet)
        profiler = None
        if ck is not None and ck["meta"].get("finished"):
            wall, processed = float(ck["meta"].get("seconds", 0.0)), int(ck["meta"].get("frames_run", 0))
        else:
            profiler = OpProfiler() if opts.profile else None
            wall, processed = _track_all(slam, opts, cfg, out, meta, profiler)
    except BaseException:
        if wrote and not (out / "checkpoint.pt").exists():
            _remove_leftovers(out, created)
        raise
    return _finish(slam, ds, opts, cfg, out, meta, wall, processed, profiler)


def _track_all(slam: SLAM, opts: RunOptions, cfg: SLAMConfig, out: Path, meta: dict,
               profiler: OpProfiler | None) -> tuple[float, int]:
    """Every remaining frame, with checkpoints; ``(wall seconds, frames processed)``."""
    import signal

    from .run_folder import DeferredSignals, RunInterrupted, RunTerminated, resume_command

    n = meta["frames_total"]
    prog = Progress(n, opts.quiet, start=slam.next_frame)
    wall0 = time.perf_counter()
    every = cfg.checkpoint_every
    done_before = len(slam.frame_ids)

    def save() -> None:
        save_checkpoint(out, slam.state_dict(), {**meta, "next_frame": slam.next_frame})

    with DeferredSignals() as stop:
        while slam.next_frame < n:
            d, n_ids, n_skipped = slam.next_frame, len(slam.frame_ids), len(slam.skipped)
            try:
                if profiler is None:
                    rec = slam.step(skip_bad=opts.skip_bad_frames)
                else:
                    with profiler.frame(slam.next_frame, slam.timer.seconds):
                        rec = slam.step(skip_bad=opts.skip_bad_frames)
            except FrameError as exc:
                prog.close()
                if n_ids and len(slam.frame_ids) == n_ids:
                    # refused on reading, before it changed anything: the state is that of frame d
                    slam.next_frame = d
                    save()
                    raise RunError(f"{exc}; the run is saved at frame {d}: fix the frame and run "
                                   f"`{resume_command(out)}`, or skip it with "
                                   f"`{resume_command(out, '--skip-bad-frames')}`") from None
                if n_ids and (out / "checkpoint.pt").is_file():
                    raise RunError(f"{exc}; `{resume_command(out)}` continues from the last checkpoint") from None
                raise
            if len(slam.skipped) > n_skipped:
                src, why = slam.skipped[-1]
                log(f"warning: skipped frame {src}: {why}", False)
            prog.update(slam.next_frame, None if rec is None else rec["loss"])
            if opts.observer is not None and rec is not None:
                opts.observer.frame(slam, rec)
            if stop.signum is not None and slam.next_frame < n:
                prog.close()
                save()
                msg = (f"stopped at frame {slam.next_frame} of {n}; the run is saved: resume it with "
                       f"`{resume_command(out)}`")
                raise RunTerminated(msg) if stop.signum == signal.SIGTERM else RunInterrupted(msg)
            # A checkpoint right after frame 0 (the long first mapping) and then every `every` frames.
            if (slam.next_frame == 1 or (every and slam.next_frame % every == 0)) and slam.next_frame < n:
                save()
    prog.close()
    return time.perf_counter() - wall0, len(slam.frame_ids) - done_before


def _finish(slam: SLAM, ds, opts: RunOptions, cfg: SLAMConfig, out: Path, meta: dict, wall: float,
            processed: int, profiler: OpProfiler | None) -> dict:
    """The outputs of a run whose frames are all processed (also what ``--resume`` of an ``outputs``-state
    folder does): trajectory, keyframes, the final checkpoint, mesh, metrics, loop outputs, views, run.json."""
    poses = slam.poses()
    ids = slam.frame_ids
    all_stamps = ds.timestamps()
    stamps = all_stamps[ids]
    write_tum(out / "trajectory.txt", Trajectory(stamps, poses, source="estimate"))
    kf_ids = list(slam.kf_frames)  # dataset indices of the keyframes
    _write_keyframes(out / "keyframes.txt", kf_ids, [ds.source_index(k) for k in kf_ids], all_stamps[kf_ids],
                     slam.world_kf_poses().double().numpy())
    map_path = out / "trajectory_map.txt"
    if corrected_trajectory(slam):
        # The map frame's trajectory (tracking's; the mesh is in this frame): what the run is without its loops.
        write_tum(map_path, Trajectory(stamps, slam.map_poses(), source="map frame"))
    elif map_path.exists():
        map_path.unlink()
    save_checkpoint(out, slam.state_dict(), {**meta, "finished": True, "next_frame": slam.next_frame,
                                             "seconds": wall, "frames_run": processed})
    phases = dict(slam.timer.seconds)
    mesh_info = None
    if opts.mesh and cfg.mesh.enabled:
        t = time.perf_counter()
        log("extracting the mesh ...", opts.quiet)
        mesh_info = _mesh(slam, out, cfg, opts.quiet)
        phases["mesh"] = time.perf_counter() - t
    t = time.perf_counter()
    has_mesh = bool(mesh_info and mesh_info["faces"])
    metrics = _metrics(ds, ids, stamps, poses, out / "mesh.ply" if has_mesh else None, out, opts.quiet)
    phases["eval"] = time.perf_counter() - t
    if metrics is None:
        _plot_plain(out / "trajectory.png", poses)
    else:
        atomic_write(out / "metrics.json", json.dumps(metrics, indent=2) + "\n")
    t = time.perf_counter()
    loops = write_loop_outputs(out, slam, ds, ids, poses)  # loops.json, place_frames.txt, loops.png
    phases["loop_outputs"] = time.perf_counter() - t
    if opts.views:
        from ..slam.views import keyframe_views, save_views

        t = time.perf_counter()
        save_views(out / "views.npz", keyframe_views(slam, opts.views))
        phases["views"] = time.perf_counter() - t
    if opts.observer is not None:
        opts.observer.finish(slam, out)
    oob = out_of_bounds_fraction(slam)
    if oob > 0.01:
        log(f"warning: {oob:.1%} of the keyframes' depth lies outside the map bounds (clamped); raise "
            f"bounds.margin or give bounds.source: config", False)
    skipped = [{"source_index": int(i), "reason": r} for i, r in list(ds.info.skipped) + slam.skipped]
    report = {
        "fps": processed / wall if wall > 0 else 0.0,
        "seconds": wall,
        "frames": len(ids),
        "frames_run": processed,
        "frames_skipped": len(skipped),
        "skipped": skipped,
        "keyframes": len(slam.kf_frames),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "phases": {k: {"seconds": v, "ms_per_frame": 1000.0 * v / max(len(ids), 1)} for k, v in phases.items()},
        "bounds_source": slam.bounds_source,
        "bounds": slam.field.bounds.tolist(),
        "out_of_bounds_fraction": oob,
        "ray_store": {"rays": len(slam.store), "bytes": slam.store.nbytes},
        "tracking_iters_mean": float(np.mean([r["iters"] for r in slam.track_log[1:]] or [0])),
        "ms_per_track_iter": 1000.0 * phases.get("track", 0.0) / max(1, sum(r["iters"] for r in slam.track_log)),
        "ms_per_map_iter": 1000.0 * phases.get("map", 0.0) / max(1, slam.map_iters),
        "mesh": mesh_info,
        "backends": _backends(),
        "threads": torch.get_num_threads(),
        "peak_gpu_mb": (torch.cuda.max_memory_allocated() / 2**20) if opts.device == "cuda" else None,
        "device": opts.device,
        "preset": opts.preset,
        "seed": opts.seed,
        "resumed": bool(opts.resume),
        "report": bool(opts.views),
        "quiet": bool(opts.quiet),
        "versions": _versions(),
        "command": meta["commands"][0] if meta["commands"] else None,
        "commands": meta["commands"],
        "dataset": meta["dataset"],
        "kind": opts.kind,
        "start_frame": int(opts.frames[0]),
    }
    if loops is not None:
        report.update({"loops_detected": loops["loops_detected"], "loops_accepted": loops["loops_accepted"],
                       "loops": loops})
    if opts.observer is not None and hasattr(opts.observer, "report"):
        report["viewer"] = opts.observer.report(wall)
    if metrics is not None:
        report["metrics"] = metrics
    if profiler is not None:
        run_phases = {k: v for k, v in phases.items() if k not in ("eval", "views", "loop_outputs")}
        prof = profiler.report(run_phases, len(ids), wall + phases.get("mesh", 0.0))
        atomic_write(out / "profile.json", json.dumps(prof, indent=2) + "\n")
        log(_profile_table(prof), opts.quiet)
    atomic_write(out / "run.json", json.dumps(report, indent=2) + "\n")
    return report
