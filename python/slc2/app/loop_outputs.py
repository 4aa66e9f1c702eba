"""Loop-closure outputs of a run folder: ``loops.json``, ``place_frames.txt`` and ``loops.png``.

Written after the SLAM has finished (``app/pipeline.py``), atomically (temp name, then rename). ``loops.png`` shows
the estimate top-down with the accepted loop edges, and the ground truth where the dataset has it (read here,
after the run, like the metrics; the estimate is drawn aligned to it by the SE(3) fit of the ATE).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .._atomic import atomic_path, atomic_write

__all__ = ["LOOP_OUTPUTS", "write_loop_outputs"]

LOOP_OUTPUTS = ("loops.json", "place_frames.txt", "loops.png")


def _plot(path: Path, est: np.ndarray, gt: np.ndarray | None, edges: list[tuple[int, int]], title: str) -> None:
    from matplotlib.figure import Figure

    ref = gt if gt is not None else est
    drop = int(np.argmin(np.ptp(ref, axis=0)))  # the up axis has the smallest extent on a walk
    a, b = [i for i in range(3) if i != drop]
    fig = Figure(figsize=(6, 6))
    ax = fig.subplots()
    if gt is not None:
        ax.plot(gt[:, a], gt[:, b], "k-", lw=1.0, label="ground truth")
    ax.plot(est[:, a], est[:, b], "r-", lw=1.0, label="estimate" + (" (aligned)" if gt is not None else ""))
    for n, (i, j) in enumerate(edges):
        ax.plot([est[i, a], est[j, a]], [est[i, b], est[j, b]], "b-", lw=2.0, label="accepted loop" if n == 0 else None)
        ax.plot([est[i, a], est[j, a]], [est[i, b], est[j, b]], "bo", ms=4)
    names = "xyz"
    ax.set_xlabel(f"{names[a]} [m]")
    ax.set_ylabel(f"{names[b]} [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=100, format="png")


def write_loop_outputs(out: Path, slam, ds, ids: list[int], poses: np.ndarray) -> dict | None:
    """Write the three files (nothing without loop closure) and return the run.json summary."""
    lc = slam.loops
    if lc is None:
        return None
    summary = lc.summary()
    # frame indices are the run's (0 = its first frame); the source indices are the dataset's own
    log = [{**r, "query_source_index": int(ds.source_index(r["query_frame"])),
            "place_source_index": int(ds.source_index(r["place_frame"]))} for r in lc.log]
    atomic_write(out / "loops.json", json.dumps({"summary": summary, "loops": log}, indent=2) + "\n")
    rows = [f"{slam.kf_frames[k]} {ds.source_index(slam.kf_frames[k])} {k}" for k in lc.hier.places]
    atomic_write(out / "place_frames.txt", "# frame source_index keyframe\n" + "\n".join(rows) + "\n")
    pos = poses[:, :3, 3]
    row_of = {f: r for r, f in enumerate(ids)}
    edges = [(row_of[r["query_frame"]], row_of[r["place_frame"]]) for r in lc.log if r["accepted"]]
    gt_pos = None
    try:
        gt_all = np.asarray(ds.poses())[ids]
    except (AttributeError, NotImplementedError):
        gt_all = None
    if gt_all is not None and np.isfinite(gt_all).all() and len(ids) >= 3:
        from ..geometry.align import umeyama

        rot, t, _ = umeyama(pos, gt_all[:, :3, 3])
        pos = pos @ rot.T + t
        gt_pos = gt_all[:, :3, 3]
    n_acc, n_places = summary["loops_accepted"], summary["place_frames"]
    _plot(out / "loops.png", pos, gt_pos, edges, f"{n_acc} accepted loop{'' if n_acc == 1 else 's'}, "
          f"{n_places} place frame{'' if n_places == 1 else 's'}")
    return summary
