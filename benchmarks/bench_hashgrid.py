"""Hash-grid encoding speed: native CPU (and CUDA) kernels vs the pure-torch twin, in one process.

Times forward, backward and forward+backward of ``hash_encode`` on 2^18 points, 16 levels x 2 features,
base resolution 16, finest resolution 2048 (InstantNGP's NeRF grid), hash tables of 2^16 and 2^19 rows;
the median of repeated runs after a warm-up. Each timed iteration runs the forward (inputs requiring grad,
as in training) then the backward; ``fwd_bwd_ms`` is the median of the whole iteration.

    python benchmarks/bench_hashgrid.py [--quick] [--json PATH]

``--quick`` uses fewer repetitions (under a minute on 2 cores). JSON::

    {"name": "hashgrid", "config": {...},
     "cases": [{"impl", "points", "log2_table", "fwd_ms", "bwd_ms", "fwd_bwd_ms"}, ...],
     "summary": {"cpu_speedup_fwd_bwd": torch ms / native ms at 2^18 points, table 2^16,
                 "max_rel_err": largest max|native - twin| / max|twin| over forward, d/dparams, d/dx, ...}}
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import torch

from slc2 import _backend
from slc2.ops.hashgrid import HashGridConfig, hash_encode, level_layout

POINTS = 2**18
TABLES = (16, 19)


def _sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def time_impl(backend: str, device: str, cfg: HashGridConfig, x0, p0, dy, reps: int, warmup: int):
    """Median forward / backward / whole-iteration milliseconds, and the last outputs."""
    fwd, bwd, tot = [], [], []
    out = None
    for i in range(warmup + reps):
        x = x0.detach().requires_grad_(True)
        p = p0.detach().requires_grad_(True)
        _sync(device)
        t0 = time.perf_counter()
        y = hash_encode(x, p, cfg, backend=backend, check_finite=False)
        _sync(device)
        t1 = time.perf_counter()
        y.backward(dy)
        _sync(device)
        t2 = time.perf_counter()
        if i >= warmup:
            fwd.append(t1 - t0)
            bwd.append(t2 - t1)
            tot.append(t2 - t0)
        out = (y.detach(), p.grad, x.grad)
        del y
    ms = lambda v: round(statistics.median(v) * 1e3, 3)  # noqa: E731
    return ms(fwd), ms(bwd), ms(tot), out


def rel_err(a: torch.Tensor, ref: torch.Tensor) -> float:
    a, ref = a.double().cpu(), ref.double().cpu()
    return float((a - ref).abs().max() / ref.abs().max().clamp_min(1e-30))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions (under a minute on 2 cores)")
    ap.add_argument("--json", metavar="PATH", help="write the results as JSON to PATH")
    args = ap.parse_args(argv)

    impls = _backend.available("hashgrid")
    if "cpu" not in impls:
        print(f"bench_hashgrid: native kernels unavailable ({_backend.native().error}); timing the twin only",
              file=sys.stderr)
    cuda = "cuda" in impls
    torch_reps, native_reps, gpu_reps = (2, 3, 10) if args.quick else (5, 11, 50)
    gen = torch.Generator().manual_seed(0)
    x_cpu = torch.rand(POINTS, 3, generator=gen)
    cases, errs, results = [], {}, {}
    cfg_info = None
    for log2_table in TABLES:
        cfg = HashGridConfig(n_levels=16, features_per_level=2, log2_hashmap_size=log2_table,
                             base_resolution=16, finest_resolution=2048)
        cfg_info = dict(n_levels=16, features_per_level=2, base_resolution=16, finest_resolution=2048,
                        per_level_scale=cfg.level_scale_factor, torch_threads=torch.get_num_threads(),
                        omp_threads=(_backend.native().features or {}).get("omp_max_threads"))
        n_rows = level_layout(cfg).n_entries
        p_cpu = torch.rand(n_rows, 2, generator=gen) * 2e-4 - 1e-4
        dy_cpu = torch.randn(POINTS, cfg.n_output_dims, generator=gen)
        runs = [("torch", "cpu", torch_reps, 1)]
        if "cpu" in impls:
            runs.append(("cpu", "cpu", native_reps, 2))
        if cuda:
            runs += [("torch_cuda", "cuda", gpu_reps, 3), ("cuda", "cuda", gpu_reps, 3)]
        outs = {}
        for impl, device, reps, warmup in runs:
            backend = "torch" if impl.startswith("torch") else impl
            dev = lambda t: t.to(device)  # noqa: E731
            print(f"  {impl:<10} table 2^{log2_table} ...", file=sys.stderr, flush=True)
            f, b, t, out = time_impl(backend, device, cfg, dev(x_cpu), dev(p_cpu), dev(dy_cpu), reps, warmup)
            outs[impl] = out
            results[(impl, log2_table)] = t
            cases.append(dict(impl=impl, points=POINTS, log2_table=log2_table, fwd_ms=f, bwd_ms=b, fwd_bwd_ms=t))
            print(f"{impl:<10} 2^18 pts table 2^{log2_table}: fwd {f:9.2f} ms  bwd {b:9.2f} ms  "
                  f"fwd+bwd {t:9.2f} ms  ({POINTS * 16 / t / 1e3:7.1f} M point-levels/s)", flush=True)
        for impl, ref in (("cpu", "torch"), ("cuda", "torch_cuda"), ("cuda", "cpu")):
            if impl in outs and ref in outs:
                errs[f"{impl}_vs_{ref}_2^{log2_table}"] = max(rel_err(a, r) for a, r in zip(outs[impl], outs[ref]))
        del outs

    summary = {"max_rel_err": max(errs.values()) if errs else None, "rel_err": errs}
    if ("cpu", 16) in results:
        summary["cpu_speedup_fwd_bwd"] = round(results[("torch", 16)] / results[("cpu", 16)], 2)
        summary["cpu_mpl_per_s_fwd_bwd"] = round(POINTS * 16 / results[("cpu", 16)] / 1e3, 2)
    else:
        summary["cpu_speedup_fwd_bwd"] = None
    if cuda:
        summary["cuda_speedup_fwd_bwd"] = round(results[("torch_cuda", 16)] / results[("cuda", 16)], 2)
        summary["cuda_mpl_per_s_fwd_bwd"] = round(POINTS * 16 / results[("cuda", 16)] / 1e3, 2)
        summary["gpu"] = torch.cuda.get_device_name()
    # Wall times on a shared machine depend on what else runs: keep the load next to the numbers.
    cfg_info["load_avg_1min_at_end"] = round(os.getloadavg()[0], 2)
    report = {"name": "hashgrid", "quick": args.quick, "config": cfg_info, "cases": cases, "summary": summary}
    print(json.dumps(summary, indent=2))
    print(f"load average (1 min) at the end: {cfg_info['load_avg_1min_at_end']}")
    if args.json:
        tmp = args.json + ".tmp"
        with open(tmp, "w") as fh:
            json.dump(report, fh, indent=2)
        os.replace(tmp, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
