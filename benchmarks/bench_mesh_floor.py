"""The floor of the mesh metric on the default synthetic scene: the GT mesh against itself, against a
re-triangulation of itself (every triangle split until no edge exceeds 1 m) and against a copy shifted by 1 cm
along z, at the default 200k samples. Writes JSON (``--json``, default benchmarks/results/bench_mesh_floor.json:
``{..metadata, "cases": {name: {"accuracy_cm", "completion_cm", "completion_ratio_pct", ..., "seconds"}}}``)
and prints one line per case."""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import result_path, run_metadata, write_result  # noqa: E402

from slc2.data.synth import SynthConfig, synthesize  # noqa: E402
from slc2.eval.mesh import MeshData, evaluate_mesh, load_mesh, subdivide  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", default=result_path("bench_mesh_floor"),
                    help="write the results here (benchmarks/results/bench_mesh_floor.json)")
    args = ap.parse_args()
    meta = run_metadata("mesh_floor")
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
    write_result(args.json, meta, {"cases": out})


if __name__ == "__main__":
    main()
