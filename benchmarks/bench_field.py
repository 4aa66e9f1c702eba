"""The fused native field (slc2.ops.field) against its torch twin (SceneField's torch path: the native hash-grid op
plus torch MLPs), forward + backward, interleaved in one run (benchmarks/_timing.py).

Cases (the cpu preset's field: 16 levels x 2 features, 2^16 rows, OneBlob 16, hidden 32, GeomNet 1 hidden layer,
ColorNet 2; points from ``bench_hashgrid.surface_points``, samples along camera rays near a surface):

* ``tracking``: 1024 rays x 43 samples, table and weights frozen, dL/dx only (the pose gradient).
* ``mapping``: 2048 x 43, dL/dtable (in place, touched rows), dL/dweights and dL/dx (BA moves the poses).
* ``tracking_cpu_preset`` / ``mapping_cpu_preset``: what the cpu preset runs a step (256 x 23; 1280 x 23).
* ``mapping_semantic``: the mapping case with SemNet (3 hidden layers, 20 classes).

Each case times one forward + backward (loss = sum of the outputs times fixed random weights) of both, and
checks them against each other (``max_rel_err``: largest |native - twin| / max |twin| over every output and
gradient).

    python benchmarks/bench_field.py [--quick] [--threads N] [--json PATH (benchmarks/results/bench_field.json)]

JSON ``summary``: ``speedup_tracking`` and ``speedup_mapping`` (twin ms / native ms, fwd+bwd, best of N), the
same for the other cases in ``cases``, ``isa`` (the block kernels' instruction set), ``threads``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import result_path, run_metadata, time_interleaved, write_result  # noqa: E402
from bench_hashgrid import surface_points  # noqa: E402

from slc2 import _backend  # noqa: E402
from slc2.model.field import FieldConfig, SceneField  # noqa: E402

CASES = {  # name: (rays, samples per ray, table grad, weight grad, classes)
    "tracking": (1024, 43, False, False, 0),
    "mapping": (2048, 43, True, True, 0),
    "tracking_cpu_preset": (256, 23, False, False, 0),
    "mapping_cpu_preset": (1280, 23, True, True, 0),
    "mapping_semantic": (2048, 43, True, True, 20),
}


def make_field(classes: int, seed: int) -> SceneField:
    torch.manual_seed(seed)
    f = SceneField(FieldConfig(n_classes=classes), np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]))
    with torch.no_grad():  # a trained-looking table: codes of the size mapping leaves them at
        f.grid.params.uniform_(-0.05, 0.05)
    return f


def step(field: SceneField, backend: str, x: torch.Tensor, w: dict, table_grad: bool, weight_grad: bool):
    """One forward + backward; returns the outputs and gradients (for the comparison)."""
    field.grid.params.requires_grad_(table_grad)
    for p in field.decoder_parameters():
        p.requires_grad_(weight_grad)
    xi = x.detach().requires_grad_(True)
    out = field(xi, semantics=True, backend=backend)
    loss = sum((out[k] * w[k]).sum() for k in out)
    loss.backward()
    res = {f"out_{k}": v.detach() for k, v in out.items()}
    res["grad_x"] = xi.grad
    for n, p in field.named_parameters():
        if p.grad is not None:
            res[f"grad_{n}"] = p.grad.clone()
            p.grad.zero_()
    field.grid.touched.zero_()
    return res


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.double() - b.double()).abs().max() / b.double().abs().max().clamp_min(1e-30))


def bench_case(name: str, reps: int, seed: int) -> dict:
    rays, samples, tg, wg, classes = CASES[name]
    field = make_field(classes, seed)
    x = surface_points(rays, seed)
    if samples != 43:  # the cpu preset's 23 samples: the first 12 uniform and 11 near the surface of each ray
        x = x.reshape(rays, 43, 3)[:, 21:].reshape(-1, 3).contiguous()
    gen = torch.Generator().manual_seed(seed + 1)
    w = {"sdf": torch.randn(x.shape[0], generator=gen), "rgb": torch.randn(x.shape[0], 3, generator=gen)}
    if classes:
        w["logits"] = torch.randn(x.shape[0], classes, generator=gen)
    ref = step(field, "torch", x, w, tg, wg)
    nat = step(field, "cpu", x, w, tg, wg)
    err = max(rel_err(nat[k], ref[k]) for k in ref)
    t = time_interleaved({be: (lambda be=be: step(field, be, x, w, tg, wg)) for be in ("torch", "cpu")}, "cpu", reps)
    row = {"points": int(x.shape[0]), "rays": rays, "samples": samples, "table_grad": tg, "weight_grad": wg,
           "classes": classes, "torch_ms": t["torch"]["min"], "native_ms": t["cpu"]["min"],
           "torch_median_ms": t["torch"]["median"], "native_median_ms": t["cpu"]["median"],
           "torch_cpu_ms": t["torch"]["cpu"], "native_cpu_ms": t["cpu"]["cpu"],
           "speedup": t["torch"]["min"] / t["cpu"]["min"], "speedup_cpu_time": t["torch"]["cpu"] / t["cpu"]["cpu"],
           "max_rel_err": err}
    print(f"  {name:22s} {row['points']:6d} pts  torch {row['torch_ms']:7.2f} ms  native {row['native_ms']:7.2f} ms"
          f"  {row['speedup']:.2f}x (cpu time {row['speedup_cpu_time']:.2f}x)  err {err:.1e}", file=sys.stderr,
          flush=True)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats (a smoke run)")
    ap.add_argument("--threads", type=int, default=2, help="torch and kernel threads (2)")
    ap.add_argument("--json", default=str(result_path("bench_field")), help="result file")
    args = ap.parse_args(argv)
    if "cpu" not in _backend.available("field"):
        print("bench_field: the native module has no fused field (build it: pip install .)", file=sys.stderr)
        return 2
    meta = run_metadata("bench_field")
    torch.set_num_threads(args.threads)
    reps = 5 if args.quick else 20
    cases = {name: bench_case(name, reps, seed=0) for name in CASES}
    summary = {"speedup_tracking": cases["tracking"]["speedup"], "speedup_mapping": cases["mapping"]["speedup"],
               "isa": _backend.native_module().field_isa(), "threads": args.threads,
               "max_rel_err": max(c["max_rel_err"] for c in cases.values())}
    out = write_result(args.json, meta, {"summary": summary, "cases": cases})
    print(json.dumps(out["summary"], indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
