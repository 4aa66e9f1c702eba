"""Semantic accuracy of the map: SemNet's rendered labels at the keyframes' estimated poses against the
dataset's masks (mIoU, per-class IoU, pixel accuracy), as SLC2-SLAM reports it (Ming et al., RA-L 2025).

The keyframes are the frames SemNet was trained on (their pixels fill the ray store), so the same scores are
also given on held-out frames: the frame halfway between each two consecutive keyframes, rendered at its
estimated pose. Those frames never enter the ray store; mapping saw at most ``mapping.current_rays`` of their
pixels, once, while tracking them.

Unknown labels (-1) in the masks are ignored. A class counts in the mean when the masks contain it (a class
the masks never show has no defined IoU); ``classes`` lists exactly those.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["SemanticScores", "confusion_matrix", "evaluate_run_semantics", "heldout_positions", "scores_from_confusion"]


def confusion_matrix(pred: np.ndarray, gt: np.ndarray, n_classes: int) -> np.ndarray:
    """``int64 [C, C + 1]``: rows ground-truth class, columns predicted class, over the pixels with
    ``0 <= gt < C``; the last column counts pixels predicted as no class (outside ``[0, C)``), which lower
    their ground-truth class's IoU without adding a false positive to another class.

    Args:
        pred, gt: integer label images of one shape.
    """
    gt = np.asarray(gt).ravel().astype(np.int64)
    pred = np.asarray(pred).ravel().astype(np.int64)
    if gt.shape != pred.shape:
        raise ValueError(f"labels: prediction has {pred.size} pixels, ground truth {gt.size}")
    keep = (gt >= 0) & (gt < n_classes)
    gt, pred = gt[keep], np.where((pred[keep] >= 0) & (pred[keep] < n_classes), pred[keep], n_classes)
    cm = np.bincount(gt * (n_classes + 1) + pred, minlength=n_classes * (n_classes + 1))
    return cm.reshape(n_classes, n_classes + 1)


@dataclass
class SemanticScores:
    """``miou`` and ``pixel_acc`` in [0, 1]; ``classes``: name -> IoU of every class present in the masks;
    ``pixels``: the labelled pixels compared; ``views``: how many frames; ``heldout``: the same on held-out
    frames (see the module doc), where scored."""

    miou: float
    pixel_acc: float
    classes: dict[str, float]
    pixels: int
    views: int
    heldout: "SemanticScores | None" = None

    def to_json(self) -> dict:
        out = {"miou": self.miou, "pixel_acc": self.pixel_acc, "classes": dict(self.classes),
               "pixels": self.pixels, "views": self.views}
        if self.heldout is not None:
            out["heldout"] = self.heldout.to_json()
        return out


def scores_from_confusion(cm: np.ndarray, class_names: list[str], views: int = 0) -> SemanticScores:
    """IoU per class ``TP / (TP + FP + FN)`` from a ``[C, C + 1]`` matrix of :func:`confusion_matrix`."""
    n = cm.shape[0]
    tp = np.diag(cm[:, :n]).astype(np.float64)
    gt_count = cm.sum(axis=1).astype(np.float64)  # every labelled pixel of the class, missed ones included
    pred_count = cm[:, :n].sum(axis=0).astype(np.float64)
    union = gt_count + pred_count - tp
    present = gt_count > 0
    names = [class_names[c] if c < len(class_names) else f"class_{c}" for c in range(n)]
    ious = {names[c]: float(tp[c] / union[c]) for c in range(n) if present[c]}
    total = float(gt_count.sum())
    return SemanticScores(
        miou=float(np.mean(list(ious.values()))) if ious else float("nan"),
        pixel_acc=float(tp.sum() / total) if total else float("nan"),
        classes=ious, pixels=int(total), views=views,
    )


def heldout_positions(kf_frames: list[int], frame_ids: list[int]) -> list[int]:
    """Positions in ``frame_ids`` (the run's processed frames, dataset indices) of the frame halfway between
    each two consecutive keyframes ``kf_frames``; pairs with no frame between them give none."""
    pos = {f: i for i, f in enumerate(frame_ids)}
    keys = set(kf_frames)
    out = []
    for a, b in zip(kf_frames[:-1], kf_frames[1:]):
        mid = (a + b) // 2
        if mid not in keys and mid in pos:
            out.append(pos[mid])
    return out


def evaluate_run_semantics(slam, dataset, every: int = 1, max_width: int = 160) -> SemanticScores:
    """Render SemNet's labels at every ``every``-th keyframe of a finished run, and at every ``every``-th
    held-out frame (:func:`heldout_positions`) at its estimated pose, and score both.

    Args:
        slam: the run's SLAM restored from its checkpoint (:func:`slc2.app.pipeline.load_run`).
        dataset: the run's frames with their masks (``slam.view`` hides GT poses, not masks; this is the
            dataset itself, read here only for its labels).
        every: keyframe stride.
        max_width: render every ``ceil(W / max_width)``-th pixel (the masks are sampled on the same grid).

    Raises:
        ValueError: the dataset has no masks, or the run's map has no SemNet.
    """
    from ..slam.views import render_at

    names = list(dataset.info.class_names)
    if not names:
        raise ValueError(f"{dataset.info.root}: the dataset has no semantic masks")
    if slam.field.sem is None:
        raise ValueError("the run's map has no SemNet (it was made without semantic masks)")
    n = max(len(names), slam.field.cfg.n_classes)
    step = max(1, int(every))
    kf_views = [(slam.kf_frames[k], slam.kf_poses[k]) for k in range(0, len(slam.kf_frames), step)]
    poses = slam.map_poses()  # SemNet is read where the map holds what the frames saw
    held = heldout_positions(list(slam.kf_frames), list(slam.frame_ids))[::step]
    held_views = [(slam.frame_ids[i], poses[i]) for i in held]

    def score(views) -> SemanticScores:
        cm = np.zeros((n, n + 1), np.int64)
        for index, c2w in views:
            frame = dataset[index]
            if frame.semantics is None:
                continue
            _, r = render_at(slam, c2w, frame, max_width)
            gt = np.asarray(frame.semantics)[np.ix_(r["rows"], r["cols"])]
            cm += confusion_matrix(r["labels"], gt, n)
        return scores_from_confusion(cm, names, views=len(views))

    scores = score(kf_views)
    if held_views:
        scores.heldout = score(held_views)
    return scores
