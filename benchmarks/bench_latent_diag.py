"""Why the first keyframe's latent descriptor is an outlier (benchmarks/RESULTS.md, issue 15): per keyframe of a
finished run, the map's mean |SDF| at the back-projected sample points (how far the estimated pose puts the
frame's depth off the map's surface) and the VLAD distance of frame 0's descriptor to every other keyframe, beside
the distances among the others.

Usage::

    PYTHONPATH=python python benchmarks/bench_latent_diag.py DATASET RUN_DIR [--json PATH (benchmarks/results/bench_latent_diag.json)]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import result_path, run_metadata, write_result  # noqa: E402

from slc2.eval.datasets import load_keyframes  # noqa: E402
from slc2.eval.latent import LatentMethod
from slc2.eval.loops import strip_ground_truth
from slc2.loop.detector import transform
from slc2.app.pipeline import load_run

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("run", type=Path)
    ap.add_argument("--json", type=Path, default=result_path("bench_latent_diag"),
                    help="write the results here (benchmarks/results/bench_latent_diag.json; the committed ones are "
                         "named by sequence: bench_latent_diag_7scenes.json, bench_latent_diag_synth.json)")
    args = ap.parse_args()
    meta = run_metadata("latent_diag")
    frames = load_keyframes(args.dataset, 5)
    gt = np.stack([f.pose for f in frames])
    stripped = [strip_ground_truth(f) for f in frames]
    slam, _ = load_run(args.run, str(args.dataset))
    trunc = float(slam.cfg.truncation)
    out = {"dataset": str(args.dataset), "run": str(args.run)}
    for pixels in ("same", "fresh"):
        m = LatentMethod(slam, source="random", codebook_pixels=pixels)
        m.fit(stripped)
        desc = np.stack([m.describe(f) for f in stripped])
        d0 = np.linalg.norm(desc - desc[0], axis=1)[1:]
        iu = np.triu_indices(len(desc) - 1, 1)
        rest = np.linalg.norm(desc[1:, None] - desc[None, 1:], axis=-1)[iu]
        near0 = np.linalg.norm(gt[1:, :3, 3] - gt[0, :3, 3], axis=1) < 0.3
        out[f"codebook_{pixels}"] = {
            "frame0_to_others_mean": float(d0.mean()), "frame0_to_revisits_lt_0.3m_mean": float(d0[near0].mean()),
            "others_pairwise_mean": float(rest.mean()), "others_pairwise_p10_p90": np.percentile(rest, [10, 90]).tolist()}
    offsets = []
    with torch.no_grad():
        for f in stripped:
            i = m._pos[int(f.source_index)]
            s = m._samples(i)
            offsets.append(float(slam.field.sdf(transform(s.points, m._poses[i]).float()).abs().mean()) * trunc)
    off = np.array(offsets)
    out["surface_offset_m"] = {"frame0": float(off[0]), "others_mean": float(off[1:].mean()),
                               "others_min": float(off[1:].min()), "others_max": float(off[1:].max()),
                               "per_keyframe": dict(zip([int(f.index) for f in frames], off.round(5).tolist()))}
    out = write_result(args.json, meta, out)
    print(json.dumps({k: v for k, v in out.items() if k != "surface_offset_m"}, indent=1))
    print(json.dumps({k: v for k, v in out["surface_offset_m"].items() if k != "per_keyframe"}))


if __name__ == "__main__":
    main()
