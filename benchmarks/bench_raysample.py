"""Benchmark of the fused ray generation + depth-guided sampling step (slc2.ops.raysample.rays_and_samples).

Every native backend is timed against the pure-torch twin in the same run, on the same inputs, and its
outputs are compared with the twin's (max |difference|; 0 means bit-identical).

Cases: 4096 and 65536 rays, 32 uniform + 11 surface samples, one shared pose (tracking) and one pose per
ray (mapping), depth with ~20% holes. Operations:

* ``fwd``: forward with ``perturb=True`` (the training setting), the native kernels given an explicit
  ``seed`` (as the SLAM calls them, no host sync) and hashing the jitter inline. For the *timing* the twin
  draws its jitter with ``torch.rand`` as a user of plain torch would
  (``_torch_ref.raysample_rays_and_samples(..., jitter=torch.rand(N, S))``); the *error* column compares
  with the hash-matching twin (same seed, so 0 means bit-identical).
* ``fwd_unperturbed``: forward without jitter.
* ``fwd_bwd``: forward + backward of a dense gradient on the points to the pose.

Times are best-of-N wall milliseconds with the backends run in alternation (``ms``; medians in
``ms_median``; best-of-N process CPU time, all threads, in ``process_cpu_ms``), so that load from other
processes on a shared machine affects them alike.
``summary.cpu_speedup`` is torch ms / native-CPU ms for ``fwd_unperturbed`` at 65536 rays with one pose:
the kernel against its twin on identical inputs. ``summary.cpu_speedup_perturbed`` is the same for ``fwd``
(outputs bit-identical too, the jitter coming from the same seed); ``summary.cpu_speedup_by_op`` lists every
operation (``cuda_*`` likewise where a GPU is used).

Usage::

    PYTHONPATH=python python benchmarks/bench_raysample.py [--quick] [--json PATH (benchmarks/results/bench_raysample.json)]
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

from slc2 import _backend
from slc2.geometry.se3 import quat_to_rotmat
from slc2.ops import _torch_ref
from slc2.ops import raysample as rs

N_UNIFORM, N_SURFACE = 32, 11
NEAR, FAR, RANGE = 0.0, 5.0, 0.1
INTR = (585.0, 585.0, 320.0, 240.0)


def make_inputs(n: int, per_ray: bool, device: str, seed: int = 0):
    rng = np.random.default_rng(seed)
    n_poses = n if per_ray else 1
    poses = np.tile(np.eye(4), (n_poses, 1, 1))
    poses[:, :3, :3] = quat_to_rotmat(rng.normal(size=(n_poses, 4)))
    poses[:, :3, 3] = rng.uniform(-2, 2, size=(n_poses, 3))
    c2w = torch.tensor(poses if per_ray else poses[0], dtype=torch.float32, device=device)
    pix = torch.tensor(rng.integers(0, [640, 480], size=(n, 2)), dtype=torch.float32, device=device)
    depth = rng.uniform(0.3, 4.5, size=n)
    depth[rng.random(n) < 0.1] = 0.0
    depth[rng.random(n) < 0.1] = np.nan
    return pix, c2w, torch.tensor(depth, dtype=torch.float32, device=device)


SEED = 20261215


def run_op(op: str, backend: str, pix, c2w, depth, gen, grad_points=None, rand_twin: bool = False):
    """One call of ``op``; ``rand_twin``: the twin draws its jitter with torch.rand (timing) instead of the
    seed hash (parity)."""
    perturb = op != "fwd_unperturbed"
    sampling = rs.DepthSampling(N_UNIFORM, N_SURFACE, NEAR, FAR, RANGE, perturb=perturb)
    pose = c2w.detach().requires_grad_(True) if op == "fwd_bwd" else c2w
    if backend == "torch" and perturb and rand_twin:
        jitter = torch.rand((pix.shape[0], N_UNIFORM + N_SURFACE), generator=gen, device=pix.device)
        blocks = pose[None, :3] if pose.ndim == 2 else pose[:, :3]
        out = rs.RaySamples(*_torch_ref.raysample_rays_and_samples(pix, INTR, blocks, depth, None, sampling, jitter))
    else:
        out = rs.rays_and_samples(pix, INTR, pose, depth, sampling, seed=SEED if perturb else None, backend=backend)
    if op == "fwd_bwd":
        # A dense upstream gradient, as a rendering loss gives (not the stride-0 one of .sum()).
        out.points.backward(grad_points)
        return out, pose.grad
    return out, None


def max_err(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.detach(), b.detach()
    d = (a.double() - b.double()).abs()
    both_nan = torch.isnan(a) & torch.isnan(b)
    d = torch.where(both_nan, torch.zeros_like(d), d)
    return float(d.max()) if d.numel() else 0.0


def bench(quick: bool) -> dict:
    impls = _backend.available("raysample")
    native = [b for b in impls if b != "torch"]
    sizes = (4096, 65536)
    ops = ("fwd", "fwd_unperturbed", "fwd_bwd")
    cases = []
    for device in ["cpu"] + (["cuda"] if "cuda" in native else []):
        backends = ["torch"] + [b for b in native if (b == "cuda") == (device == "cuda")]
        for n in sizes:
            repeats = (3 if n > 10000 else 10) if quick else (12 if n > 10000 else 40)
            if device == "cuda":
                repeats *= 5
            for per_ray in (False, True):
                pix, c2w, depth = make_inputs(n, per_ray, device)
                gp = torch.randn((n, N_UNIFORM + N_SURFACE, 3), generator=torch.Generator().manual_seed(1)).to(device)
                for op in ops:
                    row = {"device": device, "n_rays": n, "n_samples": N_UNIFORM + N_SURFACE, "per_ray_pose": per_ray,
                           "op": op, "ms": {}, "max_abs_err": {}}
                    ref = None
                    for be in backends:
                        gen = torch.Generator(device=device)
                        gen.manual_seed(0)
                        out, grad = run_op(op, be, pix, c2w, depth, gen, gp)
                        if be == "torch":
                            ref = (out, grad)
                        else:
                            errs = [max_err(a, b) for a, b in zip(out, ref[0])]
                            if grad is not None:
                                # Reductions in a different order: relative to the gradient's scale.
                                errs.append(max_err(grad, ref[1]) / max(float(ref[1].abs().max()), 1e-30))
                            row["max_abs_err"][be] = max(errs)
                    gen = torch.Generator(device=device)
                    timed = time_interleaved(
                        {be: (lambda be=be: run_op(op, be, pix, c2w, depth, gen, gp, rand_twin=True)) for be in backends},
                        device, repeats,
                    )
                    row["ms"] = {be: v["min"] for be, v in timed.items()}
                    row["ms_median"] = {be: v["median"] for be, v in timed.items()}
                    row["process_cpu_ms"] = {be: v["cpu"] for be, v in timed.items()}
                    for be in backends[1:]:
                        row.setdefault("speedup", {})[be] = row["ms"]["torch"] / row["ms"][be]
                    cases.append(row)
                    print(
                        f"{device:4s} n={n:6d} per_ray={int(per_ray)} {op:16s} "
                        + "  ".join(f"{b}={row['ms'][b]:8.2f}ms" for b in backends)
                        + "".join(f"  x{row['speedup'][b]:.1f} err={row['max_abs_err'][b]:.1e}" for b in backends[1:])
                        + "  cpu_time " + " ".join(f"{b}={row['process_cpu_ms'][b]:.1f}" for b in backends),
                        file=sys.stderr,
                    )

    def pick(dev_backend: str, op: str, n: int = 65536) -> dict | None:
        for c in cases:
            if c["n_rays"] == n and not c["per_ray_pose"] and c["op"] == op and dev_backend in c.get("speedup", {}):
                return c
        return None

    summary: dict = {"max_abs_err": max([max(c["max_abs_err"].values()) for c in cases if c["max_abs_err"]], default=None)}
    for be, key in (("cpu", "cpu_speedup"), ("cuda", "cuda_speedup")):
        c = pick(be, "fwd_unperturbed")
        if c is not None:
            summary[key] = c["speedup"][be]
            summary[f"{key}_perturbed"] = pick(be, "fwd")["speedup"][be]
            summary[f"{key}_by_op"] = {op: pick(be, op)["speedup"][be] for op in ops}
            summary[f"{be}_ms_65536"] = c["ms"][be]
            summary[f"torch_ms_65536_{be}"] = c["ms"]["torch"]
    return {
        "runtime": {
            "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(),
            "cuda_device": torch.cuda.get_device_name(0) if "cuda" in native else None,
            "native": _backend.native().features,
        },
        "quick": quick,
        "backends": impls,
        "cases": cases,
        "summary": summary,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats (a smoke run, e.g. from benchmarks/gpu.sh)")
    ap.add_argument("--json", type=Path, default=result_path("bench_raysample"),
                    help="write the results here, atomically (benchmarks/results/bench_raysample.json)")
    args = ap.parse_args(argv)
    meta = run_metadata("raysample")
    result = write_result(args.json, meta, bench(args.quick))
    print(json.dumps(result["summary"], indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
