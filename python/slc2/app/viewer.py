"""The optional live or recorded 3-D view of a run, streamed with rerun-sdk (``pip install 'slc2[viewer]'``).

:class:`RerunStream` is an observer of :func:`slc2.app.pipeline.run_slam` (``RunOptions.observer``): after every
frame it logs, on the ``frame`` timeline (dataset frame index),

* ``world/camera`` (the current pose, ``Transform3D`` camera-to-world) with ``world/camera/image`` (``Pinhole``,
  OpenCV axes) and ``.../rgb``, ``.../depth``, ``.../semantics`` (the current input frame, every
  ``image_every`` frames),
* ``render/rgb``, ``render/depth`` (the map rendered at the current pose),
* ``world/trajectory`` (camera centres so far), ``world/keyframes`` (keyframe centres after BA),
* ``world/mesh`` (a coarse mesh of the map at each mapping checkpoint, every ``checkpoint_every`` frames, and
  the run's final ``mesh.ply`` at the end),
* ``world/place_frames`` and ``world/loops/accepted`` / ``world/loops/rejected`` through :meth:`log_loops`
  (called at the end with the run's ``loops.json`` where the loop closure wrote one; loop code may call it
  as hypotheses arrive).

Everything is in the map frame (the mesh's and the renders'); with ``loop.correct: trajectory`` the reported
trajectory (``trajectory.txt``) is that frame under the loop corrections, and the final mesh, trajectory and
keyframes are in the world where the mesh was refitted (``loop.refit_iters``).

Cost: the cheap items (pose, trajectory, keyframes) are logged on every frame; the costly ones (input
images, renders, meshes) only while the stream's measured time stays under ``budget`` (default 4 %) of the
run's elapsed time, so the stream costs the run < 5 % whatever the machine. ``report()`` gives the measured
share, written to ``run.json`` ``viewer``.

The SLAM never imports this module; without rerun installed only these flags fail (one line, exit 2).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

__all__ = ["RerunStream", "ViewerError", "rerun_available", "rrd_entities"]


class ViewerError(RuntimeError):
    """The viewer cannot be set up (rerun missing, bad address or file): one line for the user."""


def rerun_available() -> bool:
    try:
        import rerun  # noqa: F401
    except ImportError:
        return False
    return True


def _rerun():
    try:
        import rerun as rr
    except ImportError:
        raise ViewerError("needs the optional rerun-sdk: pip install 'slc2[viewer]' (or pip install rerun-sdk)") from None
    return rr


class RerunStream:
    """Stream a run to rerun sinks (a spawned viewer, a viewer at an address, an ``.rrd`` file).

    Args:
        spawn: start a local rerun viewer and stream to it.
        connect: gRPC address of a running viewer, e.g. ``rerun+http://127.0.0.1:9876/proxy``.
        record: ``.rrd`` file to save the stream into (written under a temp name, renamed by :meth:`close`).
        image_every: frames between input-image logs.
        budget: largest share of the run's elapsed time the costly items may take.
        render_width: width of the rendered views (pixels).
        mesh_voxel: voxel size (m) of the checkpoint meshes (coarse: they are previews).
    """

    def __init__(self, spawn: bool = False, connect: str | None = None, record: str | os.PathLike | None = None,
                 image_every: int = 5, budget: float = 0.04, render_width: int = 80, mesh_voxel: float = 0.08) -> None:
        rr = _rerun()
        if not (spawn or connect or record):
            raise ViewerError("nothing to stream to: give spawn, connect or record")
        self.rr = rr
        self.rec = rr.RecordingStream("slc2")
        sinks = []
        self.record = None if record is None else Path(record)
        self._tmp = None
        if spawn:
            try:
                rr.spawn(connect=False)
            except Exception as exc:  # no viewer binary, no display
                raise ViewerError(f"--viewer: could not start the rerun viewer ({exc})") from None
            sinks.append(rr.GrpcSink())
        if connect:
            try:
                sinks.append(rr.GrpcSink(url=connect))
            except Exception as exc:
                raise ViewerError(f"--viewer-connect: {connect!r} is not a rerun address ({exc})") from None
        if self.record is not None:
            self._tmp = self.record.with_name(f".{self.record.name}.tmp-{os.getpid()}.rrd")
            sinks.append(rr.FileSink(str(self._tmp)))
        try:
            self.rec.set_sinks(*sinks)
        except ValueError as exc:  # e.g. --viewer and --viewer-connect naming the same address
            raise ViewerError(f"cannot stream to these sinks ({exc})") from None
        self.image_every, self.budget = max(1, int(image_every)), float(budget)
        self.render_width, self.mesh_voxel = int(render_width), float(mesh_voxel)
        self.t0 = time.perf_counter()
        self.spent = 0.0
        self.counts = {"frames": 0, "images": 0, "renders": 0, "meshes": 0, "skipped_for_budget": 0}
        self._last_cost = {"images": 0.0, "render": 0.0, "mesh": 0.0}
        self._pinhole_logged = False

    # ------------------------------------------------------------------ throttle
    def _afford(self, item: str) -> bool:
        """Whether a costly item, at its last measured cost, keeps the stream within its budget."""
        elapsed = time.perf_counter() - self.t0
        ok = self.spent + self._last_cost[item] <= self.budget * elapsed
        if not ok:
            self.counts["skipped_for_budget"] += 1
        return ok

    # ------------------------------------------------------------------ the observer protocol
    def frame(self, slam, record: dict) -> None:
        """Log what changed after one processed frame (called by ``run_slam``)."""
        t = time.perf_counter()
        rr, rec = self.rr, self.rec
        d = int(record["frame"])
        i = len(slam.frame_ids) - 1
        rec.set_time("frame", sequence=d)
        pose = slam.pose(i).double().numpy()  # map frame: the renders and the mesh are the map's
        rec.log("world/camera", rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
        if not self._pinhole_logged:
            h, w = slam.view.size
            rec.log("world/camera/image", rr.Pinhole(image_from_camera=np.asarray(slam.view.K), resolution=[w, h]),
                    static=True)
            self._pinhole_logged = True
        self.counts["frames"] += 1
        if d % self.image_every == 0 or i == 0:
            self._images(slam, d)
            rec.log("world/trajectory", rr.LineStrips3D([slam.map_poses()[:, :3, 3]], colors=[[230, 60, 40]]))
            rec.log("world/keyframes", rr.Points3D(slam.kf_poses[:, :3, 3].double().numpy(), colors=[[40, 120, 230]],
                                                   radii=0.02))
            self._render(slam, pose, d)
        every = slam.cfg.checkpoint_every
        if (i == 0 or (every and slam.next_frame % every == 0)) and self._afford("mesh"):
            self._mesh_checkpoint(slam)
        self.spent += time.perf_counter() - t

    def finish(self, slam, out: str | os.PathLike | None = None) -> None:
        """The final trajectory, keyframes, mesh and loops (called by ``run_slam`` after its outputs)."""
        t = time.perf_counter()
        rr, rec = self.rr, self.rec
        from .pipeline import mesh_source

        # The final mesh of a run refitted after its loops is in the world: so are the final trajectory and keyframes.
        world = mesh_source(slam) == "refit"
        poses = slam.poses() if world else slam.map_poses()
        kf = slam.world_kf_poses() if world else slam.kf_poses
        rec.log("world/trajectory", rr.LineStrips3D([poses[:, :3, 3]], colors=[[230, 60, 40]]))
        rec.log("world/keyframes", rr.Points3D(kf[:, :3, 3].double().numpy(), colors=[[40, 120, 230]], radii=0.02))
        if out is not None:
            out = Path(out)
            if (out / "mesh.ply").is_file():
                self._log_mesh_file(out / "mesh.ply")
            loops = out / "loops.json"
            if loops.is_file():
                try:
                    hyps = json.loads(loops.read_text()).get("loops", [])
                except (OSError, ValueError, AttributeError):
                    hyps = []
                centres = {int(f): poses[k, :3, 3] for k, f in enumerate(slam.frame_ids)}
                self.log_loops(hyps, centres, _read_place_frames(out / "place_frames.txt"))
        self.spent += time.perf_counter() - t

    def log_loops(self, hypotheses: list[dict], centres: dict[int, np.ndarray], place_frames: list[int] = ()) -> None:
        """Loop edges (``loops.json`` hypotheses: ``query_frame``, ``place_frame``, ``accepted``) between camera
        centres (``{frame: [3]}``) and the place frames; the hook for the loop closure to call live."""
        rr, rec = self.rr, self.rec
        for name, want, colour in (("accepted", True, [40, 200, 60]), ("rejected", False, [200, 40, 40])):
            strips = [np.stack([centres[int(h["query_frame"])], centres[int(h["place_frame"])]])
                      for h in hypotheses if bool(h.get("accepted")) == want
                      and int(h.get("query_frame", -1)) in centres and int(h.get("place_frame", -1)) in centres]
            if strips:
                rec.log(f"world/loops/{name}", rr.LineStrips3D(strips, colors=[colour]))
        pts = [centres[int(f)] for f in place_frames if int(f) in centres]
        if pts:
            rec.log("world/place_frames", rr.Points3D(np.stack(pts), colors=[[250, 200, 0]], radii=0.03))

    # ------------------------------------------------------------------ costly items
    def _images(self, slam, d: int) -> None:
        if not self._afford("images"):
            return
        t = time.perf_counter()
        rr, rec = self.rr, self.rec
        f = slam.view[d]
        rec.log("world/camera/image/rgb", rr.Image(np.asarray(f.rgb)))
        rec.log("world/camera/image/depth", rr.DepthImage(np.asarray(f.depth, np.float32), meter=1.0))
        if f.semantics is not None:
            rec.log("world/camera/image/semantics", rr.SegmentationImage((np.asarray(f.semantics).clip(-1) + 1).astype(np.uint16)))
        self.counts["images"] += 1
        self._last_cost["images"] = time.perf_counter() - t

    def _render(self, slam, pose: np.ndarray, d: int) -> None:
        if not self._afford("render"):
            return
        import torch

        from ..slam.views import render_view

        t = time.perf_counter()
        cfg = slam.cfg
        f = slam.view[d]
        r = render_view(slam.field, slam.K, torch.as_tensor(pose, dtype=torch.float32),
                        np.asarray(f.depth, np.float32), cfg.sampling, cfg.sharpness, cfg.truncation,
                        max_width=self.render_width)
        self.rec.log("render/rgb", self.rr.Image(r["rgb"]))
        self.rec.log("render/depth", self.rr.DepthImage(r["depth"], meter=1.0))
        self.counts["renders"] += 1
        self._last_cost["render"] = time.perf_counter() - t

    def _mesh_checkpoint(self, slam) -> None:
        import torch

        from ..model.mesh import extract_mesh, observed_box

        t = time.perf_counter()
        field = slam.field
        h, w = slam.view.size
        poses = slam.kf_poses.double().numpy()
        views = [(slam.view.K, p, (h, w)) for p in poses]
        box = observed_box([d.numpy() for d in slam.kf_depths], slam.view.K, poses, field.bounds,
                           2 * slam.cfg.truncation)
        with torch.no_grad():
            mesh = extract_mesh(lambda x: field.sdf(x.float()), box, self.mesh_voxel, views=views,
                                max_view_depth=slam.cfg.sampling.far, device=field.lo.device,
                                color_fn=lambda x: field(x.float(), semantics=False)["rgb"])
        if len(mesh.faces):
            self.rec.log("world/mesh", self.rr.Mesh3D(vertex_positions=mesh.vertices, triangle_indices=mesh.faces,
                                                      vertex_colors=mesh.colors))
            self.counts["meshes"] += 1
        self._last_cost["mesh"] = time.perf_counter() - t

    def _log_mesh_file(self, path: Path) -> None:
        from .report import _read_mesh

        m = _read_mesh(path)
        if m is not None:
            v, f, c = m
            self.rec.log("world/mesh", self.rr.Mesh3D(vertex_positions=v.astype(np.float32), triangle_indices=f,
                                                      vertex_colors=c))
            self.counts["meshes"] += 1

    # ------------------------------------------------------------------ end
    def report(self, wall: float) -> dict:
        """Measured cost: seconds in the stream and their share of the run's wall time, and what was logged."""
        return {"seconds": self.spent, "share_of_run": self.spent / max(wall, 1e-9), "budget": self.budget,
                **self.counts, "record": None if self.record is None else str(self.record)}

    def close(self, ok: bool = True) -> None:
        """Flush and detach the sinks; the ``.rrd`` gets its final name only after a run that finished."""
        try:
            self.rec.flush()
            self.rec.disconnect()
        finally:
            if self._tmp is not None and self._tmp.exists():
                if ok:
                    os.replace(self._tmp, self.record)
                else:
                    self._tmp.unlink()


def _read_place_frames(path: Path) -> list[int]:
    """Frame indices from ``place_frames.txt`` (the first integer of each non-comment line)."""
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        parts = line.split("#", 1)[0].split()
        if parts:
            try:
                out.append(int(float(parts[0])))
            except ValueError:
                continue
    return out


def rrd_entities(path: str | os.PathLike) -> dict[str, int]:
    """Entity path -> number of rows logged, read back with rerun's own loader (``rerun.chunk.RrdReader``)."""
    _rerun()
    from rerun.chunk import RrdReader

    store = RrdReader(str(path)).store()
    out = {str(e): 0 for e in store.schema().entity_paths()}
    summary = store.summary()
    for line in summary.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[1].startswith("rows="):
            out[parts[0]] = out.get(parts[0], 0) + int(parts[1].split("=", 1)[1])  # one line per chunk
    return out
