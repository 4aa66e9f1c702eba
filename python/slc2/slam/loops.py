"""The SLAM side of loop closure: runs ``slc2.loop`` on every new keyframe and applies what it returns.

Per keyframe (after bundle adjustment, once it has joined the keyframe list):

1. labels (``semantics_source``) and the stratified samples of its valid depth;
2. its place in the hierarchy (covisible / place frame, anchor) by overlap under the estimated poses;
3. a query: descriptors of every place frame from the current map, top-k retrieval, validation, ICP (against
   the place frame's depth, or the place's keyframes fused into a TSDF: ``edge_target``), and
   for the first candidate that passes all, the pose graph. ``correct: map``: the corrected keyframe poses are
   applied (through the anchors) and ``ba_iters`` bundle-adjustment iterations follow; ``correct:
   trajectory``: a pose graph over every keyframe and every loop so far sets each keyframe's map-to-world
   correction, and the map, its frame and the tracking are left as they were. Descriptors read the codes at
   the map-frame poses; validation and ICP start from the world poses;
4. a new place frame joins the database and the codebook is updated (warm start).

Every hypothesis is logged (``loops.json``). Only estimated poses are used.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from ..geometry.overlap import make_view
from ..loop.closer import (
    LoopEdge, close_loop, close_trajectory, correction_chi2, icp_edge, loop_information, propagate,
)
from ..loop.config import LoopConfig
from ..loop.detector import (
    PlaceDatabase, query_descriptor, render_labels, sample_frame, shortlist_and_retrieve, transform, validate,
)
from ..loop.fusion import fuse_window, fused_surface
from ..loop.sampling import dominant_azimuth, geometric_labels
from .keyframes import KeyframeHierarchy

__all__ = ["LoopClosure", "frame_labels", "label_axes", "resolve_source"]


def label_axes(first_depth: np.ndarray, K: np.ndarray, first_pose: np.ndarray) -> tuple[np.ndarray, float]:
    """The geometric labels' frame, from the first keyframe: world "up" ``[3]`` (its camera -y, OpenCV's y
    points down) and the wall direction ``azimuth0`` (its :func:`dominant_azimuth` about that up)."""
    up = -np.asarray(first_pose, np.float64)[:3, 1]
    return up, float(dominant_azimuth(first_depth, K, first_pose, up))


def resolve_source(cfg: LoopConfig, has_semnet: bool) -> str:
    """``auto`` -> ``rendered`` with SemNet, else ``geometric``."""
    if cfg.semantics_source == "auto":
        return "rendered" if has_semnet else "geometric"
    return cfg.semantics_source


def frame_labels(field, ft, K: np.ndarray, pose: np.ndarray, source: str, up: np.ndarray | None,
                 azimuth0: float = 0.0) -> np.ndarray:
    """``int64 [H, W]`` sampling regions of a frame (``ft``: :class:`slc2.slam.frames.FrameTensors`) for a
    resolved ``source``: zeros (``random``), the input masks, :func:`geometric_labels` under the estimated
    ``pose [4, 4]`` about the world ``up [3]`` with wall quadrants from ``azimuth0`` (the first keyframe's
    :func:`dominant_azimuth`), or SemNet's argmax at the back-projected depth (``rendered``; -1 where the
    depth is invalid)."""
    depth = ft.depth.cpu().numpy()
    if source == "random":
        return np.zeros(depth.shape, np.int64)
    if source == "input":
        if ft.labels is None:
            raise ValueError(f"frame {ft.index}: semantics source 'input' but the frame has no semantic mask")
        return ft.labels.cpu().numpy()
    if source == "geometric":
        return geometric_labels(depth, ft.rgb.cpu().numpy(), K, pose, up, azimuth0=azimuth0)
    if source != "rendered":
        raise ValueError(f"unknown semantics source {source!r}")
    v = make_view(depth, K, pose)
    lab = np.full(depth.shape, -1, np.int64)
    lab[depth > 0] = render_labels(field, torch.from_numpy(v.points).float()).numpy()
    return lab


def travelled(kf_poses: torch.Tensor) -> np.ndarray:
    """``float64 [N]``: estimated camera path length (m) from the first keyframe to each keyframe."""
    c = kf_poses[:, :3, 3].double().numpy()
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])


class LoopClosure:
    """Hierarchy, place database and loop log of one run."""

    def __init__(self, cfg: LoopConfig, seed: int) -> None:
        self.cfg = cfg
        self.seed = int(seed)
        self.hier = KeyframeHierarchy(cfg.tau_covis, cfg.tau_place, cfg.depth_tol, cfg.overlap_step)
        self.db = PlaceDatabase()
        self.log: list[dict] = []
        self.queries = 0
        self.detect_ms: list[float] = []  # per query
        self.last_accept = -(10 ** 9)
        self.up: np.ndarray | None = None  # world "up" for the geometric labels: frame 0's camera -y
        self.azimuth0 = 0.0  # the first keyframe's wall direction (geometric labels' quadrants)
        self.edges: list[LoopEdge] = []  # every accepted loop edge (the trajectory pose graph's)

    # ------------------------------------------------------------------ labels
    def _labels(self, slam, ft, pose: np.ndarray, source: str) -> np.ndarray:
        return frame_labels(slam.field, ft, slam.view.K, pose, source, self.up, self.azimuth0)

    def _place_labels(self, slam, world: torch.Tensor, stored: torch.Tensor, source: str) -> torch.Tensor:
        # SemNet keeps learning: rendered labels are re-read at query time like the codes.
        return render_labels(slam.field, world) if source == "rendered" else stored

    # ------------------------------------------------------------------ one keyframe
    def on_keyframe(self, slam, ft, kf: int, frame: int) -> dict | None:
        """Run the loop layer for the keyframe ``kf`` just added (dataset frame ``frame``); returns the
        accepted loop's record or None."""
        cfg, K = self.cfg, slam.view.K
        timer = slam.timer
        t0 = time.perf_counter()
        poses = slam.kf_poses.double().numpy()
        pose = poses[kf]
        if self.up is None:
            self.up, self.azimuth0 = label_axes(ft.depth.cpu().numpy(), K, pose)
        source = resolve_source(cfg, slam.field.sem is not None)
        depth = ft.depth.cpu().numpy()
        labels = self._labels(slam, ft, pose, source)
        samples = sample_frame(depth, K, labels, cfg, self.seed * 1_000_003 + frame)

        def view_of(k):
            return make_view(slam.kf_depths[k].numpy(), K, poses[k], step=cfg.overlap_step)

        covis, place, _ = self.hier.classify(kf, make_view(depth, K, pose, step=cfg.overlap_step), view_of)
        self.hier.add(kf, covis, place)
        timer.add("loop_keyframes", time.perf_counter() - t0)
        accepted = None
        if len(self.db) and self.db.centres is not None and frame - self.last_accept >= cfg.cooldown:
            accepted = self._query(slam, ft, kf, frame, samples, source)
        if place:
            t1 = time.perf_counter()
            self.db.add(kf, frame, samples)
            self.db.update_codebook(slam.field, slam.kf_poses, cfg, self.seed + len(self.db))
            timer.add("loop_codebook", time.perf_counter() - t1)
        return accepted

    def _query(self, slam, ft, kf: int, frame: int, samples, source: str) -> dict | None:
        cfg, K, timer = self.cfg, slam.view.K, slam.timer
        t0 = time.perf_counter()
        self.queries += 1
        kfp = slam.kf_poses  # map frame: where the codes (and SemNet's labels) are
        wp = slam.world_kf_poses()  # validation and ICP: the poses under the loop corrections so far
        q_pose = kfp[kf]
        q_map = transform(samples.points, q_pose.float())
        q_labels = render_labels(slam.field, q_map) if source == "rendered" else samples.labels
        q_world = transform(samples.points, wp[kf].float())
        qd = query_descriptor(slam.field, samples, q_pose, self.db.centres, cfg)
        travel = travelled(kfp)
        allowed = None
        if cfg.min_travel_m > 0:
            allowed = torch.tensor([float(travel[kf] - travel[k]) >= cfg.min_travel_m for k in self.db.kf])
        cands = shortlist_and_retrieve(slam.field, self.db, qd, kfp, frame, cfg, allowed)
        poses = wp.double().numpy()
        q_depth = ft.depth.cpu().numpy()
        checked = []
        for p, dist in cands:
            pk = self.db.kf[p]
            sel = self.db.group == p
            p_labels = self._place_labels(slam, transform(self.db.points[sel], kfp[pk].float()),
                                          self.db.labels[sel], source)
            p_world = transform(self.db.points[sel], wp[pk].float())
            v = validate(q_depth, slam.kf_depths[pk].numpy(), K, poses[kf], poses[pk], q_world, q_labels,
                         p_world, p_labels, cfg)
            checked.append((p, pk, dist, v))
            if v["ok"]:
                break
        t_detect = time.perf_counter() - t0
        timer.add("loop_detect", t_detect)
        self.detect_ms.append(1000.0 * t_detect)
        accepted = None
        for p, pk, dist, v in checked:
            rec = {"query_frame": int(frame), "place_frame": int(self.db.frames[p]), "query_keyframe": int(kf),
                   "place_keyframe": int(pk), "descriptor_distance": dist, "overlap": v["overlap"],
                   "semantic_agreement": v["semantic"], "semantic_points": v["semantic_points"],
                   "semantics_source": source, "travel_m": float(travel[kf] - travel[pk]),
                   "detect_ms": 1000.0 * t_detect, "detected": bool(v["ok"]),
                   "accepted": False}
            if v["ok"]:
                accepted = self._close(slam, ft, kf, pk, rec)
            else:
                rec["rejected"] = v["rejected"]
            self.log.append(rec)
        return accepted

    def _close(self, slam, ft, kf: int, pk: int, rec: dict) -> dict | None:
        cfg, K, timer = self.cfg, slam.view.K, slam.timer
        t0 = time.perf_counter()
        poses = slam.world_kf_poses().double().numpy()
        eye = np.eye(4)
        src = make_view(ft.depth.cpu().numpy(), K, eye).points
        rel = np.linalg.inv(poses[pk]) @ poses[kf]
        if cfg.edge_target == "fused":
            window = fuse_window(slam.kf_frames, pk, rec["query_frame"], cfg.fuse_window, cfg.exclude_recent)
            pts = fused_surface([slam.kf_depths[k].numpy() for k in window], poses[window], K, poses[kf],
                                cfg.fuse_voxel)
            tgt = pts @ rel[:3, :3].T + rel[:3, 3]  # query camera -> place camera
            rec["fused_keyframes"] = len(window)
        else:
            tgt = make_view(slam.kf_depths[pk].numpy(), K, eye).points
        icp = icp_edge(src, tgt, rel, cfg)
        t_icp = time.perf_counter() - t0
        timer.add("loop_icp", t_icp)
        rec.update({"icp_fitness": icp.fitness, "icp_rmse": icp.rmse, "icp_correspondences": icp.correspondences,
                    "icp_correction_m": icp.correction_m, "icp_correction_deg": icp.correction_deg,
                    "icp_correction_chi2": correction_chi2(icp, cfg), "icp_transform": icp.transform.tolist(),
                    "icp_constraint": icp.constraint,
                    "icp_ms": 1000.0 * t_icp})
        if icp.rejected:
            rec["rejected"] = icp.rejected
            return None
        t1 = time.perf_counter()
        if cfg.correct == "trajectory":
            self.edges.append(LoopEdge(int(pk), int(kf), icp.transform, loop_information(icp, cfg)))
            mp = slam.kf_poses.double().numpy()
            solve = close_trajectory(mp, poses, self.edges, cfg)
            new = solve.poses
            slam.kf_corr = torch.from_numpy(new @ np.linalg.inv(mp)).to(slam.kf_corr.dtype)
            nodes = list(range(len(new)))
        else:
            nodes = [c for c in self.hier.covisible if c >= pk and c != kf] + [kf]
            solve = close_loop(poses[nodes], icp, cfg)
            new = propagate(poses, np.asarray(self.hier.anchors), dict(zip(nodes, solve.poses)))
            slam.kf_poses = torch.from_numpy(new).to(slam.kf_poses.dtype)
        t_pgo = time.perf_counter() - t1
        timer.add("loop_pgo", t_pgo)
        t2 = time.perf_counter()
        if cfg.ba_iters and cfg.correct == "map":  # a trajectory correction leaves the map as it was built
            poses_too = cfg.ba_poses and slam.cfg.mapping.optimize_poses
            slam.kf_poses, _ = slam._ba(ft, slam.kf_poses[kf].clone(), cfg.ba_iters, poses_too)
        t_ba = time.perf_counter() - t2
        timer.add("loop_ba", t_ba)
        moved = np.linalg.norm(new[:, :3, 3] - poses[:, :3, 3], axis=1)
        rec.update({"accepted": True, "pgo_nodes": len(nodes), "pgo_cost_before": solve.cost_before,
                    "pgo_cost_after": solve.cost_after, "pgo_iterations": solve.iterations,
                    "pgo_update_ms": 1000.0 * t_pgo, "ba_ms": 1000.0 * t_ba, "max_keyframe_shift_m": float(moved.max())})
        self.last_accept = rec["query_frame"]
        return rec

    # ------------------------------------------------------------------ state
    def summary(self) -> dict:
        acc = [r for r in self.log if r["accepted"]]
        det = [r for r in self.log if r["detected"]]
        return {
            "loops_detected": len(det), "loops_accepted": len(acc), "queries": self.queries,
            "place_frames": len(self.db), "covisible_frames": len(self.hier.covisible),
            "detect_ms_per_query": float(np.mean(self.detect_ms)) if self.detect_ms else None,
            "detect_ms_max": float(np.max(self.detect_ms)) if self.detect_ms else None,
            "pgo_update_ms_per_loop": float(np.mean([r["pgo_update_ms"] for r in acc])) if acc else None,
            "icp_ms_per_loop": float(np.mean([r["icp_ms"] for r in det])) if det else None,
            "ba_ms_per_loop": float(np.mean([r["ba_ms"] for r in acc])) if acc else None,
        }

    def state_dict(self) -> dict:
        return {"hier": self.hier.state_dict(), "db": self.db.state_dict(), "log": list(self.log),
                "queries": self.queries, "detect_ms": list(self.detect_ms), "last_accept": self.last_accept,
                "up": torch.as_tensor(self.up if self.up is not None else np.zeros(0)), "azimuth0": self.azimuth0,
                "edges": [{"place": e.place, "query": e.query, "transform": torch.from_numpy(e.transform),
                           "information": torch.from_numpy(e.information)} for e in self.edges]}

    def load_state_dict(self, s: dict) -> None:
        self.hier.load_state_dict(s["hier"])
        self.db.load_state_dict(s["db"])
        self.log, self.queries, self.last_accept = list(s["log"]), int(s["queries"]), int(s["last_accept"])
        self.detect_ms = list(s["detect_ms"])
        self.up = s["up"].numpy() if s["up"].numel() else None
        self.azimuth0 = float(s.get("azimuth0", 0.0))
        self.edges = [LoopEdge(int(e["place"]), int(e["query"]), e["transform"].numpy(), e["information"].numpy())
                      for e in s.get("edges", [])]
