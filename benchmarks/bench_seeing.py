"""What seeing a run costs: the rerun stream's share of a run, the keyframe views, and building the report.

One synthetic sequence, ``--pairs`` pairs of ``slc2 run --preset cpu --no-mesh --no-report`` processes with the
same seed (the CPU run is deterministic, so both do the same work), without and with ``--record FILE.rrd``.
Records the stream's own measured seconds and share (``run.json`` ``viewer``), both runs' wall seconds of the
frame loop and CPU seconds of the process (their differences are the stream's cost plus machine noise), then
a full run (mesh, ``views.npz``: its ``views`` phase) and the time of ``slc2 report`` on it.

Usage::

    PYTHONPATH=python python benchmarks/bench_seeing.py [--frames 60] [--size 160x120] [--pairs 2]
        [--json PATH (benchmarks/results/bench_seeing.json)]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import result_path, run_metadata, write_result  # noqa: E402


def _load() -> str:
    return " ".join(f"{v:.2f}" for v in os.getloadavg())


def _cpu_children() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _slc2(*args: str) -> tuple[float, float]:
    """Wall and CPU seconds (user + system, all threads: rerun encodes on its own threads) of one command."""
    t, c = time.perf_counter(), _cpu_children()
    r = subprocess.run([sys.executable, "-m", "slc2", *args], capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"bench_seeing: slc2 {' '.join(args)} failed:\n{r.stderr[-2000:]}")
    return time.perf_counter() - t, _cpu_children() - c


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--size", default="160x120")
    ap.add_argument("--pairs", type=int, default=2, help="plain/recorded run pairs (2)")
    ap.add_argument("--json", default=result_path("bench_seeing"),
                    help="write the results here (benchmarks/results/bench_seeing.json)")
    args = ap.parse_args()
    meta = run_metadata("seeing")
    res = {"frames": args.frames, "size": args.size}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        _slc2("synth", "--out", str(tmp / "seq"), "--frames", str(args.frames), "--size", args.size, "--quiet")
        base = ["run", str(tmp / "seq"), "--preset", "cpu", "--no-loop", "--quiet"]
        # Alternating pairs without the mesh (outside the frame loop): CPU seconds are less sensitive to other
        # jobs on the machine than wall seconds.
        pairs = []
        for k in range(args.pairs):
            a = _slc2(*base, "--out", str(tmp / f"plain{k}"), "--no-report", "--no-mesh")
            b = _slc2(*base, "--out", str(tmp / f"rec{k}"), "--no-report", "--no-mesh", "--record", str(tmp / f"r{k}.rrd"))
            plain = json.loads((tmp / f"plain{k}" / "run.json").read_text())
            rec = json.loads((tmp / f"rec{k}" / "run.json").read_text())
            pairs.append({"loop_seconds_plain": plain["seconds"], "loop_seconds_record": rec["seconds"],
                          "cpu_seconds_plain": a[1], "cpu_seconds_record": b[1], "viewer": rec["viewer"],
                          "rrd_mb": (tmp / f"r{k}.rrd").stat().st_size / 1e6, "load": _load()})
        _slc2(*base, "--out", str(tmp / "full"))
        full = json.loads((tmp / "full" / "run.json").read_text())
        t_report = _slc2("report", str(tmp / "full"), "--out", str(tmp / "r.html"), "--quiet")[0]
        res.update({
            "pairs": pairs,
            "views_seconds": full["phases"]["views"]["seconds"],
            "report_seconds_with_process_start": t_report, "report_mb": (tmp / "r.html").stat().st_size / 1e6,
            "mesh_faces": (full.get("mesh") or {}).get("faces"),
        })
    print(json.dumps(write_result(args.json, meta, res), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
