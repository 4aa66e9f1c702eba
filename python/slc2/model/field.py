"""The scene field of Co-SLAM (Wang et al., CVPR 2023) with SLC2-SLAM's semantic head (Ming et al., RA-L 2025).

    x (world, metres) --normalise by bounds--> u in [0, 1]^3
    GeomNet([hash(u), oneblob(u)])  -> (sdf, feature)        sdf in truncation units (1 = one truncation)
    ColorNet([oneblob(u), feature]) -> rgb in [0, 1] (sigmoid)
    SemNet([oneblob(u), feature])   -> class logits           (only when the dataset has labels)

The hash grid (``slc2.ops.hashgrid``) holds the map's shared latent codes, which loop closure reads back.
:meth:`SceneField.forward` runs all of it as one native op on CPU tensors (``slc2.ops.field``, the fused field)
and the torch code below is its twin (``SLC2_FIELD=torch`` selects it for a whole run).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.profiler import record_function

from .._checks import at_least, greater_than, one_of, ranged, within
from .. import _backend
from ..ops.field import field_arch, fused_field, pack_weights
from ..ops.hashgrid import HashGrid, HashGridConfig

__all__ = ["FieldConfig", "SceneField", "oneblob", "grid_config_for"]


@dataclass(frozen=True)
class FieldConfig:
    """Sizes of the scene model.

    Attributes:
        n_levels, features_per_level, log2_hashmap_size, base_resolution: hash-grid settings.
        voxel_size: metres of the finest level; with the bounds it sets the finest resolution.
        oneblob_bins: OneBlob bins per axis.
        hidden: width of every MLP layer.
        geo_feature: size of GeomNet's feature output (besides the SDF).
        geo_layers, color_layers, sem_layers: hidden layers of each net.
        n_classes: SemNet outputs; 0 turns SemNet off.
    """

    n_levels: int = ranged(16, within("[1, 32]"))
    features_per_level: int = ranged(2, one_of(1, 2, 4, 8))
    log2_hashmap_size: int = ranged(16, within("[3, 24]"))
    base_resolution: int = ranged(16, at_least(1))
    voxel_size: float = ranged(0.02, greater_than(0))
    oneblob_bins: int = ranged(16, at_least(1))
    hidden: int = ranged(32, at_least(1))
    geo_feature: int = ranged(15, at_least(1))
    geo_layers: int = ranged(1, at_least(0))
    color_layers: int = ranged(2, at_least(0))
    sem_layers: int = ranged(3, at_least(0))
    n_classes: int = ranged(0, at_least(0))


def grid_config_for(cfg: FieldConfig, bounds: np.ndarray) -> HashGridConfig:
    """The hash grid whose finest level has ``voxel_size`` cells over the largest extent of ``bounds``."""
    extent = float(np.max(np.asarray(bounds)[1] - np.asarray(bounds)[0]))
    finest = max(float(cfg.base_resolution), extent / cfg.voxel_size)
    return HashGridConfig(
        n_levels=cfg.n_levels,
        features_per_level=cfg.features_per_level,
        log2_hashmap_size=cfg.log2_hashmap_size,
        base_resolution=cfg.base_resolution,
        finest_resolution=finest,
    )


def oneblob(u: torch.Tensor, bins: int) -> torch.Tensor:
    """OneBlob encoding (Mueller et al., "Neural Importance Sampling", 2019) of normalised coordinates.

    Each coordinate activates a Gaussian of width ``1 / bins`` evaluated at the ``bins`` bin centres.

    Args:
        u: ``[N, D]`` coordinates in ``[0, 1]``.
        bins: bins per coordinate.

    Returns:
        ``[N, D * bins]``, coordinate-major.
    """
    centres = (torch.arange(bins, dtype=u.dtype, device=u.device) + 0.5) / bins
    z = (u[..., None] - centres) * bins
    return torch.exp(-0.5 * z * z).reshape(u.shape[0], u.shape[1] * bins)


def _mlp(n_in: int, hidden: int, n_hidden_layers: int, n_out: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    width = n_in
    for _ in range(n_hidden_layers):
        layers += [nn.Linear(width, hidden), nn.ReLU(inplace=True)]
        width = hidden
    layers.append(nn.Linear(width, n_out))
    return nn.Sequential(*layers)


class SceneField(nn.Module):
    """Hash grid + OneBlob + GeomNet / ColorNet / SemNet over fixed scene bounds.

    Args:
        cfg: sizes.
        bounds: ``[2, 3]`` min and max corners in metres (the grid covers this box).
    """

    def __init__(self, cfg: FieldConfig, bounds: np.ndarray) -> None:
        super().__init__()
        self.cfg = cfg
        b = torch.as_tensor(np.asarray(bounds, dtype=np.float32))
        self.register_buffer("lo", b[0].clone())
        self.register_buffer("extent", (b[1] - b[0]).clone())
        self.grid = HashGrid(grid_config_for(cfg, bounds), check_finite=False)
        blob = 3 * cfg.oneblob_bins
        self.geo = _mlp(self.grid.n_output_dims + blob, cfg.hidden, cfg.geo_layers, 1 + cfg.geo_feature)
        self.color = _mlp(blob + cfg.geo_feature, cfg.hidden, cfg.color_layers, 3)
        self.sem = _mlp(blob + cfg.geo_feature, cfg.hidden, cfg.sem_layers, cfg.n_classes) if cfg.n_classes else None

    @property
    def bounds(self) -> np.ndarray:
        lo = self.lo.cpu().numpy()
        return np.stack([lo, lo + self.extent.cpu().numpy()]).astype(np.float64)

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        """World points ``[..., 3]`` to grid coordinates in ``[0, 1]^3`` (outside the bounds: outside [0, 1])."""
        return (x - self.lo) / self.extent

    def geometry(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """GeomNet at world points ``x`` ``[N, 3]``: ``sdf [N]`` (truncation units), ``feature [N, G]`` and
        the OneBlob code ``[N, 3*bins]`` that the heads reuse."""
        with record_function("slc2/encode"):
            u = self.normalise(x)
            blob = oneblob(u.clamp(0.0, 1.0), self.cfg.oneblob_bins)
            code = torch.cat([self.grid(u), blob], dim=-1)
        with record_function("slc2/mlp"):
            h = self.geo(code)
        return h[:, 0], h[:, 1:], blob

    def forward(self, x: torch.Tensor, semantics: bool = True, backend: str | None = None) -> dict[str, torch.Tensor]:
        """All heads at world points ``x`` ``[N, 3]``.

        Args:
            backend: ``"cpu"`` (the fused native op), ``"torch"`` (the twin) or None for
                :func:`slc2._backend.field_backend` (the fused op on float32 CPU tensors where it is built).

        Returns:
            ``{"sdf": [N], "rgb": [N, 3]}`` plus ``"logits": [N, C]`` when SemNet is on and ``semantics``.
        """
        semantics = semantics and self.sem is not None
        impl = backend if backend is not None else _backend.field_backend(x.device.type)
        if impl not in ("cpu", "torch"):
            raise ValueError(f"backend: expected 'cpu', 'torch' or None, got {backend!r}")
        if impl == "cpu" and "cpu" not in _backend.available("field"):
            raise ValueError("backend 'cpu': the native module has no fused field "
                             f"({_backend.native().error or 'built without the field part'})")
        # float64, CUDA tensors or a grid pinned to another backend: the twin, which computes the same thing
        if impl == "cpu" and x.device.type == "cpu" and x.dtype == torch.float32 and self.grid.backend in (None, "cpu"):
            with record_function("slc2/field"):
                c = self.cfg
                arch = field_arch(self.grid.n_output_dims, c.oneblob_bins, c.geo_feature, c.hidden, c.geo_layers,
                                  c.color_layers, c.sem_layers, c.n_classes)
                sdf, rgb, logits = fused_field(self.normalise(x), self.grid, pack_weights([self.geo, self.color,
                                               self.sem]), arch, semantics)
            out = {"sdf": sdf, "rgb": rgb}
            if logits is not None:
                out["logits"] = logits
            return out
        sdf, feat, blob = self.geometry(x)
        with record_function("slc2/mlp"):
            head_in = torch.cat([blob, feat], dim=-1)
            out = {"sdf": sdf, "rgb": torch.sigmoid(self.color(head_in))}
            if semantics:
                out["logits"] = self.sem(head_in)
        return out

    def sdf(self, x: torch.Tensor) -> torch.Tensor:
        """SDF only, ``[N]`` (for meshing)."""
        return self.geometry(x)[0]

    def decoder_parameters(self) -> list[nn.Parameter]:
        """Every parameter except the hash table (they get their own learning rate)."""
        return [p for n, p in self.named_parameters() if not n.startswith("grid.")]
