"""Hash-grid encoding speed: native CPU (and CUDA) kernels vs the pure-torch twin, interleaved in one run.

Cases (16 levels x 2 features, base resolution 16, finest 2048: InstantNGP's / Co-SLAM's grid):

* ``large``: 2^18 uniform points, tables 2^16 and 2^19; forward, backward, forward+backward (inputs and
  table require grad, the functional ``hash_encode`` on both sides).
* ``tracking``: 1024 rays x 43 samples (32 uniform + 11 around the depth, from ``rays_and_samples``),
  table frozen: forward + dL/dx (native: ``HashGrid(x, table_grad=False)``; twin: the torch twin with the
  table detached).
* ``mapping``: 2048 rays x 43 samples clustered near a surface, forward + backward + table update. Native:
  ``HashGrid`` (in-place ``.grad``, touched rows) + the table optimiser the package defaults to; twin:
  the torch twin + ``torch.optim.Adam(fused=True)`` + ``zero_grad`` -- what plain torch would run.
  Also ``mapping_native_fused_adam``: the native encoding with ``Adam(fused=True)``, to pick the default.
* ``adam``: the optimiser step alone on a mapping batch's gradient, touched-row ``TableAdam`` vs
  ``torch.optim.Adam(fused=True)`` (+ its ``zero_grad``), with the touched fraction of the table.

Every case alternates its implementations inside each repeat (benchmarks/_timing.py), so the ratios come
from one run under the same load; times are best-of-N wall ms (medians in ``median_ms``).

    python benchmarks/bench_hashgrid.py [--quick] [--json PATH (benchmarks/results/bench_hashgrid.json)]

JSON ``summary``: ``cpu_speedup_fwd_bwd`` (2^18 points, table 2^16), ``cpu_speedup_fwd_bwd_2e19`` (table
2^19), ``tracking_ms`` / ``mapping_ms`` ``{"cpu", "torch"}`` with ``tracking_speedup`` / ``mapping_speedup``,
``adam_ms`` ``{"table_adam", "fused_adam"}``, ``touched_fraction``, ``max_rel_err`` (native vs twin over
forward, d/dparams and d/dx).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import result_path, run_metadata, time_interleaved, write_result  # noqa: E402

from slc2 import _backend  # noqa: E402
from slc2.ops import raysample as rs  # noqa: E402
from slc2.ops.hashgrid import HashGrid, HashGridConfig, hash_encode  # noqa: E402
from slc2.ops.table_adam import TableAdam  # noqa: E402

POINTS = 2**18
SAMPLING = rs.DepthSampling(n_uniform=32, n_surface=11, near=0.0, far=5.0, surface_range=0.1, perturb=True)
INTR = (585.0, 585.0, 320.0, 240.0)
# Scene box the points are normalised by: the camera frustum out to far = 5 m.
BOX_LO = torch.tensor([-2.9, -2.2, 0.0])
BOX_HI = torch.tensor([2.9, 2.2, 5.2])


def grid_config(log2_table: int) -> HashGridConfig:
    return HashGridConfig(n_levels=16, features_per_level=2, log2_hashmap_size=log2_table, base_resolution=16,
                          finest_resolution=2048)


def surface_points(n_rays: int, seed: int) -> torch.Tensor:
    """``[n_rays * 43, 3]`` normalised sample points of rays from a camera facing a bumpy wall ~2-3 m away:
    32 stratified along each ray, 11 within 10 cm of the surface (what mapping and tracking encode)."""
    gen = torch.Generator().manual_seed(seed)
    pix = torch.rand(n_rays, 2, generator=gen) * torch.tensor([640.0, 480.0])
    u, v = pix[:, 0] / 640.0, pix[:, 1] / 480.0
    depth = 2.0 + 0.8 * u + 0.2 * torch.sin(12.0 * v) * torch.cos(9.0 * u)
    depth[torch.rand(n_rays, generator=gen) < 0.05] = 0.0  # holes
    rays = rs.rays_and_samples(pix, INTR, torch.eye(4), depth, SAMPLING, seed=seed)
    return ((rays.points.reshape(-1, 3) - BOX_LO) / (BOX_HI - BOX_LO)).clamp(0.0, 1.0).contiguous()


def rel_err(a: torch.Tensor, ref: torch.Tensor) -> float:
    a, ref = a.double().cpu(), ref.double().cpu()
    return float((a - ref).abs().max() / ref.abs().max().clamp_min(1e-30))


def fwd_bwd(backend: str, cfg, x0, p0, dy):
    """Forward then backward of the functional op; returns (y, d/dparams, d/dx)."""
    x = x0.detach().requires_grad_(True)
    p = p0.detach().requires_grad_(True)
    y = hash_encode(x, p, cfg, backend=backend)
    y.backward(dy)
    return y.detach(), p.grad, x.grad


def large_cases(impls, reps, gen) -> tuple[list, dict]:
    cases, errs = [], {}
    x = torch.rand(POINTS, 3, generator=gen)
    for log2_table in (16, 19):
        cfg = grid_config(log2_table)
        p = torch.rand(HashGrid(cfg).params.shape, generator=gen) * 2e-4 - 1e-4
        dy = torch.randn(POINTS, cfg.n_output_dims, generator=gen)
        ref = fwd_bwd("torch", cfg, x, p, dy)
        if "cpu" in impls:
            errs[f"large_2^{log2_table}"] = max(rel_err(a, b) for a, b in zip(fwd_bwd("cpu", cfg, x, p, dy), ref))
        fns = {be: (lambda be=be: fwd_bwd(be, cfg, x, p, dy)) for be in impls}
        fwd = {be: (lambda be=be: hash_encode(x, p, cfg, backend=be)) for be in impls}
        print(f"  large table 2^{log2_table} ...", file=sys.stderr, flush=True)
        t = time_interleaved(fns, "cpu", {be: reps["twin" if be == "torch" else "native"] for be in impls})
        tf = time_interleaved(fwd, "cpu", {be: reps["twin" if be == "torch" else "native"] for be in impls})
        for be in impls:
            cases.append(dict(case="large", impl=be, points=POINTS, log2_table=log2_table, fwd_ms=tf[be]["min"],
                              fwd_bwd_ms=t[be]["min"], median_ms=t[be]["median"], n=t[be]["n"]))
    return cases, errs


def cuda_cases(reps: int, gen) -> tuple[list, dict]:
    """``large`` on the GPU: the CUDA kernel against the twin on CUDA tensors (fwd+bwd, synchronised)."""
    cases, errs = [], {}
    x = torch.rand(POINTS, 3, generator=gen).cuda()
    for log2_table in (16, 19):
        cfg = grid_config(log2_table)
        p = (torch.rand(HashGrid(cfg).params.shape, generator=gen) * 2e-4 - 1e-4).cuda()
        dy = torch.randn(POINTS, cfg.n_output_dims, generator=gen).cuda()
        errs[f"cuda_large_2^{log2_table}"] = max(
            rel_err(a, b) for a, b in zip(fwd_bwd("cuda", cfg, x, p, dy), fwd_bwd("torch", cfg, x, p, dy))
        )
        t = time_interleaved({be: (lambda be=be: fwd_bwd(be, cfg, x, p, dy)) for be in ("torch", "cuda")}, "cuda",
                             reps, warmup=3)
        for be, name in (("torch", "torch_cuda"), ("cuda", "cuda")):
            cases.append(dict(case="large", impl=name, points=POINTS, log2_table=log2_table, fwd_ms=None,
                              fwd_bwd_ms=t[be]["min"], median_ms=t[be]["median"], n=t[be]["n"]))
    return cases, errs


def tracking_case(impls, reps, log2_table: int = 16) -> tuple[dict, float]:
    cfg = grid_config(log2_table)
    torch.manual_seed(1)
    grid = HashGrid(cfg)
    x0 = surface_points(1024, seed=3)
    dy = torch.randn(x0.shape[0], cfg.n_output_dims, generator=torch.Generator().manual_seed(4))

    def native():
        x = x0.detach().requires_grad_(True)
        grid(x, table_grad=False).backward(dy)
        return x.grad

    def twin():
        x = x0.detach().requires_grad_(True)
        hash_encode(x, grid.params.detach(), cfg, backend="torch").backward(dy)
        return x.grad

    fns = {"torch": twin}
    if "cpu" in impls:
        fns["cpu"] = native
    err = rel_err(native(), twin()) if "cpu" in impls else 0.0
    print("  tracking ...", file=sys.stderr, flush=True)
    t = time_interleaved(fns, "cpu", {k: reps["small_twin" if k == "torch" else "small"] for k in fns}, warmup=2)
    return {k: dict(ms=v["min"], median_ms=v["median"], n=v["n"]) for k, v in t.items()}, err


def mapping_case(impls, reps, log2_table: int, lr: float = 1e-2) -> dict:
    cfg = grid_config(log2_table)
    x0 = surface_points(2048, seed=5)
    dy = torch.randn(x0.shape[0], cfg.n_output_dims, generator=torch.Generator().manual_seed(6))
    torch.manual_seed(2)
    g_native, g_fused, g_twin = HashGrid(cfg), HashGrid(cfg), HashGrid(cfg, backend="torch")
    table_adam = TableAdam(g_native, lr=lr)
    fused_native = torch.optim.Adam(g_fused.parameters(), lr=lr, fused=True)
    fused_twin = torch.optim.Adam(g_twin.parameters(), lr=lr, fused=True)

    def native():
        g_native(x0).backward(dy)
        table_adam.step()

    def native_fused():
        g_fused(x0).backward(dy)
        fused_native.step()
        fused_native.zero_grad(set_to_none=False)
        g_fused.touched.zero_()

    def twin():
        g_twin(x0).backward(dy)
        fused_twin.step()
        fused_twin.zero_grad(set_to_none=False)

    fns = {"torch": twin}
    if "cpu" in impls:
        fns["cpu"] = native
        fns["cpu_fused_adam"] = native_fused
    print(f"  mapping table 2^{log2_table} ...", file=sys.stderr, flush=True)
    t = time_interleaved(fns, "cpu", {k: reps["small_twin" if k == "torch" else "small"] for k in fns}, warmup=2)
    out = {k: dict(ms=v["min"], median_ms=v["median"], n=v["n"]) for k, v in t.items()}
    if "cpu" in impls:
        out["touched_fraction"] = table_adam.last_rows / g_native.params.shape[0]
    return out


def adam_case(log2_table: int, reps: int) -> dict:
    """The optimiser step alone on one mapping batch's gradient (re-created before every step)."""
    cfg = grid_config(log2_table)
    x0 = surface_points(2048, seed=5)
    dy = torch.randn(x0.shape[0], cfg.n_output_dims, generator=torch.Generator().manual_seed(6))
    torch.manual_seed(2)
    g_sparse, g_dense = HashGrid(cfg), HashGrid(cfg)
    g_sparse(x0).backward(dy)
    g_dense(x0).backward(dy)
    grad, touched = g_sparse.params.grad.clone(), g_sparse.touched.clone()
    opt_s = TableAdam(g_sparse, lr=1e-2)
    opt_d = torch.optim.Adam(g_dense.parameters(), lr=1e-2, fused=True)

    def sparse():
        g_sparse.params.grad.copy_(grad)  # the copies are outside the step's cost in both; see prepare below
        g_sparse.touched.copy_(touched)
        c0, t0 = time.process_time(), time.perf_counter()
        opt_s.step()
        return time.perf_counter() - t0, time.process_time() - c0

    def dense():
        g_dense.params.grad.copy_(grad)
        c0, t0 = time.process_time(), time.perf_counter()
        opt_d.step()
        opt_d.zero_grad(set_to_none=False)
        return time.perf_counter() - t0, time.process_time() - c0

    times = {"table_adam": [], "fused_adam": []}
    cpu = {"table_adam": [], "fused_adam": []}
    for i in range(reps + 1):
        for name, fn in (("table_adam", sparse), ("fused_adam", dense))[:: 1 if i % 2 == 0 else -1]:
            dt, dc = fn()
            if i > 0:
                times[name].append(dt * 1e3)
                cpu[name].append(dc * 1e3)
    # Wall time (min) and process CPU time of all threads (min: the work, less sensitive to other load).
    return {k: round(min(v), 3) for k, v in times.items()} | {f"{k}_cpu": round(min(v), 3) for k, v in cpu.items()} | {
        "touched_fraction": round(float(touched.float().mean()), 4),
        "rows": int(touched.numel()),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions (a few minutes on 2 busy cores)")
    ap.add_argument("--json", metavar="PATH", default=result_path("bench_hashgrid"),
                    help="write the results here, atomically (benchmarks/results/bench_hashgrid.json)")
    ap.add_argument("--device", choices=("cpu", "cuda", "all"), default="all",
                    help="cpu: the CPU cases only; cuda: the GPU large case only (benchmarks/gpu.sh); all: both")
    args = ap.parse_args(argv)
    meta = run_metadata("hashgrid")

    impls = [b for b in _backend.available("hashgrid") if b in ("torch", "cpu")]
    if "cpu" not in impls:
        print(f"bench_hashgrid: native kernels unavailable ({_backend.native().error}); timing the twin only",
              file=sys.stderr)
    reps = (dict(twin=2, native=4, small_twin=5, small=15, adam=10) if args.quick
            else dict(twin=3, native=9, small_twin=11, small=41, adam=30))
    gen = torch.Generator().manual_seed(0)
    cases, errs, tracking, mapping, adam = [], {}, {}, {}, {}
    summary: dict = {}
    if args.device in ("cuda", "all") and "cuda" in _backend.available("hashgrid"):
        cases, errs = cuda_cases(reps["native"] * 5, gen)
        ms = {(c["impl"], c["log2_table"]): c["fwd_bwd_ms"] for c in cases}
        summary["cuda_speedup_fwd_bwd"] = round(ms[("torch_cuda", 16)] / ms[("cuda", 16)], 2)
        summary["cuda_speedup_fwd_bwd_2e19"] = round(ms[("torch_cuda", 19)] / ms[("cuda", 19)], 2)
        summary["gpu"] = torch.cuda.get_device_name()
    if args.device in ("cpu", "all"):
        more, errs_cpu = large_cases(impls, reps, gen)
        cases += more
        errs.update(errs_cpu)
        tracking, errs["tracking_dx"] = tracking_case(impls, reps)
        mapping = {t: mapping_case(impls, reps, t) for t in (16, 19)}
        adam = {t: adam_case(t, reps["adam"]) for t in (16, 19)} if "cpu" in impls else {}

    def large_ms(impl, log2):
        return next(c["fwd_bwd_ms"] for c in cases if c["impl"] == impl and c["log2_table"] == log2)

    summary.update({"max_rel_err": max(errs.values()) if errs else None, "rel_err": errs})
    if "cpu" in impls and tracking:
        summary["cpu_speedup_fwd_bwd"] = round(large_ms("torch", 16) / large_ms("cpu", 16), 2)
        summary["cpu_speedup_fwd_bwd_2e19"] = round(large_ms("torch", 19) / large_ms("cpu", 19), 2)
        summary["tracking_ms"] = {k: round(tracking[k]["ms"], 3) for k in ("cpu", "torch")}
        summary["tracking_speedup"] = round(tracking["torch"]["ms"] / tracking["cpu"]["ms"], 2)
        m = mapping[16]
        summary["mapping_ms"] = {k: round(m[k]["ms"], 3) for k in ("cpu", "torch")}
        summary["mapping_speedup"] = round(m["torch"]["ms"] / m["cpu"]["ms"], 2)
        summary["mapping_native_fused_adam_ms"] = round(m["cpu_fused_adam"]["ms"], 3)
        summary["mapping_2e19_ms"] = {k: round(mapping[19][k]["ms"], 3) for k in ("cpu", "torch", "cpu_fused_adam")}
        summary["mapping_2e19_speedup"] = round(mapping[19]["torch"]["ms"] / mapping[19]["cpu"]["ms"], 2)
        summary["touched_fraction"] = {f"2^{t}": round(mapping[t]["touched_fraction"], 4) for t in (16, 19)}
        summary["adam_ms"] = {f"2^{t}": {k: adam[t][k] for k in ("table_adam", "fused_adam")} for t in (16, 19)}
        summary["adam_cpu_ms"] = {f"2^{t}": {k: adam[t][f"{k}_cpu"] for k in ("table_adam", "fused_adam")}
                                  for t in (16, 19)}
    config = dict(n_levels=16, features_per_level=2, base_resolution=16, finest_resolution=2048,
                  torch_threads=torch.get_num_threads(), kernel_threads=_backend.num_threads())
    report = {"quick": args.quick, "config": config, "cases": cases, "tracking": tracking,
              "mapping": {f"2^{t}": v for t, v in mapping.items()}, "adam": {f"2^{t}": v for t, v in adam.items()},
              "summary": summary}
    for c in cases:
        print(f"{c['impl']:10s} large 2^{c['log2_table']}: fwd+bwd {c['fwd_bwd_ms']:9.2f} ms")
    print(json.dumps(summary, indent=2))
    out = write_result(args.json, meta, report)
    print(f"load average: start {out['load_before']}, end {out['load_after']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
