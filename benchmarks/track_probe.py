"""Is a run's per-frame pose noise the tracker's or the map's? (issue 13, benchmarks/RESULTS.md, "Third session")

Re-tracks frames ``A:B`` of a finished ``slc2 run`` against the run's *final* map (its checkpoint), each from the
run's own pose, with the preset's tracking and with more work (more iterations without the early stop; more rays
as well), three pixel draws each. Prints, per variant, the frame-to-frame relative pose error against the ground
truth (read here, after the run) and the spread of the pose over the draws. If more work lowers the error, the
tracker limits; if it does not, the map does.

Usage::

    PYTHONPATH=python python benchmarks/track_probe.py DATASET RUN_DIR A B [--draws 3]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

VARIANTS = {
    "preset": {},
    "30 iterations, no early stop": dict(iters=30, converge_tol=0.0, extra_iters=0),
    "1024 rays, 30 iterations": dict(rays=1024, iters=30, converge_tol=0.0, extra_iters=0),
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("run", help="a finished slc2 run folder (checkpoint.pt, config.yaml, trajectory.txt)")
    ap.add_argument("start", type=int, help="first frame, counted from the run's first")
    ap.add_argument("stop", type=int, help="last frame (exclusive)")
    ap.add_argument("--draws", type=int, default=3, help="pixel draws per frame and variant (3)")
    args = ap.parse_args(argv)
    import torch

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from loop_diagnostics import _trajectory, rpe

    from slc2.slam.frames import to_tensors
    from slc2.app.pipeline import load_run
    from slc2.slam.tracker import track_frame

    torch.set_num_threads(1)
    run = Path(args.run)
    slam, ds = load_run(run, args.dataset)  # the run's frames at the run's image size
    cfg = slam.cfg
    gt, est = ds.poses(), _trajectory(run)
    lo, hi = args.start, args.stop  # positions in the run (its --frames A:B start at 0)
    print(f"{run}, frames {lo}:{hi}: the run's own RPE_1 {100 * rpe(est[lo:hi], gt[lo:hi], 1).mean():.2f} cm")
    frames = [to_tensors(ds[i]) for i in range(lo, hi)]
    for name, override in VARIANTS.items():
        tcfg = dataclasses.replace(cfg.tracking, **override)
        poses = np.zeros((args.draws, hi - lo, 4, 4))
        for j, ft in enumerate(frames):
            init = torch.as_tensor(est[lo + j], dtype=torch.float32)
            for s in range(args.draws):
                res = track_frame(slam.field, ft, init, tcfg, slam._track_sampling, cfg.loss, cfg.sharpness,
                                  cfg.truncation, torch.Generator().manual_seed(s))
                poses[s, j] = res.c2w.double().numpy()
        errs = " / ".join(f"{100 * rpe(poses[s], gt[lo:hi], 1).mean():.2f}" for s in range(args.draws))
        spread = np.linalg.norm(poses[:, :, :3, 3] - poses[:, :, :3, 3].mean(0), axis=-1).mean()
        print(f"  {name}: RPE_1 {errs} cm over the draws; spread of a pose over the draws {100 * spread:.2f} cm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
