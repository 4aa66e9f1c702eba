"""RGB-D datasets behind one interface (:class:`Frame`), and the built-in synthetic world."""

from .frame import DatasetInfo, Frame

__all__ = ["DatasetInfo", "Frame"]
