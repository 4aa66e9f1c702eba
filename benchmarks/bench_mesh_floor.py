"""The floor of the mesh metric on the default synthetic scene: the GT mesh against itself, against a
re-triangulation of itself (every triangle split until no edge exceeds 1 m) and against a copy shifted by 1 cm
along z, at the default 200k samples. Writes JSON (``--json``) and prints one line per case."""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from slc2.data.synth import SynthConfig, synthesize
from slc2.eval.mesh import MeshData, evaluate_mesh, load_mesh, subdivide


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        gt = load_mesh(synthesize(Path(tmp) / "s", SynthConfig(frames=2, width=16, height=12)) / "mesh.ply")
    cases = {"itself": gt, "re-triangulated": subdivide(gt, 1.0),
             "shifted 1 cm in z": MeshData(gt.vertices + np.array([0.0, 0.0, 0.01]), gt.triangles)}
    out = {}
    for name, mesh in cases.items():
        t0 = time.perf_counter()
        r = evaluate_mesh(mesh, gt)
        out[name] = {**r.to_json(), "seconds": time.perf_counter() - t0}
        print(f"{name:18s} accuracy {r.accuracy_cm:.4f} cm  completion {r.completion_cm:.4f} cm  "
              f"ratio {r.completion_ratio_pct:.2f} %  {out[name]['seconds']:.2f} s")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
