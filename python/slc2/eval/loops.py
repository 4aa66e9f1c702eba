"""The loop-detection protocol of SLC2-SLAM (Ming et al., "SLC2-SLAM: Semantic-guided Loop Closure using
Shared Latent Code for NeRF SLAM", RA-L 2025), with any retrieval method plugged in.

Protocol (ground truth builds the evaluation set only; methods never see a pose):

1. Keyframes: every ``keyframe_every``-th frame of the sequence (indices 0, 5, 10, ...).
2. Place frames: walking the keyframes in order, a keyframe becomes a place when its depth overlap
   (:func:`slc2.geometry.overlap.frame_overlap`) with every earlier place is below ``place_overlap``; or,
   with ``place_spacing_m`` > 0 (the paper's place-recognition setup, its Table III: sparse places), when its
   GT camera centre is at least that far from every earlier place's. Every other keyframe is a query.
3. Candidates of a query: the places more than ``exclude_window`` frames away from it (both directions).
4. A candidate is a true match under the protocol's ``criterion`` (:data:`CRITERIA`; all three are computed):
   ``paper``: its GT camera centre lies within ``true_dist_m`` (1 m) of the query's and its GT orientation
   within ``true_angle_deg`` (35 deg), the paper's; ``strict``: within 0.3 m and 30 deg; ``overlap``: the two
   frames' depth overlap under GT poses (:func:`slc2.geometry.overlap.frame_overlap`, the measure loop
   validation uses) is at least ``true_overlap`` (0.3). The overlap criterion is what loop closure needs: a
   pair whose surfaces coincide gives an ICP edge whatever the cameras' distance, while two cameras 0.9 m
   apart back to back share nothing (OverlapNet, Chen et al., RSS 2020, defines loops by overlap for the same
   reason). A query with at least one true candidate is a *positive*.
5. A method scores every candidate; its top-1 is the highest score. Sweeping a decision threshold on the
   top-1 score gives precision ``TP / (TP + FP)`` and recall ``TP / positives`` (TP: accepted and correct);
   the best-F1 operating point is reported. Place-recognition recall@K is the fraction of positives whose
   K best candidates contain a true match.

Frame indices are positions in the sequence as read (after any reader stride). Under :data:`MIN_PLACES`
places the protocol cannot separate methods (every query has the same few candidates).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Callable, Protocol, Sequence, runtime_checkable

import numpy as np

from ..geometry.overlap import DepthView, frame_overlap, make_view
from ..geometry.se3 import rotation_angle_deg


#: Fewer places than this and the protocol cannot tell methods apart (``slc2 eval loops`` warns): a query
#: picks its top-1 among the places outside its window, so with 1 place every method picks the same one and
#: scores the same precision, recall and F1 (1.000 where that place is true), and recall@K is 1 for every
#: method with fewer than K candidates; 3 is the least for which recall@1, @2 and @3 can all differ.
MIN_PLACES = 3

#: Ground truths of a true match (module docstring, step 4).
CRITERIA = ("paper", "strict", "overlap")
#: The strict criterion's distance (m) and angle (deg).
STRICT = (0.3, 30.0)


@runtime_checkable
class LoopMethod(Protocol):
    """A place-recognition method under test.

    ``fit`` sees the sequence's keyframes (poses removed) before anything is described, e.g. to train a
    vocabulary; ``describe`` turns one frame into a vector; ``score`` compares one query vector ``[D]``
    with stacked place vectors ``[P, D]`` and returns ``[P]`` similarities (higher = more alike).
    """

    name: str

    def fit(self, frames: Sequence) -> None: ...

    def describe(self, frame) -> np.ndarray: ...

    def score(self, query: np.ndarray, places: np.ndarray) -> np.ndarray: ...


@dataclass
class LoopProtocol:
    """Parameters of the protocol (defaults: the paper's).

    Attributes:
        keyframe_every: keyframe spacing, frames.
        place_overlap: a keyframe is a new place when its overlap with every earlier place is below this.
        depth_tol: depth agreement of the overlap test, m.
        overlap_step: pixel subsampling of the overlap's source points (1 = every pixel; 2 changes the
            overlap of the README's loop pair 945/250 by 0.001).
        exclude_window: candidates closer than or equal to this many frames to the query are ignored.
        true_dist_m, true_angle_deg: the ``paper`` criterion: a retrieval is correct within both.
        true_overlap: the ``overlap`` criterion: a retrieval is correct when the GT depth overlap reaches it.
        criterion: the ground truth of the top-level figures (:data:`CRITERIA`); every criterion is computed.
        place_spacing_m: > 0 selects places by GT camera spacing (at least this far from every earlier place)
            instead of by overlap (``place_overlap`` then unused); 0 = by overlap.
    """

    keyframe_every: int = 5
    place_overlap: float = 0.3
    depth_tol: float = 0.05
    overlap_step: int = 2
    exclude_window: int = 30
    true_dist_m: float = 1.0
    true_angle_deg: float = 35.0
    true_overlap: float = 0.3
    criterion: str = "paper"
    place_spacing_m: float = 0.0

    def __post_init__(self) -> None:
        if self.criterion not in CRITERIA:
            raise ValueError(f"criterion must be one of {', '.join(CRITERIA)}, got {self.criterion!r}")
        if not 0 < self.true_overlap <= 1:
            raise ValueError(f"true_overlap must be in (0, 1], got {self.true_overlap}")
        if self.place_spacing_m < 0:
            raise ValueError(f"place_spacing_m must be >= 0, got {self.place_spacing_m}")
        if self.keyframe_every < 1:
            raise ValueError(f"keyframe_every must be >= 1, got {self.keyframe_every}")
        if not 0 < self.place_overlap <= 1:
            raise ValueError(f"place_overlap must be in (0, 1], got {self.place_overlap}")
        if self.exclude_window < 0:
            raise ValueError(f"exclude_window must be >= 0, got {self.exclude_window}")
        if not (self.true_dist_m > 0 and self.true_angle_deg > 0):
            raise ValueError(
                f"true-dist and true-angle must be positive, got {self.true_dist_m} m / {self.true_angle_deg} deg"
            )
        if self.depth_tol <= 0 or self.overlap_step < 1:
            raise ValueError("depth_tol must be > 0 and overlap_step >= 1")


@dataclass
class LoopEvalSet:
    """The ground-truth side of the protocol.

    Attributes:
        place_ids: ``int64 [P]`` frame indices of the places.
        query_ids: ``int64 [Q]`` frame indices of the queries.
        candidates: ``bool [Q, P]`` the place is a candidate of the query (outside the exclusion window).
        truth: ``bool [Q, P]`` candidate and true under the protocol's criterion.
        truths: ``{criterion: bool [Q, P]}`` for every criterion computed (``truth`` is one of them).
    """

    place_ids: np.ndarray
    query_ids: np.ndarray
    candidates: np.ndarray
    truth: np.ndarray
    truths: dict = dataclasses.field(default_factory=dict)

    def under(self, criterion: str) -> "LoopEvalSet":
        """The same set judged by another criterion."""
        if criterion not in self.truths:
            raise ValueError(f"the evaluation set has no {criterion!r} ground truth (has: {', '.join(self.truths)})")
        return dataclasses.replace(self, truth=self.truths[criterion])

    @property
    def positives(self) -> np.ndarray:
        """``bool [Q]``: the query has a true match."""
        return self.truth.any(axis=1)


def select_places(views: Sequence[DepthView], threshold: float = 0.3, depth_tol: float = 0.05) -> list[int]:
    """Greedy place selection: position ``k`` is a place when ``frame_overlap`` with every earlier place
    is below ``threshold``. The first view is always a place. Returns positions into ``views``."""
    places: list[int] = []
    for k, v in enumerate(views):
        if all(frame_overlap(v, views[p], depth_tol) < threshold for p in places):
            places.append(k)
    return places


def select_places_by_spacing(poses: np.ndarray, spacing_m: float) -> list[int]:
    """Greedy sparse places: position ``k`` of ``poses [N, 4, 4]`` is a place when its camera centre is at
    least ``spacing_m`` from every earlier place's. The first is always a place."""
    centres = np.asarray(poses, np.float64)[:, :3, 3]
    places: list[int] = []
    for k, c in enumerate(centres):
        if all(np.linalg.norm(c - centres[p]) >= spacing_m for p in places):
            places.append(k)
    return places


def overlap_matches(query_views: Sequence[DepthView], place_views: Sequence[DepthView], candidates: np.ndarray,
                    threshold: float, depth_tol: float) -> np.ndarray:
    """``bool [Q, P]``: candidate pairs whose :func:`frame_overlap` is at least ``threshold``.

    A pair whose camera centres are further apart than the sum of the two views' farthest points (plus
    ``depth_tol``) cannot share a point and is skipped without projecting (exactly 0).
    """
    def reach(v: DepthView) -> float:
        return float(np.linalg.norm(v.points - v.c2w[:3, 3], axis=1).max()) if len(v.points) else 0.0

    rq, rp = [reach(v) for v in query_views], [reach(v) for v in place_views]
    out = np.zeros(candidates.shape, bool)
    for qi, pi in zip(*np.nonzero(candidates)):
        a, b = query_views[qi], place_views[pi]
        if np.linalg.norm(a.c2w[:3, 3] - b.c2w[:3, 3]) > rq[qi] + rp[pi] + depth_tol:
            continue
        out[qi, pi] = frame_overlap(a, b, depth_tol) >= threshold
    return out


def true_matches(query_poses: np.ndarray, place_poses: np.ndarray, dist_m: float, angle_deg: float) -> np.ndarray:
    """``bool [Q, P]``: camera centres within ``dist_m`` and orientations within ``angle_deg`` (rotations
    projected onto SO(3) first, see :func:`slc2.geometry.align.project_to_so3`).

    Args:
        query_poses: ``[Q, 4, 4]`` c2w. place_poses: ``[P, 4, 4]`` c2w.
    """
    from ..geometry.align import project_to_so3

    query_poses, place_poses = project_to_so3(query_poses), project_to_so3(place_poses)
    d = np.linalg.norm(query_poses[:, None, :3, 3] - place_poses[None, :, :3, 3], axis=-1)
    rel = np.swapaxes(query_poses[:, None, :3, :3], -1, -2) @ place_poses[None, :, :3, :3]
    return (d <= dist_m) & (rotation_angle_deg(rel) <= angle_deg)


def build_eval_set(
    frame_ids: np.ndarray, poses: np.ndarray, place_pos: Sequence[int], proto: LoopProtocol,
    views: Sequence[DepthView] | None = None,
) -> LoopEvalSet:
    """The evaluation set from keyframe indices ``[N]``, their GT poses ``[N, 4, 4]`` and the positions of
    the places among them (from :func:`select_places`). ``views`` (the keyframes' :class:`DepthView` under GT
    poses) add the ``overlap`` ground truth; without them the ``paper`` and ``strict`` ones only."""
    frame_ids = np.asarray(frame_ids, np.int64)
    poses = np.asarray(poses, np.float64)
    if poses.shape != (len(frame_ids), 4, 4):
        raise ValueError(f"build_eval_set: poses {poses.shape} do not match {len(frame_ids)} keyframes")
    is_place = np.zeros(len(frame_ids), bool)
    is_place[list(place_pos)] = True
    pid, qid = frame_ids[is_place], frame_ids[~is_place]
    cand = np.abs(qid[:, None] - pid[None, :]) > proto.exclude_window
    q, p = poses[~is_place], poses[is_place]
    truths = {"paper": cand & true_matches(q, p, proto.true_dist_m, proto.true_angle_deg),
              "strict": cand & true_matches(q, p, *STRICT)}
    if views is not None:
        if len(views) != len(frame_ids):
            raise ValueError(f"build_eval_set: {len(views)} views for {len(frame_ids)} keyframes")
        qv = [v for v, pl in zip(views, is_place) if not pl]
        pv = [v for v, pl in zip(views, is_place) if pl]
        truths["overlap"] = overlap_matches(qv, pv, cand, proto.true_overlap, proto.depth_tol)
    if proto.criterion not in truths:
        raise ValueError(f"criterion {proto.criterion!r} needs the keyframes' depth views")
    return LoopEvalSet(place_ids=pid, query_ids=qid, candidates=cand, truth=truths[proto.criterion],
                       truths=truths)


def evaluation_set_from_frames(
    frames: Sequence, proto: LoopProtocol, progress: Callable[[str], None] | None = None
) -> LoopEvalSet:
    """Build the evaluation set from keyframes (objects with ``index``, ``depth``, ``K``, ``pose``).

    ``frames`` must already be the keyframes (see :func:`keyframe_positions`); every pose must be known,
    since a keyframe without ground truth can be neither judged nor fairly skipped.
    """
    views, ids, poses = [], [], []
    for f in frames:
        if f.pose is None or not np.isfinite(f.pose).all():
            raise ValueError(f"keyframe {f.index} has no valid ground-truth pose; the loop protocol needs all")
        views.append(make_view(f.depth, f.K, f.pose, proto.overlap_step))
        ids.append(f.index)
        poses.append(f.pose)
    if len(views) < 2:
        raise ValueError(f"the loop protocol needs at least 2 keyframes, got {len(views)}")
    t0 = time.perf_counter()
    if proto.place_spacing_m > 0:
        places = select_places_by_spacing(np.stack(poses), proto.place_spacing_m)
    else:
        places = select_places(views, proto.place_overlap, proto.depth_tol)
    if progress:
        progress(f"places: {len(places)} of {len(views)} keyframes ({time.perf_counter() - t0:.1f} s)")
    t0 = time.perf_counter()
    es = build_eval_set(np.array(ids), np.stack(poses), places, proto, views)
    if progress:
        progress(f"ground truths: {', '.join(f'{c} {int(t.any(1).sum())} positives' for c, t in es.truths.items())}"
                 f" ({time.perf_counter() - t0:.1f} s)")
    return es


def keyframe_positions(n_frames: int, every: int) -> np.ndarray:
    """Positions ``0, every, 2 every, ...`` below ``n_frames``."""
    return np.arange(0, n_frames, every, dtype=np.int64)


@dataclass
class LoopMetrics:
    """One method's results. ``recall_at`` is recall@1, @2, @3; ``threshold`` the best-F1 operating point."""

    precision: float
    recall: float
    f1: float
    recall_at: list[float]
    ms_per_query: float
    threshold: float = float("nan")

    def to_json(self) -> dict:
        return {
            "precision": self.precision,
            "recall": self.recall,
            "f1": self.f1,
            "recall_at": list(self.recall_at),
            "ms_per_query": self.ms_per_query,
        }


def _f1(p: float, r: float) -> float:
    return 2 * p * r / (p + r) if p + r > 0 else 0.0


def retrieval_metrics(scores: np.ndarray, es: LoopEvalSet, ks: Sequence[int] = (1, 2, 3)) -> LoopMetrics:
    """Precision/recall/F1 at top-1 with the threshold swept (best F1) and recall@K.

    Args:
        scores: ``[Q, P]`` similarities; entries outside ``es.candidates`` are ignored. Ties are broken by
            the lower place index (deterministic).
        es: the evaluation set.
    """
    scores = np.asarray(scores, np.float64)
    if scores.shape != es.candidates.shape:
        raise ValueError(f"scores have shape {scores.shape}, expected {es.candidates.shape}")
    if not np.isfinite(scores[es.candidates]).all():
        raise ValueError("a method returned a non-finite score for a candidate")
    masked = np.where(es.candidates, scores, -np.inf)
    order = np.argsort(-masked, axis=1, kind="stable")
    ranked_truth = np.take_along_axis(es.truth, order, axis=1)
    has_cand = es.candidates.any(axis=1)
    pos = es.positives
    n_pos = int(pos.sum())

    top_score = masked[np.arange(len(masked)), order[:, 0]][has_cand]
    top_ok = ranked_truth[has_cand, 0]
    best = (0.0, 0.0, 0.0, float("nan"))
    if n_pos and len(top_score):
        o = np.argsort(-top_score, kind="stable")
        s, c = top_score[o], top_ok[o].astype(np.float64)
        tp, fp = np.cumsum(c), np.cumsum(1 - c)
        # Evaluate only at the end of each run of equal scores: a threshold accepts all of them or none.
        last = np.r_[s[1:] != s[:-1], True]
        for i in np.flatnonzero(last):
            p, r = tp[i] / (tp[i] + fp[i]), tp[i] / n_pos
            f = _f1(p, r)
            if f > best[2]:
                best = (float(p), float(r), float(f), float(s[i]))
    recall_at = []
    for k in ks:
        hit = ranked_truth[:, :k].any(axis=1)
        recall_at.append(float(hit[pos].mean()) if n_pos else 0.0)
    return LoopMetrics(best[0], best[1], best[2], recall_at, ms_per_query=float("nan"), threshold=best[3])


def expected_random_metrics(es: LoopEvalSet, ks: Sequence[int] = (1, 2, 3)) -> LoopMetrics:
    """What a method with random scores gets on average.

    A query with ``n`` candidates of which ``m`` are true has a correct top-1 with probability ``m / n`` and a
    true match among its top K with probability ``1 - C(n - m, K) / C(n, K)``. Random scores carry no
    information, so any threshold keeps a random subset of queries: expected precision is the same at every
    threshold and recall is largest when all are accepted, which is the operating point reported.
    """
    n = es.candidates.sum(axis=1)
    m = es.truth.sum(axis=1)
    has = n > 0
    p_top = np.where(has, m / np.maximum(n, 1), 0.0)
    n_pos = int(es.positives.sum())
    precision = float(p_top[has].mean()) if has.any() else 0.0
    recall = float(p_top.sum() / n_pos) if n_pos else 0.0
    rat = []
    for k in ks:
        vals = [1.0 - math.comb(int(nn - mm), k) / math.comb(int(nn), k) if k <= nn else 1.0
                for nn, mm in zip(n[es.positives], m[es.positives])]
        rat.append(float(np.mean(vals)) if vals else 0.0)
    return LoopMetrics(precision, recall, _f1(precision, recall), rat, ms_per_query=float("nan"))


def strip_ground_truth(frame):
    """A copy of a frame without its pose, so a method cannot use ground truth even by accident."""
    return dataclasses.replace(frame, pose=None)


def score_method(
    method: LoopMethod,
    places: Sequence,
    queries: Sequence,
    es: LoopEvalSet,
    fit_frames: Sequence | None = None,
    fit: bool = True,
) -> tuple[np.ndarray, float]:
    """Run a method: fit on ``fit_frames`` (default places + queries; skipped with ``fit=False`` for a
    method fitted already), describe the places, then per query describe it and score its candidates.

    Returns:
        ``scores [Q, P]`` (``-inf`` outside the candidates) and milliseconds per query (describe + score).
    """
    if fit:
        todo = fit_frames if fit_frames is not None else list(places) + list(queries)
        method.fit([strip_ground_truth(f) for f in todo])
    db = np.stack([np.asarray(method.describe(strip_ground_truth(f))) for f in places])
    scores = np.full(es.candidates.shape, -np.inf)
    t0 = time.perf_counter()
    for qi, f in enumerate(queries):
        cand = np.flatnonzero(es.candidates[qi])
        q = np.asarray(method.describe(strip_ground_truth(f)))
        if len(cand):
            s = np.asarray(method.score(q, db[cand]), np.float64)
            if s.shape != (len(cand),):
                raise ValueError(f"{method.name}.score returned shape {s.shape}, expected ({len(cand)},)")
            scores[qi, cand] = s
    ms = (time.perf_counter() - t0) * 1000.0 / max(len(queries), 1)
    return scores, ms


def evaluate_method(method: LoopMethod, places: Sequence, queries: Sequence, es: LoopEvalSet,
                    fit_frames: Sequence | None = None) -> LoopMetrics:
    """:func:`score_method` then :func:`retrieval_metrics`; a method with an ``expected(es)`` method (the
    random baseline) reports those analytic expectations, timed on one sampled run."""
    return evaluate_method_criteria(method, places, queries, es, fit_frames)[None]


def evaluate_method_criteria(method: LoopMethod, places: Sequence, queries: Sequence, es: LoopEvalSet,
                             fit_frames: Sequence | None = None) -> dict:
    """One scoring run judged by every criterion of ``es``: ``{None: metrics under es.truth, criterion:
    metrics, ...}``."""
    scores, ms = score_method(method, places, queries, es, fit_frames)
    expected = getattr(method, "expected", None)
    out = {}
    for key, judged in [(None, es)] + [(c, es.under(c)) for c in es.truths]:
        res = expected(judged) if callable(expected) else retrieval_metrics(scores, judged)
        res.ms_per_query = ms
        out[key] = res
    return out


def split_frames(frames: Sequence, es: LoopEvalSet) -> tuple[list, list]:
    """The keyframes of ``es``'s places and queries, in the order of ``es.place_ids`` / ``es.query_ids``."""
    by_id = {int(f.index): f for f in frames}
    return [by_id[int(i)] for i in es.place_ids], [by_id[int(i)] for i in es.query_ids]


def evaluate_loops(
    frames: Sequence,
    methods: Sequence[LoopMethod],
    proto: LoopProtocol,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """The whole protocol on keyframes already read (see :func:`slc2.eval.datasets.load_keyframes`).

    Every method is fitted on all keyframes (poses removed), as the reference figures of the issue were.

    Returns:
        ``{"places": n, "queries": n, "positives": n, "criterion": name, "methods": {name:
        LoopMetrics.to_json()}, "criteria": {criterion: {"positives": n, "methods": {...}}}}``: the top level
        under ``proto.criterion``, ``criteria`` under each of :data:`CRITERIA`.
    """
    es = evaluation_set_from_frames(frames, proto, progress)
    places, queries = split_frames(frames, es)
    out = {
        "places": int(len(es.place_ids)),
        "queries": int(len(es.query_ids)),
        "positives": int(es.positives.sum()),
        "criterion": proto.criterion,
        "methods": {},
        "criteria": {c: {"positives": int(t.any(axis=1).sum()), "methods": {}} for c, t in es.truths.items()},
    }
    for m in methods:
        t0 = time.perf_counter()
        res = evaluate_method_criteria(m, places, queries, es, fit_frames=frames)
        top = res[None]
        if progress:
            progress(f"{m.name}: F1 {top.f1:.3f}, recall@1 {top.recall_at[0]:.3f} ({time.perf_counter() - t0:.1f} s)")
        out["methods"][m.name] = top.to_json()
        for c in es.truths:
            out["criteria"][c]["methods"][m.name] = res[c].to_json()
    return out
