"""The sweep SPEC (YAML): datasets x seeds x configs, and the evaluations of every cell, validated.

Every key is checked the way the SLAM configuration is: an unknown key or a bad value raises
:class:`SpecError` naming the dotted key (``configs.fast.tracking.iters``), so ``slc2 sweep`` can print one
line and exit 2 before anything runs. Relative dataset paths are relative to the SPEC file's folder.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from ...data.frame_range import parse_frame_range

__all__ = ["SpecError", "Cell", "Dataset", "RunConfig", "Spec", "load_spec", "parse_spec", "EVALS"]

#: Evaluations a cell can run after the SLAM (``slc2 eval <name>``; mesh metrics come from the run itself).
EVALS = ("traj", "mesh", "loops", "semantics")
TOP_KEYS = ("datasets", "seeds", "configs", "evals")
DATASET_KEYS = ("path", "name", "frames", "kind", "seeds")
#: Config keys that are ``slc2 run`` flags; every other key is a SLAM configuration override.
RUN_KEYS = ("preset", "no_loop", "align_first_gt", "skip_bad_frames")
_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.+-]*$")


class SpecError(ValueError):
    """A SPEC key is unknown or has a bad value; the message names the key."""


@dataclass(frozen=True)
class Dataset:
    """One dataset entry. ``key``: as written in the SPEC (its ``name``, else its path), the summary's key;
    ``label``: the cell folder name (``name``, else the path's last part); ``path``: resolved folder."""

    key: str
    label: str
    path: str
    frames: str | None = None
    kind: str | None = None
    seeds: tuple[int, ...] = ()


@dataclass(frozen=True)
class RunConfig:
    """One named configuration: ``slc2 run`` flags and the SLAM configuration overrides (nested dict)."""

    name: str
    preset: str = "cpu"
    no_loop: bool = False
    align_first_gt: bool = False
    skip_bad_frames: bool = False
    overrides: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Cell:
    """One run of the grid, written to ``<out>/<dataset.label>/<config.name>/seed-<seed>/``."""

    dataset: Dataset
    config: RunConfig
    seed: int

    @property
    def rel_dir(self) -> str:
        return f"{self.dataset.label}/{self.config.name}/seed-{self.seed}"


@dataclass(frozen=True)
class Spec:
    datasets: tuple[Dataset, ...]
    seeds: tuple[int, ...]
    configs: tuple[RunConfig, ...]
    evals: tuple[str, ...]

    def cells(self) -> list[Cell]:
        """The grid in SPEC order: dataset, then config, then seed (a dataset's own ``seeds`` win)."""
        return [Cell(d, c, s) for d in self.datasets for c in self.configs for s in (d.seeds or self.seeds)]


def _unknown(data: dict, allowed: tuple[str, ...], where: str) -> None:
    for k in data:
        if k not in allowed:
            raise SpecError(f"{where}{k}: unknown key (allowed: {', '.join(allowed)})")


def _seeds(value, where: str) -> tuple[int, ...]:
    if not isinstance(value, list) or not value:
        raise SpecError(f"{where}: expected a non-empty list of integers >= 0, got {value!r}")
    for s in value:
        if isinstance(s, bool) or not isinstance(s, int) or s < 0:
            raise SpecError(f"{where}: expected integers >= 0, got {s!r}")
    if len(set(value)) != len(value):
        raise SpecError(f"{where}: seeds repeat in {value!r}")
    return tuple(value)


def _frames(value, where: str) -> str:
    if not isinstance(value, str):
        raise SpecError(f"{where}: expected \"A:B\" (e.g. \"0:300\"), got {value!r}")
    try:
        parse_frame_range(value)
    except ValueError as exc:
        raise SpecError(f"{where}: {exc}") from None
    return value


def _dataset(entry, i: int, base: Path) -> Dataset:
    where = f"datasets[{i}]"
    if isinstance(entry, str):
        entry = {"path": entry}
    if not isinstance(entry, dict):
        raise SpecError(f"{where}: expected a path or a mapping with 'path', got {entry!r}")
    _unknown(entry, DATASET_KEYS, f"{where}.")
    raw = entry.get("path")
    if not isinstance(raw, str) or not raw:
        raise SpecError(f"{where}.path: a dataset folder is required")
    path = Path(raw).expanduser()
    path = path if path.is_absolute() else base / path
    if not path.exists():
        raise SpecError(f"{where}.path: {path}: dataset folder not found")
    name = entry.get("name")
    if name is not None and (not isinstance(name, str) or not _NAME.match(name)):
        raise SpecError(f"{where}.name: expected letters, digits, _ . + - (not starting with . or -), got {name!r}")
    label = name or Path(raw.rstrip("/")).name
    if not _NAME.match(label):
        raise SpecError(f"{where}.path: folder name {label!r} is not a usable cell folder name: give a 'name'")
    kind = entry.get("kind")
    if kind is not None and not isinstance(kind, str):
        raise SpecError(f"{where}.kind: expected a reader name (7scenes, replica, scannet, tum), got {kind!r}")
    frames = _frames(entry["frames"], f"{where}.frames") if "frames" in entry else None
    seeds = _seeds(entry["seeds"], f"{where}.seeds") if "seeds" in entry else ()
    return Dataset(key=name or raw, label=label, path=str(path.resolve()), frames=frames, kind=kind, seeds=seeds)


def _expand_dotted(data: dict, where: str) -> dict:
    """``{"tracking.iters": 5}`` -> ``{"tracking": {"iters": 5}}`` (both spellings may be mixed)."""
    out: dict = {}
    for k, v in data.items():
        if not isinstance(k, str):
            raise SpecError(f"{where}{k!r}: keys must be strings")
        parts = k.split(".")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise SpecError(f"{where}{k}: conflicts with a value given for {p}")
        leaf = parts[-1]
        if isinstance(v, dict):
            v = _expand_dotted(v, f"{where}{k}.")
            node[leaf] = {**node.get(leaf, {}), **v} if isinstance(node.get(leaf), dict) else v
        else:
            node[leaf] = v
    return out


def _config(name, body, check_config) -> RunConfig:
    where = f"configs.{name}"
    if not isinstance(name, str) or not _NAME.match(name):
        raise SpecError(f"{where}: config names use letters, digits, _ . + - (not starting with . or -)")
    body = {} if body is None else body
    if not isinstance(body, dict):
        raise SpecError(f"{where}: expected a mapping (preset, no_loop, ... and configuration keys)")
    flags = {k: body[k] for k in RUN_KEYS if k in body}
    preset = flags.get("preset", "cpu")
    if preset not in ("cpu", "paper"):
        raise SpecError(f"{where}.preset: unknown preset {preset!r} (known: cpu, paper)")
    for k in RUN_KEYS[1:]:
        if k in flags and not isinstance(flags[k], bool):
            raise SpecError(f"{where}.{k}: expected true or false, got {flags[k]!r}")
    overrides = _expand_dotted({k: v for k, v in body.items() if k not in RUN_KEYS}, f"{where}.")
    if check_config is not None:
        try:
            check_config(preset, overrides)
        except ValueError as exc:  # ConfigError names the dotted key
            raise SpecError(f"{where}.{exc}") from None
    return RunConfig(name=name, overrides=overrides, **flags)


def _check_slam_config(preset: str, overrides: dict) -> None:
    from ...slam.config import load_config

    load_config(preset, overrides=overrides or None)


def parse_spec(data, base: Path, check_config=_check_slam_config) -> Spec:
    """Validate a loaded SPEC mapping. ``base``: folder for relative dataset paths. ``check_config(preset,
    overrides)`` raises ``ValueError`` naming the key of a bad override (None: skip that check)."""
    if not isinstance(data, dict):
        raise SpecError("SPEC: expected a mapping with datasets, seeds, configs, evals")
    _unknown(data, TOP_KEYS, "")
    raw = data.get("datasets")
    if not isinstance(raw, list) or not raw:
        raise SpecError("datasets: expected a non-empty list of dataset folders")
    datasets = tuple(_dataset(e, i, base) for i, e in enumerate(raw))
    for field_, what in (("label", "cell folder"), ("key", "name")):
        seen: dict[str, int] = {}
        for i, d in enumerate(datasets):
            v = getattr(d, field_)
            if v in seen:
                raise SpecError(f"datasets[{i}]: same {what} {v!r} as datasets[{seen[v]}]: give one a 'name'")
            seen[v] = i
    seeds = _seeds(data.get("seeds", [0]), "seeds")
    configs_raw = data.get("configs", {"cpu": {"preset": "cpu"}})
    if not isinstance(configs_raw, dict) or not configs_raw:
        raise SpecError("configs: expected a mapping name -> {preset: ..., overrides}")
    configs = tuple(_config(n, b, check_config) for n, b in configs_raw.items())
    evals = data.get("evals", ["traj"])
    if not isinstance(evals, list):
        raise SpecError(f"evals: expected a list among {', '.join(EVALS)}, got {evals!r}")
    for e in evals:
        if e not in EVALS:
            raise SpecError(f"evals: unknown evaluation {e!r} (known: {', '.join(EVALS)})")
    return Spec(datasets=datasets, seeds=seeds, configs=configs, evals=tuple(dict.fromkeys(evals)))


def load_spec(path: str | Path, check_config=_check_slam_config) -> Spec:
    """Read and validate a SPEC file (see :func:`parse_spec`)."""
    path = Path(path)
    if not path.is_file():
        raise SpecError(f"{path}: SPEC file not found")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1})" if mark is not None else ""
        raise SpecError(f"{path}: not valid YAML{where}") from None
    return parse_spec(data, path.resolve().parent, check_config)
