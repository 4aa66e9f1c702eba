"""``synthesize``: build the world, fly the camera, render and write a Replica-layout sequence atomically.

Output folder (readable back with ``slc2.data.open_dataset``)::

    results/frame000000.jpg   colour, JPEG quality 95, 4:4:4, baseline (fixed encoder settings)
    results/depth000000.png   uint16 depth, 6553.5 units per metre (NICE-SLAM's Replica scale)
    semantic/semantic000000.png  uint8 class ids (255 = none), ids index scene.json's class_names
    traj.txt                  one c2w per line, 16 numbers, OpenCV camera axes
    mesh.ply                  ground-truth mesh (faces inside the rooms), per-vertex colour and class id ("label")
    scene.json                class names, bounds, intrinsics, depth scale, generator parameters

Same seed and configuration give the same bytes (no timestamps, fixed encoders, seeded noise).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import sys
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ...geometry.overlap import frame_overlap, make_view
from ..imageio import write_color_jpg, write_depth_png, write_labels_png
from .path import HANDHELD, camera_path
from .tour import tour_path
from .render import PRESETS, Renderer, SensorNoise, noise_problem
from .scene import CLASS_NAMES, SceneLayout, build_scene

DEPTH_SCALE = 6553.5
GENERATOR_VERSION = 2  # 2: handheld-speed camera path (speed, turn_rate_deg)


@dataclass
class SynthConfig:
    """Parameters of the synthetic sequence.

    Attributes:
        seed: drives every random choice (layout details, textures, noise).
        rooms: number of rooms in a row, joined by doorways.
        frames: number of frames.
        width, height: image size (pixels).
        hfov_deg: horizontal field of view; ``fx = fy``, principal point at the image centre.
        noise: sensor effects (``SensorNoise`` or a preset name: "none", "light", "kinect").
        second_pass: walk the loop, turn around smoothly, walk it back looking the other way.
        speed: the most the camera moves between two frames (m; handheld RGB-D at 30 Hz: 1-2 cm).
        turn_rate_deg: the most the camera rotates between two frames (degrees; handheld: under 2).
        ssaa: colour supersampling per axis (1 = one ray per pixel).
        blur_sigma: lens blur of the colour images, pixels (0 = none).
        jpeg_quality: JPEG quality of the colour images.
        layout: room sizes (``rooms`` overrides ``layout.rooms``).
        tour_rings, tour_lanes: non-empty: the camera walks :func:`.tour.tour_path` (these rings, in order)
            instead of the loop of :mod:`.path`, and ``frames`` (at most the tour's length) takes its first
            frames. Set by the benchmark scenarios (:mod:`.scenarios`).
        scenario: the scenario's name, recorded in ``scene.json`` ("" for none).
    """

    seed: int = 0
    rooms: int = 2
    frames: int = 300
    width: int = 320
    height: int = 240
    hfov_deg: float = 80.0
    noise: SensorNoise | str = "none"
    second_pass: bool = False
    speed: float = HANDHELD["speed"]
    turn_rate_deg: float = HANDHELD["turn_rate_deg"]
    ssaa: int = 1
    blur_sigma: float = 0.5
    jpeg_quality: int = 95
    layout: SceneLayout = field(default_factory=SceneLayout)
    tour_rings: tuple = ()
    tour_lanes: tuple = ()
    scenario: str = ""

    def resolved_noise(self) -> SensorNoise:
        if isinstance(self.noise, SensorNoise):
            return self.noise
        if self.noise not in PRESETS:
            raise ValueError(f"unknown noise preset {self.noise!r} (known: {', '.join(PRESETS)})")
        return PRESETS[self.noise]

    def validate(self) -> None:
        """ValueError naming the first field out of range (``"frames must be >= 2, got 0"``)."""
        checks = (("seed", self.seed >= 0, ">= 0"), ("rooms", self.rooms >= 1, ">= 1"),
                  ("frames", self.frames >= 2, ">= 2"), ("width", self.width >= 8, ">= 8"),
                  ("height", self.height >= 8, ">= 8"), ("hfov_deg", 20.0 <= self.hfov_deg <= 120.0, "in [20, 120]"),
                  ("ssaa", self.ssaa >= 1, ">= 1"), ("blur_sigma", self.blur_sigma >= 0, ">= 0"),
                  ("jpeg_quality", 1 <= self.jpeg_quality <= 100, "in [1, 100]"),
                  ("speed", 0.0 < self.speed <= 0.5, "in (0, 0.5] m per frame"),
                  ("turn_rate_deg", 0.0 < self.turn_rate_deg <= 45.0, "in (0, 45] degrees per frame"))
        for name, ok, want in checks:
            if not ok:
                raise ValueError(f"{name} must be {want}, got {getattr(self, name)}")
        problem = noise_problem(self.resolved_noise())
        if problem:
            raise ValueError(f"noise {problem}")
        # Depth is stored as uint16 at DEPTH_SCALE units per metre: farther readings would be clipped to the
        # largest code and come back as a wrong (too near) depth instead of "no measurement".
        top = 65535 / DEPTH_SCALE
        max_depth = self.resolved_noise().max_depth
        if not 0.0 < max_depth <= top:
            raise ValueError(f"noise max_depth must be in (0, {top:g}] m (16-bit depth at {DEPTH_SCALE} units "
                             f"per metre), got {max_depth}")

        if self.tour_rings:
            n = len(scene_and_path(self, scene=False)[1])
            if self.frames > n:
                raise ValueError(f"frames must be <= {n} (the length of the {self.scenario or 'tour'} walk), "
                                 f"got {self.frames}")

    def intrinsics(self) -> np.ndarray:
        fx = 0.5 * self.width / np.tan(np.radians(self.hfov_deg) / 2)
        return np.array([[fx, 0.0, (self.width - 1) / 2], [0.0, fx, (self.height - 1) / 2], [0.0, 0.0, 1.0]])


#: Peak memory of :func:`synthesize`, measured with /usr/bin/time (maxrss) on 2026-12-15: about 165 MB of
#: fixed cost, 36 MB per room (geometry, textures and their mipmaps, the ray-casting structure) and 290 bytes
#: per rendered ray (``width * height * ssaa^2``); the constants below round those up. Frames stream to disk;
#: only their poses stay in memory (1 KB per frame covers the camera path's arrays).
_MEM_FIXED, _MEM_PER_ROOM, _MEM_PER_RAY, _MEM_PER_FRAME = 250e6, 40e6, 320.0, 1e3
#: Disk per frame and pixel: 1.96 bytes measured (colour JPEG + depth PNG + labels PNG, kinect noise, 320x240).
_DISK_PER_PIXEL = 2.5


def scene_and_path(cfg: SynthConfig, scene: bool = True):
    """``(Scene or None, poses float64 [F, 4, 4])`` of ``cfg``: the world and the camera's whole walk (a tour
    is returned in full; :func:`synthesize` writes its first ``cfg.frames`` frames)."""
    layout = SceneLayout(**{**asdict(cfg.layout), "rooms": cfg.rooms})
    if cfg.tour_rings:
        poses = tour_path(layout, list(cfg.tour_rings), list(cfg.tour_lanes), speed=cfg.speed,
                          turn_rate_deg=cfg.turn_rate_deg)
    else:
        poses = camera_path(layout, cfg.frames, second_pass=cfg.second_pass, speed=cfg.speed,
                            turn_rate_deg=cfg.turn_rate_deg)
    return (build_scene(cfg.seed, layout) if scene else None), poses


def exposure_gains(cfg: SynthConfig, layout: SceneLayout, poses: np.ndarray) -> np.ndarray:
    """``float64 [F]`` colour gain of each frame: each room's gain (``1 +- noise.exposure``, seeded), eased
    in over 0.5 m either side of each doorway by the camera's x (all ones when ``exposure`` is 0)."""
    ex = cfg.resolved_noise().exposure
    if ex <= 0:
        return np.ones(len(poses))
    room_gain = 1.0 + ex * np.random.default_rng([cfg.seed, 3]).uniform(-1.0, 1.0, layout.rooms)
    x = poses[:, 0, 3]
    g = np.full(len(poses), room_gain[0])
    for r in range(1, layout.rooms):
        u = np.clip((x - (r * layout.length - 0.5)) / 1.0, 0.0, 1.0)
        g += (room_gain[r] - room_gain[r - 1]) * u * u * (3 - 2 * u)
    return g


def estimate_memory_bytes(cfg: SynthConfig) -> float:
    """Peak bytes of memory :func:`synthesize` needs for ``cfg``."""
    return (_MEM_FIXED + _MEM_PER_ROOM * cfg.rooms + _MEM_PER_RAY * cfg.width * cfg.height * cfg.ssaa**2
            + _MEM_PER_FRAME * cfg.frames)


def estimate_disk_bytes(cfg: SynthConfig) -> float:
    """Bytes of disk the output of ``cfg`` takes, about (the mesh, a few MB, aside)."""
    return _DISK_PER_PIXEL * cfg.width * cfg.height * cfg.frames


def write_ply(path: Path, vertices: np.ndarray, colours: np.ndarray, labels: np.ndarray, triangles: np.ndarray):
    """Binary little-endian PLY with ``x y z`` float, ``red green blue`` uchar, ``label`` int per vertex."""
    vdt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1"),
                    ("label", "<i4")])
    v = np.empty(len(vertices), vdt)
    v["x"], v["y"], v["z"] = vertices[:, 0], vertices[:, 1], vertices[:, 2]
    v["red"], v["green"], v["blue"] = colours[:, 0], colours[:, 1], colours[:, 2]
    v["label"] = labels
    fdt = np.dtype([("n", "u1"), ("i", "<i4", (3,))])
    f = np.empty(len(triangles), fdt)
    f["n"] = 3
    f["i"] = triangles
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment slc2 synthetic world; label = class id\n"
        f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty int label\n"
        f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(v.tobytes())
        fh.write(f.tobytes())


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Read a mesh written by :func:`write_ply`: ``(vertices [V,3], colours [V,3], labels [V], triangles [T,3])``."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    head = data[:end].decode("ascii").splitlines()
    nv = int(next(s for s in head if s.startswith("element vertex")).split()[-1])
    nf = int(next(s for s in head if s.startswith("element face")).split()[-1])
    vdt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1"),
                    ("label", "<i4")])
    fdt = np.dtype([("n", "u1"), ("i", "<i4", (3,))])
    v = np.frombuffer(data, vdt, nv, end)
    f = np.frombuffer(data, fdt, nf, end + nv * vdt.itemsize)
    xyz = np.stack([v["x"], v["y"], v["z"]], -1).astype(np.float64)
    rgb = np.stack([v["red"], v["green"], v["blue"]], -1)
    return xyz, rgb, v["label"].astype(np.int32), f["i"].astype(np.int64)


def interior_mesh(scene) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The triangles inside the rooms' bounds (the outer faces of walls, floor and ceiling slabs can never be
    seen, and would count as missed surface in completion metrics), with unused vertices dropped.

    Returns:
        ``(vertices [V, 3], colours uint8 [V, 3], labels int32 [V], triangles [T, 3])``.
    """
    lo, hi = scene.bounds
    cent = scene.vertices[scene.triangles].mean(axis=1)
    keep = np.all((cent >= lo - 1e-6) & (cent <= hi + 1e-6), axis=1)
    tris = scene.triangles[keep]
    used = np.unique(tris)
    remap = np.full(len(scene.vertices), -1, np.int64)
    remap[used] = np.arange(len(used))
    return scene.vertices[used], scene.vertex_colour()[used], scene.vertex_class()[used], remap[tris]


def _progress(i: int, n: int, quiet: bool) -> None:
    if quiet:
        return
    if i == n or i % max(1, n // 20) == 0:
        if sys.stderr.isatty():  # one updating line on a terminal, separate lines in a log
            print(f"\rslc2 synth: frame {i}/{n}", end="\n" if i == n else "", file=sys.stderr, flush=True)
        else:
            print(f"slc2 synth: frame {i}/{n}", file=sys.stderr, flush=True)


def _temp_prefix(out: Path, kind: str, pid: int) -> str:
    # The writer's pid is in the name so a later run can tell a dead run's leftovers from a live one's.
    return f".{out.name}.{kind}-{pid}-"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temps(out: Path) -> list[Path]:
    """Remove the hidden ``.NAME.tmp-PID-*`` / ``.NAME.old-PID-*`` folders next to ``out`` whose writing process
    is gone (killed by SIGKILL or a power cut; SIGTERM and SIGINT clean up themselves). Folders of a live
    process are left alone. Returns the folders removed."""
    removed = []
    if not out.parent.is_dir():
        return removed
    pattern = re.compile(rf"^\.{re.escape(out.name)}\.(?:tmp|old)-(?:(\d+)-)?")
    for p in out.parent.iterdir():
        m = pattern.match(p.name)
        if m is None or not p.is_dir():
            continue
        pid = m.group(1)
        if pid is not None and _pid_alive(int(pid)):
            continue
        shutil.rmtree(p, ignore_errors=True)
        removed.append(p)
    return removed


def synthesize(out_dir: str | Path, config: SynthConfig | None = None, *, overwrite: bool = False,
               quiet: bool = True) -> Path:
    """Generate a synthetic RGB-D sequence into ``out_dir`` (see the module docstring for the layout).

    Args:
        out_dir: folder to create. It must not exist unless ``overwrite``.
        config: parameters; default :class:`SynthConfig()` (2 rooms, 300 frames, 320x240).
        overwrite: replace an existing ``out_dir``.
        quiet: no progress lines on stderr.

    Returns:
        ``out_dir``. Everything is written into a temporary sibling folder first and renamed at the end, so
        a failure leaves nothing behind.
    """
    cfg = config or SynthConfig()
    cfg.validate()
    out = Path(out_dir)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: already exists (pass overwrite=True / --force)")
    made = [p for p in (out.parent, *out.parent.parents) if not p.exists()]  # removed again on failure
    out.parent.mkdir(parents=True, exist_ok=True)
    layout = SceneLayout(**{**asdict(cfg.layout), "rooms": cfg.rooms})
    noise = cfg.resolved_noise()
    K = cfg.intrinsics()

    remove_stale_temps(out)
    tmp = Path(tempfile.mkdtemp(prefix=_temp_prefix(out, "tmp", os.getpid()), dir=out.parent))
    try:
        scene, poses = scene_and_path(cfg)
        poses = poses[:cfg.frames]
        gains = exposure_gains(cfg, layout, poses)
        renderer = Renderer(scene, K, cfg.width, cfg.height, ssaa=cfg.ssaa, blur_sigma=cfg.blur_sigma)
        (tmp / "results").mkdir()
        (tmp / "semantic").mkdir()
        noise_rng = np.random.default_rng([cfg.seed, 1])
        views = []
        for i, pose in enumerate(poses):
            rgb, depth, sem = renderer.render(pose, noise, noise_rng, prev_c2w=poses[i - 1] if i else None,
                                              gain=float(gains[i]))
            if cfg.tour_rings and i % REVISIT_STEP == 0:
                # half resolution (pixel centres stay at integer coordinates: K halves exactly)
                # exact depth within the sensor's range: the surfaces the camera can see from there
                half = np.diag([0.5, 0.5, 1.0]) @ K
                exact = renderer.render(pose)[1][::2, ::2]
                views.append(make_view(np.where(exact <= noise.max_depth, exact, 0.0), half, pose, step=2))
            write_color_jpg(tmp / "results" / f"frame{i:06d}.jpg", rgb, cfg.jpeg_quality)
            write_depth_png(tmp / "results" / f"depth{i:06d}.png", depth, DEPTH_SCALE)
            write_labels_png(tmp / "semantic" / f"semantic{i:06d}.png", sem)
            _progress(i + 1, len(poses), quiet)
        with open(tmp / "traj.txt", "w") as fh:
            for p in poses:
                fh.write(" ".join(f"{x:.10e}" for x in p.reshape(-1)) + "\n")
        write_ply(tmp / "mesh.ply", *interior_mesh(scene))
        if cfg.tour_rings:
            rev = revisits(views, REVISIT_STEP, reach=2 * noise.max_depth)
            (tmp / "revisits.json").write_text(json.dumps(rev, indent=1) + "\n")
        meta = {
            "format": "slc2-synth",
            "class_names": CLASS_NAMES,
            "bounds": scene.bounds.tolist(),
            "mesh": "mesh.ply",
            "depth_scale": DEPTH_SCALE,
            "frames": int(cfg.frames),
            "intrinsics": {"width": cfg.width, "height": cfg.height, "fx": float(K[0, 0]), "fy": float(K[1, 1]),
                           "cx": float(K[0, 2]), "cy": float(K[1, 2])},
            "rooms": [{"min": [r * layout.length, 0.0, 0.0], "max": [(r + 1) * layout.length, layout.width,
                                                                      layout.height]} for r in range(layout.rooms)],
            "objects": scene.objects,
            "scenario": cfg.scenario,
            "generator": {"name": "slc2.data.synth", "version": GENERATOR_VERSION,
                          "config": {**asdict(cfg), "noise": asdict(noise), "layout": asdict(layout)}},
        }
        (tmp / "scene.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
        os.chmod(tmp, 0o755)
        _swap_in(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        for p in made:  # innermost first; a folder something else wrote into since stays
            try:
                p.rmdir()
            except OSError:
                break
        raise
    return out


#: Keyframe spacing of the revisit list, the most frames apart a revisit can be called "the same place" from
#: (:data:`REVISIT_MIN_LAG`) and the overlap it needs (the loop-closure validation's measure and threshold).
REVISIT_STEP, REVISIT_MIN_LAG, REVISIT_MIN_OVERLAP = 5, 300, 0.3


def revisits(views: list, step: int, min_lag: int = REVISIT_MIN_LAG, min_overlap: float = REVISIT_MIN_OVERLAP,
             reach: float = 20.0) -> dict:
    """The true revisits among keyframe-spaced exact-depth views (``views[k]`` is frame ``k * step``): every
    pair more than ``min_lag`` frames apart whose GT depth overlap (:func:`slc2.geometry.overlap.frame_overlap`)
    is at least ``min_overlap``: ``{"pairs": [[i, j, overlap], ...], "step", "min_lag", "min_overlap"}``.
    ``reach``: twice the farthest depth in the views (cameras farther apart see no common surface)."""
    pos = np.array([v.c2w[:3, 3] for v in views])
    pairs = []
    for b in range(len(views)):
        for a in range(b):
            if (b - a) * step <= min_lag:
                break
            if np.linalg.norm(pos[a] - pos[b]) > reach:
                continue
            o = frame_overlap(views[a], views[b])
            if o >= min_overlap:
                pairs.append([a * step, b * step, round(o, 4)])
    pairs.sort()
    return {"pairs": pairs, "step": step, "min_lag": min_lag, "min_overlap": min_overlap}


def _swap_in(tmp: Path, out: Path) -> None:
    """Rename ``tmp`` to ``out``, replacing an existing ``out``; interrupted between the two renames (a signal),
    the old ``out`` is put back, so the target always holds one complete sequence or none."""
    if not out.exists():
        os.replace(tmp, out)
        return
    trash = Path(tempfile.mkdtemp(prefix=_temp_prefix(out, "old", os.getpid()), dir=out.parent))
    try:
        os.replace(out, trash / "old")
        os.replace(tmp, out)
    except BaseException:
        if not out.exists() and (trash / "old").exists():
            os.replace(trash / "old", out)
        raise
    finally:
        shutil.rmtree(trash, ignore_errors=True)
