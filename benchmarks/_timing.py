"""Shared by the benchmarks: interleaved timing for the kernel benchmarks (every implementation of a case
runs in turn inside each repeat, so load drift from other processes on a shared machine hits all of them
alike and their ratio is taken within one run), and the metadata and JSON writing of every ``bench_*.py``
(:func:`run_metadata`, :func:`write_result`: commit, machine, command, date and load of each result file,
one fixed file per benchmark under ``benchmarks/results/``, its history kept by git)."""

from __future__ import annotations

import datetime
import json
import os
import platform
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
# Environment variables that change what a benchmark measures; recorded in front of its command.
_ENV = ("SLC2_NATIVE_DIR", "SLC2_BACKEND", "SLC2_NUM_THREADS", "OMP_NUM_THREADS", "OMP_WAIT_POLICY",
        "MKL_NUM_THREADS", "PYTHONPATH")


def sync(device: str) -> None:
    if device == "cuda":
        import torch

        torch.cuda.synchronize()


def result_path(name: str) -> Path:
    """The one file of benchmark ``name`` (``benchmarks/results/NAME.json``): the default of every ``--json``."""
    return RESULTS / f"{name}.json"


def load_average() -> list[float] | None:
    """The 1, 5 and 15-minute load averages (None where the OS has none)."""
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return None


def machine() -> dict:
    """``{"cpu", "cores", "avx512", "arch", "platform", "python"}`` of this machine (``cpu``: the model name
    of /proc/cpuinfo, else ``platform.processor()``; ``avx512``: the CPU flags list ``avx512f``, None where
    they cannot be read)."""
    cpu, flags = None, None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and cpu is None:
                cpu = value.strip()
            elif key.strip() == "flags" and flags is None:
                flags = value.split()
    except OSError:
        pass
    return {"cpu": cpu or platform.processor() or None, "cores": os.cpu_count(),
            "avx512": None if flags is None else "avx512f" in flags, "arch": platform.machine(),
            "platform": platform.platform(), "python": platform.python_version()}


def git_commit() -> tuple[str | None, bool | None]:
    """``(short commit, worktree has uncommitted changes to tracked files)`` of the checkout, or Nones."""
    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True, check=True,
                              timeout=30).stdout.strip()

    try:
        return git("rev-parse", "--short=7", "HEAD"), bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return None, None


def command(argv: list[str] | None = None) -> str:
    """The command line that ran this benchmark, with the environment variables that matter, e.g.
    ``OMP_NUM_THREADS=1 PYTHONPATH=python python benchmarks/bench_slam.py --json ...``."""
    argv = list(sys.argv if argv is None else argv)
    if argv:
        script = Path(argv[0]).resolve()
        argv[0] = str(script.relative_to(ROOT)) if script.is_relative_to(ROOT) else argv[0]
    env = [f"{k}={shlex.quote(os.environ[k])}" for k in _ENV if os.environ.get(k)]
    return " ".join([*env, "python", *map(shlex.quote, argv)])


def run_metadata(name: str) -> dict:
    """What every result file starts with; call it when the benchmark starts (``load_before`` is now).

    ``{"benchmark", "date" (UTC, ISO), "commit", "dirty", "command", "machine": {"cpu", "cores", "avx512",
    ...}, "load_before"}``; :func:`write_result` adds ``load_after``.
    """
    commit, dirty = git_commit()
    return {"benchmark": name,
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "commit": commit, "dirty": dirty, "command": command(), "machine": machine(),
            "load_before": load_average()}


def write_result(path: str | os.PathLike | None, meta: dict, result: dict) -> dict:
    """``{**meta, **result, "load_after"}`` written to ``path`` atomically (a temp file renamed over it; the
    folder is made), or only returned when ``path`` is None. Keys of ``result`` named as ``meta``'s win."""
    out = {**meta, **result, "load_after": load_average()}
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            f.write(json.dumps(out, indent=2) + "\n")
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    return out


def time_interleaved(fns: dict, device: str, repeats: int | dict, warmup: int = 1) -> dict:
    """``{name: {"min", "median", "cpu", "n"}}`` wall / process-CPU milliseconds of each function.

    ``repeats``: one count for all, or per name (a slow twin can run fewer times; it still alternates with
    the others for as long as it runs). The minimum estimates the uncontended time.
    """
    reps = repeats if isinstance(repeats, dict) else {k: repeats for k in fns}
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    sync(device)
    times: dict = {k: [] for k in fns}
    cpu_times: dict = {k: [] for k in fns}
    for i in range(max(reps.values())):
        # Alternate the order too, so that no implementation always runs right after the same one.
        order = list(fns) if i % 2 == 0 else list(fns)[::-1]
        for k in order:
            if i >= reps[k]:
                continue
            c0, t0 = time.process_time(), time.perf_counter()
            fns[k]()
            sync(device)
            times[k].append((time.perf_counter() - t0) * 1e3)
            cpu_times[k].append((time.process_time() - c0) * 1e3)
    return {
        k: {"min": min(v), "median": statistics.median(v), "cpu": min(cpu_times[k]), "n": len(v)}
        for k, v in times.items()
    }
