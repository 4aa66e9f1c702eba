"""Reference methods for the loop protocol: random scores (the floor) and a global HSV colour histogram
(how hard a sequence is for appearance alone). ORB bag-of-words lives in :mod:`slc2.eval.orb_bow`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from .loops import LoopEvalSet, LoopMetrics, expected_random_metrics


@dataclass
class RandomMethod:
    """Uniform random scores. The protocol reports its analytic expectation (:meth:`expected`); the scores
    drawn with ``seed`` serve the timing and let a test check the expectation by sampling."""

    seed: int = 0
    name: str = "random"
    _rng: np.random.Generator = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)

    def fit(self, frames: Sequence) -> None:
        self._rng = np.random.default_rng(self.seed)

    def describe(self, frame) -> np.ndarray:
        return np.zeros(0, np.float32)

    def score(self, query: np.ndarray, places: np.ndarray) -> np.ndarray:
        return self._rng.random(len(places))

    def expected(self, es: LoopEvalSet) -> LoopMetrics:
        return expected_random_metrics(es)


@dataclass
class HSVHistogram:
    """A global HSV colour histogram compared by cosine similarity.

    Attributes:
        bins: histogram bins for hue, saturation and value (OpenCV ranges H 0-180, S and V 0-256). The
            default 8 x 8 x 8 reproduces the issue's reference figures on 7-Scenes RedKitchen; the recall@1
            moves by about +-0.05 with other bin counts (benchmarks/history/loop-detection.md).
    """

    bins: tuple[int, int, int] = (8, 8, 8)
    name: str = "hsv"

    def fit(self, frames: Sequence) -> None:
        """Nothing to learn."""

    def describe(self, frame) -> np.ndarray:
        """``float32 [bins_h * bins_s * bins_v]`` histogram, L2-normalised, of ``frame.rgb`` (uint8 RGB)."""
        import cv2

        rgb = np.ascontiguousarray(frame.rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"hsv: frame {frame.index} rgb must be uint8 [H, W, 3], got {rgb.dtype} {rgb.shape}")
        hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
        h = cv2.calcHist([hsv], [0, 1, 2], None, list(self.bins), [0, 180, 0, 256, 0, 256]).ravel()
        return (h / max(float(np.linalg.norm(h)), 1e-12)).astype(np.float32)

    def score(self, query: np.ndarray, places: np.ndarray) -> np.ndarray:
        """Cosine similarity ``[P]`` (descriptors are unit vectors)."""
        return places @ query


METHOD_NAMES = ["random", "hsv", "orb-bow"]


def make_method(name: str, vocab_size: int = 2000, seed: int = 0):
    """A fresh method by its command-line name."""
    if name == "random":
        return RandomMethod(seed=seed)
    if name == "hsv":
        return HSVHistogram()
    if name == "orb-bow":
        from .orb_bow import OrbBow

        return OrbBow(vocab_size=vocab_size, seed=seed)
    raise ValueError(f"unknown loop method {name!r} (choose from {', '.join(METHOD_NAMES)})")
