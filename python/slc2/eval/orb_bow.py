"""ORB bag-of-words place recognition, the classic loop-detection baseline.

ORB features (Rublee et al., "ORB: an efficient alternative to SIFT or SURF", ICCV 2011) are quantised into
visual words of a flat vocabulary learnt by k-means on the sequence's own keyframes; images are TF-IDF
weighted word histograms compared by cosine similarity (Sivic and Zisserman, "Video Google", ICCV 2003;
binary-word vocabularies as in DBoW2, Galvez-Lopez and Tardos, T-RO 2012).

Why the k-means is in float space and still Hamming-correct: a 256-bit ORB descriptor unpacked to a 0/1
vector ``x`` has ``||x - y||^2 = hamming(x, y)`` for any other binary ``y``, so Euclidean k-means on the
unpacked bits minimises Hamming distortion while centres are allowed to be fractional. A fractional centre
is then rounded to its bit-wise majority (the binary vector closest to it, which minimises the summed
Hamming distance to its members per bit, DBoW2's k-majority), and descriptors are assigned to these binary
words by exact Hamming distance with OpenCV's popcount matcher. The k-means itself is seeded mini-batch
(Sculley, "Web-scale k-means clustering", WWW 2010) with a few full Lloyd passes at the end: for 200k
descriptors and 2000 words it costs a few seconds on 2 cores, where full Lloyd to convergence costs minutes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np


def orb_descriptors(rgb: np.ndarray, n_features: int = 1000) -> np.ndarray:
    """``uint8 [N, 32]`` ORB descriptors of a uint8 RGB ``[H, W, 3]`` image (N may be 0)."""
    import cv2

    gray = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
    orb = cv2.ORB_create(nfeatures=n_features)
    _, des = orb.detectAndCompute(gray, None)
    return np.zeros((0, 32), np.uint8) if des is None else des


def _cluster_sums(x: np.ndarray, a: np.ndarray, k: int) -> np.ndarray:
    """``[k, D]`` sum of the rows of ``x [n, D]`` per label ``a [n]`` (a sparse product; np.add.at is slow)."""
    from scipy.sparse import csr_matrix

    s = csr_matrix((np.ones(len(a), np.float32), (a, np.arange(len(a)))), shape=(k, len(a)))
    return np.asarray(s @ x, dtype=np.float32)


def _sq_dists(x: np.ndarray, c: np.ndarray, c_sq: np.ndarray) -> np.ndarray:
    """``[n, k]`` squared distances up to the per-row constant ``||x||^2`` (irrelevant for argmin)."""
    return c_sq[None, :] - 2.0 * (x @ c.T)


def binary_kmeans(
    descriptors: np.ndarray,
    k: int,
    seed: int = 0,
    batch: int = 4096,
    iters: int = 200,
    lloyd_passes: int = 2,
    progress: Callable[[str], None] | None = None,
) -> np.ndarray:
    """Cluster binary descriptors into ``k`` binary words.

    Args:
        descriptors: ``uint8 [N, B]`` packed bits (ORB: B = 32), N >= k.
        k: number of words.
        seed: seeds the initial centres, the mini-batches and reseeding of empty clusters.
        batch, iters: mini-batch size and number of mini-batch steps.
        lloyd_passes: full assignment + mean passes after the mini-batch phase.

    Returns:
        ``uint8 [k, B]`` packed binary words (bit-wise majority of each cluster).
    """
    descriptors = np.ascontiguousarray(descriptors, np.uint8)
    if descriptors.ndim != 2:
        raise ValueError(f"binary_kmeans: descriptors must be [N, B], got {descriptors.shape}")
    uniq = np.unique(descriptors, axis=0)
    if len(uniq) < k:
        raise ValueError(f"binary_kmeans: {len(uniq)} distinct descriptors cannot make {k} words; use a smaller vocabulary")
    rng = np.random.default_rng(seed)
    x = np.unpackbits(descriptors, axis=1).astype(np.float32)
    centres = np.unpackbits(uniq[rng.choice(len(uniq), k, replace=False)], axis=1).astype(np.float32)
    counts = np.zeros(k, np.float64)
    for it in range(iters):
        xb = x[rng.integers(0, len(x), min(batch, len(x)))]
        a = np.argmin(_sq_dists(xb, centres, (centres**2).sum(1)), axis=1)
        # Per-centre learning rate 1 / (points seen): each centre is the running mean of its assignments.
        nb = np.bincount(a, minlength=k).astype(np.float32)
        counts += nb
        sums = _cluster_sums(xb, a, k)
        hit = nb > 0
        eta = (nb[hit] / counts[hit]).astype(np.float32)[:, None]
        centres[hit] = (1 - eta) * centres[hit] + eta * (sums[hit] / nb[hit, None])
        if progress and (it + 1) % 50 == 0:
            progress(f"  k-means mini-batch {it + 1}/{iters}")
    for p in range(lloyd_passes):
        c_sq = (centres**2).sum(1)
        a = np.concatenate(
            [np.argmin(_sq_dists(x[s : s + 32768], centres, c_sq), axis=1) for s in range(0, len(x), 32768)]
        )
        n = np.bincount(a, minlength=k)
        sums = _cluster_sums(x, a, k)
        full = n > 0
        centres[full] = sums[full] / n[full, None]
        empty = np.flatnonzero(~full)
        if len(empty):  # an empty cluster restarts on a random descriptor rather than staying a dead word
            centres[empty] = x[rng.choice(len(x), len(empty), replace=False)]
        if progress:
            progress(f"  k-means Lloyd pass {p + 1}/{lloyd_passes} ({len(empty)} empty clusters reseeded)")
    return np.packbits(centres >= 0.5, axis=1)


def assign_words(descriptors: np.ndarray, words: np.ndarray) -> np.ndarray:
    """``int64 [N]`` index of the nearest word (Hamming) of each ``uint8 [N, B]`` descriptor."""
    if len(descriptors) == 0:
        return np.zeros(0, np.int64)
    import cv2

    matches = cv2.BFMatcher(cv2.NORM_HAMMING).match(np.ascontiguousarray(descriptors), words)
    out = np.empty(len(descriptors), np.int64)
    for m in matches:
        out[m.queryIdx] = m.trainIdx
    return out


@dataclass
class OrbBow:
    """ORB bag of words with TF-IDF weights and cosine similarity.

    Attributes:
        vocab_size: number of visual words.
        n_features: ORB features per image.
        seed: k-means seed.
        iters: mini-batch k-means steps (batch 4096).
        words: ``uint8 [vocab_size, 32]`` the vocabulary after :meth:`fit`.
        idf: ``float32 [vocab_size]`` ``log(N / n_w)`` over the N training images (0 for unseen words).
        fit_timing: seconds spent in ORB extraction, k-means and IDF by the last :meth:`fit`.
    """

    vocab_size: int = 2000
    n_features: int = 1000
    seed: int = 0
    iters: int = 200
    progress: Callable[[str], None] | None = None
    name: str = "orb-bow"
    words: np.ndarray | None = field(default=None, repr=False)
    idf: np.ndarray | None = field(default=None, repr=False)
    fit_timing: dict = field(default_factory=dict, repr=False)

    def fit(self, frames: Sequence) -> None:
        """Learn the vocabulary and IDF weights from the ORB descriptors of ``frames``."""
        t0 = time.perf_counter()
        per_image = [orb_descriptors(f.rgb, self.n_features) for f in frames]
        allx = np.concatenate([d for d in per_image if len(d)] or [np.zeros((0, 32), np.uint8)])
        t1 = time.perf_counter()
        if self.progress:
            self.progress(f"orb-bow: {len(allx)} descriptors from {len(frames)} images, {self.vocab_size} words")
        self.words = binary_kmeans(allx, self.vocab_size, seed=self.seed, iters=self.iters, progress=self.progress)
        t2 = time.perf_counter()
        df = np.zeros(self.vocab_size, np.float64)
        for d in per_image:
            df[np.unique(assign_words(d, self.words))] += 1
        n = len(per_image)
        self.idf = np.where(df > 0, np.log(n / np.maximum(df, 1)), 0.0).astype(np.float32)
        self.fit_timing = {"orb_s": t1 - t0, "kmeans_s": t2 - t1, "idf_s": time.perf_counter() - t2,
                           "descriptors": int(len(allx))}

    def describe(self, frame) -> np.ndarray:
        """``float32 [vocab_size]`` unit TF-IDF vector (all zero for an image without features)."""
        if self.words is None:
            raise RuntimeError("OrbBow.describe before fit: the vocabulary is not trained")
        w = assign_words(orb_descriptors(frame.rgb, self.n_features), self.words)
        tf = np.bincount(w, minlength=self.vocab_size).astype(np.float32) / max(len(w), 1)
        v = tf * self.idf
        nrm = float(np.linalg.norm(v))
        return v / nrm if nrm > 0 else v

    def score(self, query: np.ndarray, places: np.ndarray) -> np.ndarray:
        """Cosine similarity ``[P]``."""
        return places @ query

