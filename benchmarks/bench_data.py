"""Dataset layer timings: the default synthetic world (``slc2 synth`` defaults) and frame loading throughput
of the 7-Scenes reader (full size and ``scale=0.5``).

Usage::

    PYTHONPATH=python python benchmarks/bench_data.py [--dataset PATH] [--json PATH (benchmarks/results/bench_data.json)]
        [--frames N]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import result_path, run_metadata, write_result  # noqa: E402

from slc2.data import open_dataset  # noqa: E402
from slc2.data.synth import SynthConfig, synthesize  # noqa: E402


def bench_synth(frames: int) -> dict:
    cfg = SynthConfig(frames=frames)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        c0 = time.process_time()
        synthesize(Path(tmp) / "seq", cfg)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        size = sum(p.stat().st_size for p in (Path(tmp) / "seq").rglob("*") if p.is_file())
    return {"rooms": cfg.rooms, "frames": frames, "size": f"{cfg.width}x{cfg.height}", "wall_s": round(wall, 2),
            "process_cpu_s": round(cpu, 2), "output_mb": round(size / 2**20, 1)}


def bench_read(path: Path, n: int) -> dict:
    out = {}
    for scale in (1.0, 0.5):
        t0 = time.perf_counter()
        ds = open_dataset(path, scale=scale)
        t_open = time.perf_counter() - t0
        t0 = time.perf_counter()
        for i in range(n):
            ds[i]
        dt = time.perf_counter() - t0
        out[f"scale_{scale}"] = {"open_s": round(t_open, 3), "frames": n, "frames_per_s": round(n / dt, 1)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", default=str(Path(__file__).resolve().parents[2] / "shared/data/7scenes-redkitchen"))
    ap.add_argument("--json", default=result_path("bench_data"), help="write the results here (benchmarks/results/bench_data.json)")
    ap.add_argument("--frames", type=int, default=300, help="synthetic frames (default: the CLI default)")
    args = ap.parse_args()
    meta = run_metadata("data")
    res = {"synth_default": bench_synth(args.frames)}
    if Path(args.dataset).is_dir():
        res["read_7scenes"] = bench_read(Path(args.dataset), 100)
    print(json.dumps(write_result(args.json, meta, res), indent=2))


if __name__ == "__main__":
    main()
