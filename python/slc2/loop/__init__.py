"""Semantic-guided loop closure from the map's shared latent codes (SLC2-SLAM, Ming et al., RA-L 2025).

``sampling`` (stratified pixels), ``vlad`` (codebook, descriptors), ``detector`` (place database, retrieval,
validation), ``closer`` (ICP edge, pose graph, corrected poses). This layer never imports ``slc2.slam``: it
returns poses and the SLAM applies them.
"""

from .config import LoopConfig

__all__ = ["LoopConfig"]
