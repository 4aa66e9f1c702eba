"""Typed SLAM configuration, loaded from a shipped YAML preset and optionally a user YAML file.

Every key is validated: an unknown key or a value of the wrong type or range raises :class:`ConfigError`
naming the dotted key (``tracking.iters``). The resolved configuration is written to ``config.yaml`` of a run.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass
from dataclasses import field as _field
from pathlib import Path

import yaml

from ..loop.config import LoopConfig
from ..model.field import FieldConfig
from ..model.losses import LossWeights
from ..ops.raysample import DepthSampling

__all__ = ["ConfigError", "SLAMConfig", "load_config", "PRESETS", "config_to_dict"]

PRESET_DIR = Path(__file__).parent / "presets"
PRESETS = ("cpu", "paper")


class ConfigError(ValueError):
    """A configuration key is unknown or has a bad value; the message names the key."""


@dataclass(frozen=True)
class TrackingConfig:
    """Tracking by inverse rendering of one frame against the frozen map.

    Attributes:
        iters: Adam iterations per frame.
        extra_iters: up to this many further iterations while the frame's best loss stays above
            ``high_loss_factor`` times the median best loss of the last 10 frames (fast motion: the constant-
            velocity guess was off); 0 disables.
        high_loss_factor: see ``extra_iters``.
        rays: pixels sampled per iteration.
        border: pixels ignored at each image edge.
        lr_rot, lr_trans: Adam learning rates of the pose twist (radians, metres).
        n_uniform: uniform samples per tracking ray; -1 = ``sampling.n_uniform`` (as mapping). The surface
            samples carry the pose signal; the uniform ones mostly feed the free-space term.
        converge_tol, converge_window: stop before ``iters`` once the best loss fell by less than
            ``converge_tol`` (relative) over the last ``converge_window`` iterations; 0 = never.
        edge_fraction: share of the rays drawn in proportion to the image's colour and depth gradient
            magnitude (the pixels that constrain the pose; on a wall or table top uniform rays mostly see a
            plane, which leaves the pose free along it); the rest uniform. 0 = all uniform (Co-SLAM).
    """

    iters: int = 10
    extra_iters: int = 0
    high_loss_factor: float = 1.5
    rays: int = 1024
    border: int = 20
    lr_rot: float = 1e-3
    lr_trans: float = 1e-3
    n_uniform: int = -1
    converge_tol: float = 0.0
    converge_window: int = 3
    edge_fraction: float = 0.0


@dataclass(frozen=True)
class MappingConfig:
    """Mapping: a keyframe ray store and global bundle adjustment.

    Attributes:
        first_iters: mapping iterations on frame 0.
        iters: BA iterations every ``map_every`` frames.
        map_every: frames between BA runs.
        keyframe_every: frames between keyframes.
        rays: rays per BA iteration (drawn across the keyframe store and the current frame).
        current_rays: of those, how many come from the current frame.
        store_fraction: fraction of a keyframe's valid pixels kept in the ray store.
        store_max_rays: cap of the ray store (every keyframe's rays are thinned uniformly to stay under it);
            0 = no cap.
        optimize_poses: refine keyframe poses during BA (the first keyframe stays fixed).
        pose_every: BA iterations whose pose gradients are accumulated into one pose step (Co-SLAM: 5).
        lr_grid, lr_decoder, lr_pose: Adam learning rates.
        frame_poses: how the reported pose of a frame between two keyframes follows their later BA and loop
            corrections: ``anchor`` (it moves rigidly with the keyframe before it, Co-SLAM's) or ``interpolate``
            (its correction is interpolated on SE(3) between that keyframe's and the next one's, so that the
            trajectory does not step where the anchor changes). Tracking itself is unaffected.
        smooth_points: random points per iteration for the feature-smoothness loss (0 disables).
        table_optimizer: ``touched`` (Adam on the rows the batch touched, :class:`slc2.ops.table_adam.TableAdam`;
            untouched rows keep their moments) or ``dense`` (``torch.optim.Adam`` on the whole table, Co-SLAM's).
    """

    first_iters: int = 200
    iters: int = 10
    map_every: int = 5
    keyframe_every: int = 5
    rays: int = 2048
    current_rays: int = 512
    store_fraction: float = 0.05
    store_max_rays: int = 0
    optimize_poses: bool = True
    pose_every: int = 1
    lr_grid: float = 1e-2
    lr_decoder: float = 1e-2
    lr_pose: float = 1e-3
    frame_poses: str = "anchor"
    smooth_points: int = 256
    table_optimizer: str = "dense"


@dataclass(frozen=True)
class BoundsConfig:
    """Scene bounds of the map.

    Attributes:
        source: ``auto`` (the dataset's bounds where it has them, else ``estimate``), ``dataset``, ``config``
            (``min``/``max`` below) or ``estimate`` (the first frame's back-projected depth plus ``margin``).
        min, max: corners for ``source: config``.
        margin: metres added on every side of the estimate (generous: the camera may travel past what the
            first frame sees; the grid is hashed, so a larger box costs resolution only at coarse levels).
    """

    source: str = "auto"
    min: tuple = ()
    max: tuple = ()
    margin: float = 2.5


@dataclass(frozen=True)
class MeshConfig:
    """Mesh extraction at the end of a run."""

    voxel_size: float = 0.04
    enabled: bool = True


@dataclass(frozen=True)
class SLAMConfig:
    """The whole SLAM configuration (a preset plus overrides).

    Attributes:
        scale: image downscale factor applied when the dataset is opened (used when ``image_width`` is 0).
        image_width: downscale every sequence to about this width in pixels (never upscales); 0 = use
            ``scale``. The ``cpu`` preset's 160 gives 160x120 for 7-Scenes (640x480) and the synthetic world.
        truncation: SDF truncation band, metres.
        sharpness: rendering sigmoid scale (truncation units).
        checkpoint_every: frames between checkpoints (0: only at the end).
        threads: torch CPU threads (0: torch's default). The ``cpu`` preset uses 1: on 2 cores the tiny
            per-iteration ops gain nothing from a second thread, and lose up to 10x when another process
            competes for the cores (measured in benchmarks/RESULTS.md).
    """

    scale: float = 1.0
    image_width: int = 0
    truncation: float = 0.1
    sharpness: float = 0.1
    checkpoint_every: int = 100
    threads: int = 0
    field: FieldConfig = _field(default_factory=FieldConfig)
    sampling: DepthSampling = _field(default_factory=DepthSampling)
    loss: LossWeights = _field(default_factory=LossWeights)
    tracking: TrackingConfig = _field(default_factory=TrackingConfig)
    mapping: MappingConfig = _field(default_factory=MappingConfig)
    bounds: BoundsConfig = _field(default_factory=BoundsConfig)
    mesh: MeshConfig = _field(default_factory=MeshConfig)
    loop: LoopConfig = _field(default_factory=LoopConfig)


# Keys whose range is checked beyond their type: (predicate, description).
_RANGES = {
    "scale": (lambda v: 0 < v <= 1, "in (0, 1]"),
    "image_width": (lambda v: v >= 0, ">= 0"),
    "truncation": (lambda v: v > 0, "> 0"),
    "sharpness": (lambda v: v > 0, "> 0"),
    "checkpoint_every": (lambda v: v >= 0, ">= 0"),
    "threads": (lambda v: v >= 0, ">= 0"),
    "tracking.high_loss_factor": (lambda v: v >= 1, ">= 1"),
    "tracking.iters": (lambda v: v >= 0, ">= 0"),
    "tracking.extra_iters": (lambda v: v >= 0, ">= 0"),
    "tracking.rays": (lambda v: v >= 1, ">= 1"),
    "tracking.border": (lambda v: v >= 0, ">= 0"),
    "tracking.n_uniform": (lambda v: v >= -1, ">= -1 (-1: sampling.n_uniform)"),
    "tracking.converge_tol": (lambda v: 0 <= v < 1, "in [0, 1)"),
    "tracking.converge_window": (lambda v: v >= 1, ">= 1"),
    "tracking.edge_fraction": (lambda v: 0 <= v <= 1, "in [0, 1]"),
    "mapping.first_iters": (lambda v: v >= 1, ">= 1"),
    "mapping.iters": (lambda v: v >= 0, ">= 0"),
    "mapping.map_every": (lambda v: v >= 1, ">= 1"),
    "mapping.keyframe_every": (lambda v: v >= 1, ">= 1"),
    "mapping.rays": (lambda v: v >= 1, ">= 1"),
    "mapping.current_rays": (lambda v: v >= 0, ">= 0"),
    "mapping.store_fraction": (lambda v: 0 < v <= 1, "in (0, 1]"),
    "mapping.store_max_rays": (lambda v: v >= 0, ">= 0"),
    "mapping.smooth_points": (lambda v: v >= 0, ">= 0"),
    "mapping.pose_every": (lambda v: v >= 1, ">= 1"),
    "mapping.table_optimizer": (lambda v: v in ("touched", "dense"), "touched or dense"),
    "mapping.frame_poses": (lambda v: v in ("anchor", "interpolate"), "anchor or interpolate"),
    "sampling.n_uniform": (lambda v: v >= 0, ">= 0"),
    "sampling.n_surface": (lambda v: v >= 0, ">= 0"),
    "sampling.near": (lambda v: v >= 0, ">= 0"),
    "sampling.far": (lambda v: v > 0, "> 0"),
    "sampling.surface_range": (lambda v: v >= 0, ">= 0"),
    "sampling.perturb": (lambda v: v is False, "false (mapping jitters its samples with the run's seeds; tracking never)"),
    "bounds.source": (lambda v: v in ("auto", "dataset", "config", "estimate"), "auto, dataset, config or estimate"),
    "bounds.margin": (lambda v: v >= 0, ">= 0"),
    "mesh.voxel_size": (lambda v: v > 0, "> 0"),
    "field.voxel_size": (lambda v: v > 0, "> 0"),
    "field.n_classes": (lambda v: v >= 0, ">= 0"),
    "field.n_levels": (lambda v: 1 <= v <= 32, "in [1, 32]"),
    "field.features_per_level": (lambda v: v in (1, 2, 4, 8), "1, 2, 4 or 8"),
    "field.log2_hashmap_size": (lambda v: 3 <= v <= 24, "in [3, 24]"),
    "field.base_resolution": (lambda v: v >= 1, ">= 1"),
    "field.oneblob_bins": (lambda v: v >= 1, ">= 1"),
    "field.hidden": (lambda v: v >= 1, ">= 1"),
    "field.geo_feature": (lambda v: v >= 1, ">= 1"),
    "field.geo_layers": (lambda v: v >= 0, ">= 0"),
    "field.color_layers": (lambda v: v >= 0, ">= 0"),
    "field.sem_layers": (lambda v: v >= 0, ">= 0"),
    "tracking.lr_rot": (lambda v: v > 0, "> 0"),
    "tracking.lr_trans": (lambda v: v > 0, "> 0"),
    "mapping.lr_grid": (lambda v: v > 0, "> 0"),
    "mapping.lr_decoder": (lambda v: v > 0, "> 0"),
    "mapping.lr_pose": (lambda v: v > 0, "> 0"),
    **{f"loss.{k}": (lambda v: v >= 0, ">= 0") for k in ("rgb", "depth", "sdf", "fs", "sem", "smooth", "rgb_missing")},
    # loop closure (slc2.loop.config.LoopConfig)
    **{f"loop.{k}": (lambda v: 0 <= v <= 1, "in [0, 1]")
       for k in ("tau_covis", "tau_place", "min_overlap", "min_semantic", "min_fitness")},
    **{f"loop.{k}": (lambda v: v >= 0, ">= 0") for k in ("min_correction_m", "min_correction_deg")},
    **{f"loop.{k}": (lambda v: v > 0, "> 0")
       for k in ("depth_tol", "validate_depth_tol", "semantic_radius", "max_rmse", "max_correction_m",
                 "odom_sigma_t", "odom_sigma_r", "loop_sigma", "robust_scale")},
    **{f"loop.{k}": (lambda v: v >= 1, ">= 1")
       for k in ("overlap_step", "samples", "codebook_size", "kmeans_iters", "kmeans_points", "top_k",
                 "shortlist", "icp_iters")},
    **{f"loop.{k}": (lambda v: v >= 0, ">= 0")
       for k in ("min_per_region", "exclude_recent", "ba_iters", "cooldown", "fuse_window")},
    "loop.max_correction_deg": (lambda v: 0 < v <= 180, "in (0, 180]"),
    "loop.max_loop_deg": (lambda v: 0 < v <= 180, "in (0, 180]"),
    "loop.max_loop_m": (lambda v: v > 0, "> 0"),
    "loop.max_distance": (lambda v: 0 < v <= 2, "in (0, 2] (unit descriptors)"),
    "loop.semantics_source": (lambda v: v in ("auto", "rendered", "input", "geometric", "random"),
                              "auto, rendered, input, geometric or random"),
    "loop.robust": (lambda v: v in ("huber", "cauchy"), "huber or cauchy"),
    "loop.backend": (lambda v: v in ("auto", "ceres", "torch", "pypose"), "auto, ceres, torch or pypose"),
    "loop.icp_voxels": (lambda v: len(v) >= 1 and all(x > 0 for x in v), "a non-empty list of sizes > 0"),
    "loop.edge_target": (lambda v: v in ("fused", "frame"), "fused or frame"),
    "loop.fuse_voxel": (lambda v: v > 0, "> 0"),
    "loop.levels": (lambda v: all(x >= 0 and x == int(x) for x in v) and len(set(v)) == len(v),
                    "distinct level indices >= 0 (empty: all)"),
}


def _coerce(key: str, value, typ):
    origin = typing.get_origin(typ)
    if typ is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"{key}: expected a finite number, got {value!r}")
        return float(value)
    if typ is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    if typ is tuple or origin is tuple:
        if not isinstance(value, (list, tuple)) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value
        ):
            raise ConfigError(f"{key}: expected a list of numbers, got {value!r}")
        return tuple(float(v) for v in value)
    return value


def _build(cls, data: dict, prefix: str, base=None):
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix.rstrip('.') or 'config'}: expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for k in data:
        if k not in names:
            raise ConfigError(f"{prefix}{k}: unknown key (known: {', '.join(sorted(names))})")
    values = {}
    for f in dataclasses.fields(cls):
        key = prefix + f.name
        current = getattr(base, f.name) if base is not None else None
        typ = hints[f.name]
        if dataclasses.is_dataclass(typ):
            values[f.name] = _build(typ, data.get(f.name, {}), key + ".", current)
        elif f.name in data:
            v = _coerce(key, data[f.name], typ)
            if key in _RANGES and not _RANGES[key][0](v):
                raise ConfigError(f"{key}: must be {_RANGES[key][1]}, got {data[f.name]!r}")
            values[f.name] = v
        elif current is not None:
            values[f.name] = current
    try:
        return cls(**values)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{prefix.rstrip('.') or 'config'}: {exc}") from None


def _read_yaml(path: Path) -> dict:
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of config keys")
    return data


def load_config(preset: str = "cpu", path: str | Path | None = None, overrides: dict | None = None) -> SLAMConfig:
    """The preset, then the keys of ``path`` (YAML) and ``overrides`` on top, validated."""
    if preset not in PRESETS:
        raise ConfigError(f"preset: unknown preset {preset!r} (known: {', '.join(PRESETS)})")
    cfg = _build(SLAMConfig, _read_yaml(PRESET_DIR / f"{preset}.yaml"), "")
    for data in ([_read_yaml(Path(path))] if path is not None else []) + ([overrides] if overrides else []):
        cfg = _build(SLAMConfig, data, "", cfg)
    s = cfg.sampling
    if s.n_uniform + s.n_surface < 1:
        raise ConfigError("sampling.n_uniform: n_uniform + n_surface must be >= 1")
    if cfg.tracking.n_uniform >= 0 and cfg.tracking.n_uniform + s.n_surface < 1:
        raise ConfigError("tracking.n_uniform: tracking.n_uniform + sampling.n_surface must be >= 1")
    if s.far <= s.near:
        raise ConfigError(f"sampling.far: must be > sampling.near ({s.near}), got {s.far}")
    if cfg.bounds.source == "config":
        if len(cfg.bounds.min) != 3 or len(cfg.bounds.max) != 3:
            raise ConfigError("bounds.min: source 'config' needs bounds.min and bounds.max as 3 numbers each")
        if not all(a < b for a, b in zip(cfg.bounds.min, cfg.bounds.max)):
            raise ConfigError(f"bounds.max: must exceed bounds.min on every axis, got {list(cfg.bounds.min)} "
                              f"and {list(cfg.bounds.max)}")
    if cfg.loop.shortlist < cfg.loop.top_k:
        raise ConfigError(f"loop.shortlist: must be >= loop.top_k ({cfg.loop.top_k}), got {cfg.loop.shortlist}")
    if cfg.loop.levels and max(cfg.loop.levels) >= cfg.field.n_levels:
        raise ConfigError(f"loop.levels: indices must be below field.n_levels ({cfg.field.n_levels}), "
                          f"got {list(cfg.loop.levels)}")
    return cfg


def config_to_dict(cfg: SLAMConfig) -> dict:
    """Plain nested dict (YAML-ready) of a configuration."""
    def conv(v):
        if isinstance(v, tuple):
            return [conv(x) for x in v]
        if isinstance(v, dict):
            return {k: conv(x) for k, x in v.items()}
        return v

    return conv(dataclasses.asdict(cfg))
