"""The SLAM loop (Co-SLAM's design): track every frame, store a keyframe every ``keyframe_every`` frames,
bundle-adjust map and keyframe poses every ``map_every`` frames.

Poses: keyframes hold c2w poses in the map frame (the one tracking and BA work in); every other frame is stored
relative to the last keyframe before it, so BA (and loop corrections) that move a keyframe move its frames too.
With ``loop.correct: trajectory`` each keyframe also holds the correction ``C_k`` from the map frame to the world
(identity until a loop is closed): the reported poses are ``C_k`` times the map-frame ones.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from torch.profiler import record_function

from ..geometry.overlap import make_view
from ..model.field import FieldConfig, SceneField
from .config import ConfigError, SLAMConfig
from .frames import FrameError, FrameTensors, SLAMView, to_tensors
from .keyframes import KeyframeStore
from .loops import LoopClosure
from .mapper import bundle_adjust, make_map_optimizer
from .tracker import track_frame

__all__ = ["SLAM", "estimate_bounds"]


def estimate_bounds(depth: np.ndarray, K: np.ndarray, c2w: np.ndarray, margin: float) -> np.ndarray:
    """Box around the back-projected valid depth of one frame and its camera centre, grown by ``margin``."""
    pts = np.vstack([make_view(depth, K, c2w).points, c2w[None, :3, 3]])
    return np.stack([pts.min(0) - margin, pts.max(0) + margin])


@dataclass
class PhaseTimer:
    """Wall-clock seconds per phase."""

    seconds: dict = field(default_factory=dict)

    def add(self, name: str, dt: float) -> None:
        self.seconds[name] = self.seconds.get(name, 0.0) + dt


class SLAM:
    """The running system on a GT-free view of a sequence.

    Args:
        view: the dataset as the SLAM may see it (:class:`SLAMView`).
        cfg: the configuration.
        seed: seeds every random draw (ray picks, jitter); a run is a deterministic function of it on the CPU.
        device: ``"cpu"`` or ``"cuda"``.
    """

    def __init__(self, view: SLAMView, cfg: SLAMConfig, seed: int = 0, device: str = "cpu") -> None:
        self.view, self.cfg, self.device = view, cfg, device
        self.seed = int(seed)
        nu = cfg.tracking.n_uniform
        self._track_sampling = cfg.sampling if nu < 0 else dataclasses.replace(cfg.sampling, n_uniform=nu)
        self.gen = torch.Generator().manual_seed(int(seed))
        self.seed_counter = int(seed) * 1_000_003
        self.K = torch.as_tensor(view.K, dtype=torch.float32, device=device)
        self.n_classes = len(view.class_names)
        self.field: SceneField | None = None
        self.map_opt = None
        self.store = KeyframeStore(cfg.mapping.store_fraction, cfg.mapping.store_max_rays)
        self.kf_poses = torch.empty(0, 4, 4)  # map frame
        self.kf_corr = torch.empty(0, 4, 4)  # C_k: map frame -> world of each keyframe (loop.correct: trajectory)
        self.kf_frames: list[int] = []
        self.kf_depths: list[torch.Tensor] = []  # each keyframe's depth map (mesh culling, overlap tests)
        self.frame_kf: list[int] = []  # keyframe id each processed frame is anchored to
        self.rel_poses: list[torch.Tensor] = []  # pose of each frame relative to its keyframe
        self.tracked: list[torch.Tensor] = []  # each frame's world pose when it was tracked (keyframes: created)
        self.track_log: list[dict] = []
        self.bounds_source = ""
        self.timer = PhaseTimer()
        self.next_frame = 0
        self.map_iters = 0
        self.frame_ids: list[int] = []  # dataset index of each processed frame
        self.skipped: list[tuple[int, str]] = []
        self.loops = LoopClosure(cfg.loop, seed) if cfg.loop.enabled else None  # slam/loops.py
        self.loop_velocity: torch.Tensor | None = None  # the last frame-to-frame motion before a loop correction
        self.hold_poses_until = -1  # BA keeps the keyframe poses fixed before this frame (after a loop)
        self._odo_prev: tuple[int, FrameTensors] | None = None  # tracking.init odometry: the last frame read

    # ------------------------------------------------------------------ poses
    def pose(self, i: int) -> torch.Tensor:
        """Map-frame c2w ``[4, 4]`` of processed frame ``i`` (tracking's; :meth:`poses` gives the world's)."""
        return self.kf_poses[self.frame_kf[i]] @ self.rel_poses[i]

    def world_kf_poses(self) -> torch.Tensor:
        """``[K, 4, 4]`` keyframe c2w in the world (the map-frame poses under their loop corrections)."""
        return self.kf_corr @ self.kf_poses

    def poses(self) -> np.ndarray:
        """``float64 [N, 4, 4]`` world c2w of every processed frame, as reported (``mapping.frame_poses`` says how
        a frame between two keyframes follows their BA and loop corrections)."""
        return self._frame_poses(self.world_kf_poses())

    def map_poses(self) -> np.ndarray:
        """``float64 [N, 4, 4]`` c2w of every processed frame in the map frame (where the field holds what the
        frame saw; the same as :meth:`poses` unless ``loop.correct: trajectory`` closed a loop)."""
        return self._frame_poses(self.kf_poses)

    def _frame_poses(self, kf_poses: torch.Tensor) -> np.ndarray:
        if not self.rel_poses:
            return np.zeros((0, 4, 4))
        kf = kf_poses[torch.as_tensor(self.frame_kf)]
        anchored = (kf @ torch.stack(self.rel_poses)).double()
        if self.cfg.mapping.frame_poses == "interpolate" and len(self.tracked) == len(self.rel_poses):
            anchored = self._interpolated(anchored)
        return anchored.numpy()

    def _interpolated(self, anchored: torch.Tensor) -> torch.Tensor:
        """Each frame's correction since it was tracked, interpolated on SE(3) between its keyframe's
        (``D_a = T_now T_then^-1``, the anchored pose times the tracked one's inverse) and the next keyframe's
        (``D_b``, since its creation) by the frame's place between them: ``D_a Exp(t Log(D_a^-1 D_b)) T_tracked``.
        Frames after the last keyframe keep ``D_a`` (the anchored pose)."""
        from ..geometry.lie import matrix_to_pose7, se3_exp_matrix, se3_log

        tracked = torch.stack(self.tracked).double()
        corr = anchored @ torch.linalg.inv(tracked)  # D_a of every frame
        pos = {f: i for i, f in enumerate(self.frame_ids)}
        a = torch.as_tensor(self.frame_kf)
        kf_d = torch.as_tensor(self.kf_frames, dtype=torch.float64)
        d = torch.as_tensor(self.frame_ids, dtype=torch.float64)
        # Frames with a next keyframe that are not keyframes themselves.
        between = (a + 1 < len(self.kf_frames)) & (d != kf_d[a])
        out = anchored.clone()
        if not bool(between.any()):
            return out
        i = between.nonzero()[:, 0]
        nxt = a[i] + 1
        kf_corr = corr[torch.as_tensor([pos[f] for f in self.kf_frames])]  # a keyframe's D: since its creation
        t = (d[i] - kf_d[a[i]]) / (kf_d[nxt] - kf_d[a[i]])
        step = se3_log(matrix_to_pose7(torch.linalg.inv(corr[i]) @ kf_corr[nxt]))
        out[i] = corr[i] @ se3_exp_matrix(t[:, None] * step) @ tracked[i]
        return out

    def _next_seed(self, n: int = 1) -> int:
        s = self.seed_counter
        self.seed_counter += n
        return s

    # ------------------------------------------------------------------ setup
    def _init_map(self, ft: FrameTensors, c2w0: np.ndarray) -> None:
        bcfg = self.cfg.bounds
        src = bcfg.source
        if src == "auto":
            src = "dataset" if (self.view.align_first_gt and self.view.bounds is not None) else "estimate"
        if src == "dataset":
            if self.view.bounds is None:
                raise ConfigError("bounds.source: 'dataset' but the dataset has no bounds")
            bounds = np.asarray(self.view.bounds, np.float64) + np.array([[-1.0], [1.0]]) * bcfg.dataset_margin
            # The dataset's bounds are in its world frame; a run that starts at identity is in another.
            if not self.view.align_first_gt:
                raise ConfigError("bounds.source: 'dataset' needs --align-first-gt (the run's frame is the dataset's)")
        elif src == "config":
            bounds = np.array([bcfg.min, bcfg.max], np.float64)
        else:
            bounds = estimate_bounds(ft.depth.cpu().numpy(), self.view.K, c2w0, bcfg.margin)
        if not np.all(bounds[1] > bounds[0]):
            raise ConfigError(f"bounds: empty box {bounds.tolist()}")
        self.bounds_source = src
        fcfg = self.cfg.field
        if fcfg.n_classes == 0 and self.n_classes:
            fcfg = FieldConfig(**{**fcfg.__dict__, "n_classes": self.n_classes})
        elif fcfg.n_classes and fcfg.n_classes < self.n_classes:
            raise ConfigError(f"field.n_classes: {fcfg.n_classes} is below the dataset's {self.n_classes} classes "
                              "(0 takes them from the dataset)")
        torch.manual_seed(self._next_seed())
        try:
            self.field = SceneField(fcfg, bounds).to(self.device)
        except ValueError as exc:  # the hash grid rejects what the config ranges cannot see (e.g. box size)
            raise ConfigError(f"field: {exc}") from None
        self.map_opt = make_map_optimizer(self.field, self.cfg.mapping)

    # ------------------------------------------------------------------ one frame
    def step(self, skip_bad: bool = False) -> dict | None:
        """Process the next dataset frame; returns its tracking record (None when it was skipped).

        A frame that cannot be used (unreadable pixels, NaN or negative depth, no valid depth) raises
        :class:`FrameError` naming it, or with ``skip_bad`` is recorded in ``skipped`` and left out of the
        trajectory (never renumbered: outputs carry each frame's own timestamp and index).
        """
        from ..data.errors import DatasetError

        d = self.next_frame
        self.next_frame = d + 1
        t0 = time.perf_counter()
        try:
            raw = self.view[d]
            ft = to_tensors(raw, self.device, far=self.cfg.sampling.far)
        except (DatasetError, FrameError) as exc:
            if not skip_bad or (d == 0):
                raise FrameError(str(exc)) from None
            self.skipped.append((self.view.source_index(d), str(exc)))
            return None
        self.timer.add("read", time.perf_counter() - t0)
        cfg = self.cfg
        i = len(self.frame_ids)
        self.frame_ids.append(d)
        if i == 0:
            first = self.view.first_pose() if d == 0 else None
            if self.view.align_first_gt and first is None:
                raise FrameError(f"frame {d}: --align-first-gt but frame 0 has no valid ground-truth pose")
            c2w0 = first if first is not None else np.eye(4)
            self._init_map(ft, c2w0)
            pose = torch.as_tensor(c2w0, dtype=torch.float32)
            self._add_keyframe(ft, pose, d)
            t1 = time.perf_counter()
            self.kf_poses, loss = self._ba(ft, pose, cfg.mapping.first_iters, optimize_poses=False)
            self.timer.add("map", time.perf_counter() - t1)
            self._loop(ft, d)
            rec = {"frame": d, "loss": loss, "iters": 0}
        else:
            t1 = time.perf_counter()
            prev = self.pose(i - 1)
            motion = self._odometry(ft) if cfg.tracking.init == "odometry" else None
            if motion is not None:
                init = prev @ motion
                self.loop_velocity = None
            elif self.loop_velocity is not None:  # a loop just moved the last frames unequally: their motion before it
                init = prev @ self.loop_velocity
                self.loop_velocity = None
            elif i >= 2:
                init = prev @ (torch.linalg.inv(self.pose(i - 2)) @ prev)
            else:
                init = prev
            recent = [r["loss"] for r in self.track_log[-10:] if "first_loss" in r]
            ref = float(np.median(recent)) if recent else None
            with record_function("slc2.track"):
                res = track_frame(self.field, ft, init, cfg.tracking, self._track_sampling, cfg.loss,
                                  cfg.sharpness, cfg.truncation, self.gen, loss_ref=ref)
            pose = res.c2w
            if not bool(torch.isfinite(pose).all()):
                # Checked once per frame here, so the kernels need no per-call validation.
                raise FrameError(f"frame {d}: tracking diverged (non-finite pose); the map or the input is broken")
            self.timer.add("track", time.perf_counter() - t1)
            rec = {"frame": d, "loss": res.loss, "first_loss": res.first_loss, "iters": res.iters}
            if d % cfg.mapping.map_every == 0 and cfg.mapping.iters:
                # BA before the frame joins the store (Co-SLAM's order): its rays enter once, as the current frame.
                t3 = time.perf_counter()
                # After a loop the map is refitted to the corrected poses first: moving the poses as well would
                # pull them back towards the map, which still holds the surfaces where the drift put them.
                poses_too = cfg.mapping.optimize_poses and d >= self.hold_poses_until
                self.kf_poses, _ = self._ba(ft, pose, cfg.mapping.iters, poses_too)
                self.timer.add("map", time.perf_counter() - t3)
            t2 = time.perf_counter()
            if d % cfg.mapping.keyframe_every == 0:
                self._add_keyframe(ft, pose, d)
            else:
                self._anchor(pose)
            self.timer.add("keyframe", time.perf_counter() - t2)
            if d % cfg.mapping.keyframe_every == 0:
                rec["loop"] = self._loop(ft, d)
        self.track_log.append(rec)
        return rec

    def _odometry(self, ft: FrameTensors) -> torch.Tensor | None:
        """``tracking.init: odometry``: the motion from the last processed frame to ``ft`` (None where the
        odometry fails). The last frame's images are kept; after a resume they are read again from the dataset,
        so a resumed run starts its next frame from the same guess as an uninterrupted one."""
        from .odometry import relative_motion

        last = self.frame_ids[-2]
        if self._odo_prev is not None and self._odo_prev[0] == last:
            prev = self._odo_prev[1]
        else:
            prev = to_tensors(self.view[last], self.device, far=self.cfg.sampling.far)
        self._odo_prev = (self.frame_ids[-1], ft)
        with record_function("slc2.odometry"):
            return relative_motion(prev, ft)

    def _add_keyframe(self, ft: FrameTensors, pose: torch.Tensor, i: int) -> None:
        self.tracked.append(pose.detach().cpu().float().clone())
        self.store.add(ft, len(self.kf_frames), self.gen)
        self.kf_depths.append(ft.depth.cpu())
        self.kf_poses = torch.cat([self.kf_poses, pose[None].float()])
        # A new keyframe lies where the last correction put the map frame.
        corr = self.kf_corr[-1:] if len(self.kf_corr) else torch.eye(4)[None]
        self.kf_corr = torch.cat([self.kf_corr, corr.float()])
        self.kf_frames.append(i)
        self.frame_kf.append(len(self.kf_frames) - 1)
        self.rel_poses.append(torch.eye(4))

    def _loop(self, ft: FrameTensors, d: int) -> bool:
        """Loop closure on the keyframe just added (``slam/loops.py``); True when a loop was accepted."""
        if self.loops is None:
            return False
        i = len(self.frame_ids) - 1
        before = torch.linalg.inv(self.pose(i - 1)) @ self.pose(i) if i >= 1 else None
        closed = self.loops.on_keyframe(self, ft, len(self.kf_frames) - 1, d) is not None
        if closed and self.cfg.loop.correct == "map":  # a trajectory correction leaves the map frame as it was
            self.loop_velocity = before
            self.hold_poses_until = d + self.cfg.loop.hold_poses_frames
        return closed

    def _anchor(self, pose: torch.Tensor) -> None:
        self.tracked.append(pose.detach().cpu().float().clone())
        k = len(self.kf_frames) - 1
        self.frame_kf.append(k)
        self.rel_poses.append(torch.linalg.inv(self.kf_poses[k]) @ pose)

    def _ba(self, ft, pose, iters, optimize_poses):
        self.map_iters += iters
        cfg = self.cfg
        with record_function("slc2.map"):
            return bundle_adjust(
                self.field, self.map_opt, self.store, self.kf_poses, self.K, ft, pose, iters, cfg.mapping,
                cfg.sampling, cfg.loss, cfg.sharpness, cfg.truncation, self.gen, self._next_seed(iters),
                optimize_poses,
            )

    def refit(self, iters: int, world: bool = True) -> SceneField:
        """A new map fitted from scratch to the stored keyframe rays at the keyframes' world poses (``world``;
        else at their map-frame poses), ``iters`` bundle-adjustment iterations with the poses held: the map
        the loop-corrected trajectory implies, which the online map (in the map frame) is not once
        ``loop.correct: trajectory`` has closed a loop. Deterministic in the run's seed; the run is unchanged."""
        cfg = self.cfg
        torch.manual_seed(self.seed * 1_000_003 + 999_983)
        field = SceneField(self.field.cfg, np.asarray(self.field.bounds)).to(self.device)
        opt = make_map_optimizer(field, cfg.mapping)
        gen = torch.Generator().manual_seed(self.seed * 1_000_003 + 999_979)
        poses = self.world_kf_poses() if world else self.kf_poses
        bundle_adjust(field, opt, self.store, poses, self.K, None, None, int(iters), cfg.mapping, cfg.sampling,
                      cfg.loss, cfg.sharpness, cfg.truncation, gen, self.seed * 1_000_003 + 999_961, False)
        return field

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        """Everything needed to continue bit for bit (tensors and plain Python only: ``weights_only`` loads)."""
        return {
            "next_frame": self.next_frame,
            "frame_ids": list(self.frame_ids),
            "skipped": [list(x) for x in self.skipped],
            "field": self.field.state_dict(),
            "field_cfg": dict(self.field.cfg.__dict__),
            "bounds": torch.as_tensor(self.field.bounds),
            "bounds_source": self.bounds_source,
            "map_opt": self.map_opt.state_dict(),
            "store": self.store.state_dict(),
            "kf_poses": self.kf_poses,
            "kf_corr": self.kf_corr,
            "kf_frames": list(self.kf_frames),
            "kf_depths": torch.stack(self.kf_depths) if self.kf_depths else torch.empty(0),
            "frame_kf": list(self.frame_kf),
            "rel_poses": torch.stack(self.rel_poses) if self.rel_poses else torch.empty(0, 4, 4),
            "tracked": torch.stack(self.tracked) if self.tracked else torch.empty(0, 4, 4),
            "gen": self.gen.get_state(),
            "seed_counter": self.seed_counter,
            "map_iters": self.map_iters,
            "track_log": self.track_log,
            "phases": dict(self.timer.seconds),
            "loops": self.loops.state_dict() if self.loops is not None else None,
            "loop_velocity": self.loop_velocity if self.loop_velocity is not None else torch.empty(0),
            "hold_poses_until": self.hold_poses_until,
        }

    def load_state_dict(self, s: dict) -> None:
        self.field = SceneField(FieldConfig(**s["field_cfg"]), s["bounds"].numpy()).to(self.device)
        self.field.load_state_dict(s["field"])
        self.map_opt = make_map_optimizer(self.field, self.cfg.mapping)
        self.map_opt.load_state_dict(s["map_opt"])
        self.store.load_state_dict(s["store"])
        self.kf_poses = s["kf_poses"]
        corr = s.get("kf_corr")  # absent from checkpoints before loop.correct: no corrections
        self.kf_corr = corr if corr is not None else torch.eye(4).expand(len(self.kf_poses), 4, 4).clone()
        self.kf_frames = list(s["kf_frames"])
        self.kf_depths = list(s["kf_depths"].unbind(0)) if len(s["kf_frames"]) else []
        self.frame_kf = list(s["frame_kf"])
        self.rel_poses = list(s["rel_poses"].unbind(0))
        tracked = s.get("tracked")  # absent from checkpoints before mapping.frame_poses: frames stay anchored
        self.tracked = list(tracked.unbind(0)) if tracked is not None else []
        self.gen.set_state(s["gen"])
        self.seed_counter = int(s["seed_counter"])
        self.map_iters = int(s["map_iters"])
        self.track_log = list(s["track_log"])
        self.timer.seconds = dict(s["phases"])
        self.bounds_source = s["bounds_source"]
        self.next_frame = int(s["next_frame"])
        self.frame_ids = list(s["frame_ids"])
        self.skipped = [tuple(x) for x in s["skipped"]]
        if self.loops is not None and s.get("loops") is not None:
            self.loops.load_state_dict(s["loops"])
        lv = s.get("loop_velocity")
        self.loop_velocity = lv if lv is not None and lv.numel() else None
        self.hold_poses_until = int(s.get("hold_poses_until", -1))
