"""What seeing a run costs: the rerun stream's share of a run, the keyframe views, and building the report.

One synthetic sequence, two ``slc2 run --preset cpu`` processes with the same seed (the CPU run is
deterministic, so both do the same work): ``--no-report`` alone, then with ``--record FILE.rrd``. Records
the stream's own measured seconds and share (``run.json`` ``viewer``), both runs' wall seconds of the frame loop
(their difference is the stream's cost plus machine noise), then times ``slc2 report`` on the recorded run
(its ``views.npz`` comes from a third run without ``--no-report``: its ``views`` phase).

Usage::

    PYTHONPATH=python python benchmarks/bench_seeing.py [--frames 60] [--size 160x120] [--json PATH]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _load() -> str:
    return " ".join(f"{v:.2f}" for v in os.getloadavg())


def _slc2(*args: str) -> float:
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "slc2", *args], capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"bench_seeing: slc2 {' '.join(args)} failed:\n{r.stderr[-2000:]}")
    return time.perf_counter() - t


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--size", default="160x120")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    res = {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
           "machine": platform.platform(), "cpus": os.cpu_count(), "frames": args.frames, "size": args.size,
           "load_before": _load()}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        _slc2("synth", "--out", str(tmp / "seq"), "--frames", str(args.frames), "--size", args.size, "--quiet")
        base = ["run", str(tmp / "seq"), "--preset", "cpu", "--no-loop", "--quiet"]
        _slc2(*base, "--out", str(tmp / "plain"), "--no-report")
        _slc2(*base, "--out", str(tmp / "rec"), "--no-report", "--record", str(tmp / "run.rrd"))
        _slc2(*base, "--out", str(tmp / "full"))
        plain = json.loads((tmp / "plain" / "run.json").read_text())
        rec = json.loads((tmp / "rec" / "run.json").read_text())
        full = json.loads((tmp / "full" / "run.json").read_text())
        t_report = _slc2("report", str(tmp / "full"), "--out", str(tmp / "r.html"), "--quiet")
        res.update({
            "loop_seconds_plain": plain["seconds"], "loop_seconds_record": rec["seconds"],
            "fps_plain": plain["fps"], "fps_record": rec["fps"],
            "viewer": rec["viewer"], "rrd_mb": (tmp / "run.rrd").stat().st_size / 1e6,
            "views_seconds": full["phases"]["views"]["seconds"],
            "report_seconds_with_process_start": t_report, "report_mb": (tmp / "r.html").stat().st_size / 1e6,
            "mesh_faces": (full.get("mesh") or {}).get("faces"),
            "load_after": _load(),
        })
    print(json.dumps(res, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
