"""RGB-D datasets behind one interface (:class:`Frame`), and the built-in synthetic world.

>>> ds = open_dataset("path/to/7scenes-redkitchen")       # kind detected from the layout
>>> f = ds[0]; f.rgb.shape, f.depth.dtype, f.K, f.pose
"""

from .dataset import FrameFiles, RGBDDataset
from .errors import DatasetError
from .frame import DatasetInfo, Frame
from .open import detect_kind, open_dataset
from .trajectory import Trajectory, read_tum, write_tum

__all__ = [
    "DatasetError", "DatasetInfo", "Frame", "FrameFiles", "RGBDDataset", "Trajectory", "detect_kind", "open_dataset",
    "read_tum", "write_tum",
]
