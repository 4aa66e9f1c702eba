"""``slc2 run --profile`` keeps stderr for the run: torch.profiler's kineto backend printed
``USDT: ... profiler_start`` / ``profiler_stop`` around every sampled block (about 20 lines a run)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_SCRIPT = r"""
import os, sys, torch
from slc2.slam.profile import OpProfiler
if sys.argv[1] == "host-first":  # a host program that ran a profiler itself: kineto's level is read already
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]):
        torch.ones(3) + 1
print("before", file=sys.stderr, flush=True)
prof, phases = OpProfiler(block=2, period=50), {"track": 0.0}
for i in range(4):
    with prof.frame(i, phases):
        x = torch.randn(64, 64, requires_grad=True)
        (x @ x).sum().backward()
        os.write(2, f"inside {i}\n".encode())  # the frame's own output (C level) still shows
        print(f"python {i}", file=sys.stderr, flush=True)
assert prof.frames == 2, prof.frames
assert prof.report({"track": 1.0}, 4, 2.0)["ops"]
print("after", file=sys.stderr, flush=True)
"""


def _run(mode: str, **env_over) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "KINETO_LOG_LEVEL"}
    env.update(PYTHONPATH=os.pathsep.join([str(ROOT / "python"), env.get("PYTHONPATH", "")]), OMP_NUM_THREADS="1",
               **env_over)
    return subprocess.run([sys.executable, "-c", _SCRIPT, mode], capture_output=True, text=True, env=env,
                          timeout=120)


def test_profiled_frames_print_nothing_of_their_own():
    r = _run("plain")
    assert r.returncode == 0, r.stderr
    want = ["before"] + [ln for i in range(4) for ln in (f"inside {i}", f"python {i}")] + ["after"]
    assert r.stderr.splitlines() == want, r.stderr


def test_quiet_even_when_kineto_was_started_before_or_told_to_talk():
    # kineto reads KINETO_LOG_LEVEL once: after a host program's own profiler (which prints its two lines),
    # or with the user's own level, the start and stop of the sampled blocks stay quiet all the same
    for mode, env in (("host-first", {}), ("plain", {"KINETO_LOG_LEVEL": "0"})):
        r = _run(mode, **env)
        assert r.returncode == 0, r.stderr
        lines = r.stderr.splitlines()
        assert lines[lines.index("before"):][-1] == "after" and len(lines[lines.index("before"):]) == 10, r.stderr
        assert not any("profiler_st" in ln for ln in lines[lines.index("before"):]), r.stderr
