"""slc2: SLC2-SLAM, semantic-guided loop closure with shared latent codes for NeRF SLAM.

Layers (imports point down): cli -> sweep (runs `slc2 run` children on Ray) -> eval / slam -> loop -> model -> ops -> data, geometry, _backend.
Conventions (poses, cameras, quaternions) are written once in :mod:`slc2.geometry`.
"""

from ._version import __version__

__all__ = ["__version__"]
