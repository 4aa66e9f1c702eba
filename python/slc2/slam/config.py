"""Typed SLAM configuration, loaded from a shipped YAML preset and optionally a user YAML file.

Every key is validated: an unknown key or a value of the wrong type or range raises :class:`ConfigError`
naming the dotted key (``tracking.iters``). A field's range is declared with the field (:func:`slc2._checks.ranged`). The resolved configuration is written to ``config.yaml`` of a run.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass
from dataclasses import field as _field
from pathlib import Path

import yaml

from .._checks import at_least, check_of, greater_than, one_of, ranged, within
from .._yaml import yaml_error_text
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
        outlier_factor: rays whose rendered depth at the initial guess is off the measured depth by more than
            this many times the batch's median error are left out of the frame's tracking (they see surfaces
            the map does not hold yet: the camera walking into a new room; NICE-SLAM, Zhu et al. 2022, uses
            10); 0 keeps every ray (Co-SLAM).
        init: the pose each frame's descent starts from: ``velocity`` (the last frame-to-frame motion again,
            Co-SLAM's) or ``odometry`` (dense RGB-D odometry from the previous frame's images to this one's,
            :mod:`slc2.slam.odometry`, on one thread; where it fails, ``velocity``).
    """

    iters: int = ranged(10, at_least(0))
    extra_iters: int = ranged(0, at_least(0))
    high_loss_factor: float = ranged(1.5, at_least(1))
    rays: int = ranged(1024, at_least(1))
    border: int = ranged(20, at_least(0))
    lr_rot: float = ranged(1e-3, greater_than(0))
    lr_trans: float = ranged(1e-3, greater_than(0))
    n_uniform: int = ranged(-1, at_least(-1, "-1: sampling.n_uniform"))
    converge_tol: float = ranged(0.0, within("[0, 1)"))
    converge_window: int = ranged(3, at_least(1))
    edge_fraction: float = ranged(0.0, within("[0, 1]"))
    outlier_factor: float = ranged(0.0, at_least(0))
    init: str = ranged("velocity", one_of("velocity", "odometry"))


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

    first_iters: int = ranged(200, at_least(1))
    iters: int = ranged(10, at_least(0))
    map_every: int = ranged(5, at_least(1))
    keyframe_every: int = ranged(5, at_least(1))
    rays: int = ranged(2048, at_least(1))
    current_rays: int = ranged(512, at_least(0))
    store_fraction: float = ranged(0.05, within("(0, 1]"))
    store_max_rays: int = ranged(0, at_least(0))
    optimize_poses: bool = True
    pose_every: int = ranged(1, at_least(1))
    lr_grid: float = ranged(1e-2, greater_than(0))
    lr_decoder: float = ranged(1e-2, greater_than(0))
    lr_pose: float = ranged(1e-3, greater_than(0))
    frame_poses: str = ranged("anchor", one_of("anchor", "interpolate"))
    smooth_points: int = ranged(256, at_least(0))
    table_optimizer: str = ranged("dense", one_of("touched", "dense"))


@dataclass(frozen=True)
class BoundsConfig:
    """Scene bounds of the map.

    Attributes:
        source: ``auto`` (the dataset's bounds where it has them, else ``estimate``), ``dataset``, ``config``
            (``min``/``max`` below) or ``estimate`` (the first frame's back-projected depth plus ``margin``).
        min, max: corners for ``source: config``.
        margin: metres added on every side of the estimate (generous: the camera may travel past what the
            first frame sees; the grid is hashed, so a larger box costs resolution only at coarse levels).
        dataset_margin: metres added on every side of the dataset's bounds (they may end at the walls, where
            the samples behind a wall would be clamped onto it and the surface could not form: on the
            multi-room scenario's first 500 frames 0.5 m lowers the ATE from 13.8 to 10.9 cm).
    """

    source: str = ranged("auto", one_of("auto", "dataset", "config", "estimate"))
    min: tuple = ()
    max: tuple = ()
    margin: float = ranged(2.5, at_least(0))
    dataset_margin: float = ranged(0.5, at_least(0))


@dataclass(frozen=True)
class MeshConfig:
    """Mesh extraction at the end of a run."""

    voxel_size: float = ranged(0.04, greater_than(0))
    enabled: bool = True


@dataclass(frozen=True)
class SLAMConfig:
    """The whole SLAM configuration (a preset plus overrides).

    Attributes:
        scale: image downscale factor applied when the dataset is opened (used when ``image_width`` is 0).
        image_width: downscale every sequence to about this width in pixels (never upscales); 0 = use
            ``scale``. The ``cpu`` preset's 320 gives 320x240 for 7-Scenes (640x480) and the synthetic world (320x240).
        truncation: SDF truncation band, metres.
        sharpness: rendering sigmoid scale (truncation units).
        checkpoint_every: frames between checkpoints (0: only at the end).
        threads: torch CPU threads (0: torch's default). The ``cpu`` preset uses 1: on 2 cores the tiny
            per-iteration ops gain nothing from a second thread, and lose up to 10x when another process
            competes for the cores (measured in benchmarks/history/slam.md).
    """

    scale: float = ranged(1.0, within("(0, 1]"))
    image_width: int = ranged(0, at_least(0))
    truncation: float = ranged(0.1, greater_than(0))
    sharpness: float = ranged(0.1, greater_than(0))
    checkpoint_every: int = ranged(100, at_least(0))
    threads: int = ranged(0, at_least(0))
    field: FieldConfig = _field(default_factory=FieldConfig)
    sampling: DepthSampling = _field(default_factory=DepthSampling)
    loss: LossWeights = _field(default_factory=LossWeights)
    tracking: TrackingConfig = _field(default_factory=TrackingConfig)
    mapping: MappingConfig = _field(default_factory=MappingConfig)
    bounds: BoundsConfig = _field(default_factory=BoundsConfig)
    mesh: MeshConfig = _field(default_factory=MeshConfig)
    loop: LoopConfig = _field(default_factory=LoopConfig)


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
            check = check_of(f)
            if check is not None and not check.ok(v):
                raise ConfigError(f"{key}: must be {check.text}, got {data[f.name]!r}")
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
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not a text file ({exc.reason} at byte {exc.start})") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: {yaml_error_text(exc)}") from None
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
