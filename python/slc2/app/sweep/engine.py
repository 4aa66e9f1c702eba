"""Running a sweep's cells as Ray tasks (local Ray by default, a cluster with ``address``), with progress.

Ray does the scheduling: every cell is one task declaring ``num_cpus`` (its thread count) and, with
``device="cuda"``, ``num_gpus``; ``max_parallel`` only caps how many are submitted at once. Workers import
this same slc2: the driver passes its ``PYTHONPATH`` (made absolute, with the folder slc2 was imported from
when that is a source tree) and ``SLC2_NATIVE_DIR`` through Ray's ``runtime_env`` on a cluster, and through
the environment the local Ray starts with otherwise.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from ..._atomic import atomic_write
from .cell import read_status, record_failure, run_cell, signature
from .spec import Cell, Spec
from .table import render_markdown, summarize

__all__ = ["SweepError", "SweepOptions", "run_sweep", "write_summary", "collect", "pending_cells", "worker_env", "INSTALL_HINT"]

INSTALL_HINT = "Ray is not installed: pip install 'slc2[sweep]' (or pip install 'ray>=2.9')"
#: Env vars passed to the workers when the driver has them (thread policy and which slc2 to load).
PASSED_ENV = ("SLC2_NATIVE_DIR", "SLC2_BACKEND", "OMP_WAIT_POLICY", "SLC2_SHARED_DATA")


class SweepError(RuntimeError):
    """A sweep that cannot start (the message names the option)."""


@dataclass
class SweepOptions:
    """``slc2 sweep`` flags. ``max_parallel``: cells submitted at once (0: as many as Ray's resources run).
    ``num_cpus``: CPUs of a local Ray (0: all; ignored with ``address``). ``cpus_per_cell``: each cell's
    threads and declared CPUs. ``gpus_per_cell``: declared GPUs per cell with ``device="cuda"``."""

    out: str
    address: str | None = None
    max_parallel: int = 0
    resume: bool = False
    quiet: bool = False
    num_cpus: int = 0
    cpus_per_cell: int = 1
    device: str = "cpu"
    gpus_per_cell: float = 1.0
    object_store_mb: int = 100


def worker_env(environ: dict | None = None) -> dict:
    """Environment for Ray workers so they import the driver's slc2 and native module."""
    import slc2

    environ = os.environ if environ is None else environ
    env = {k: environ[k] for k in PASSED_ENV if environ.get(k)}
    if "SLC2_NATIVE_DIR" in env:
        env["SLC2_NATIVE_DIR"] = str(Path(env["SLC2_NATIVE_DIR"]).resolve())
    paths = [str(Path(p).resolve()) for p in environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    root = str(Path(slc2.__file__).resolve().parent.parent)
    if "site-packages" not in Path(root).parts and "dist-packages" not in Path(root).parts and root not in paths:
        paths.insert(0, root)  # a source checkout: workers must load this tree, not an installed copy
    if paths:
        env["PYTHONPATH"] = os.pathsep.join(paths)
    return env


def collect(spec: Spec, out: str) -> list[dict]:
    """Status records of every cell of the grid (``status: "missing"`` for a cell not run yet)."""
    rows = []
    for c in spec.cells():
        st = read_status(out, c)
        rows.append(st if st is not None else {"dataset": c.dataset.key, "config": c.config.name, "seed": c.seed,
                                               "status": "missing", "metrics": {}})
    return rows


def write_summary(spec: Spec, out: str) -> dict:
    """summary.json and summary.md of ``out`` from its cells' status.json files."""
    summary = summarize(collect(spec, out))
    atomic_write(Path(out) / "summary.json", json.dumps(summary, indent=2) + "\n")
    atomic_write(Path(out) / "summary.md", render_markdown(summary))
    return summary


def _eta(elapsed: float, done: int, left: int) -> str:
    if done == 0 or left == 0:
        return "ETA -" if left else "ETA 0 s"
    s = elapsed / done * left
    return f"ETA {s / 60:.1f} min" if s >= 120 else f"ETA {s:.0f} s"


class _Progress:
    def __init__(self, total: int, skipped: int, quiet: bool) -> None:
        self.total, self.skipped, self.quiet = total, skipped, quiet
        self.t0 = time.perf_counter()
        self.last = ""

    def show(self, done: int, running: int, failed: int) -> None:
        left = self.total - self.skipped - done - failed
        finished = done + failed
        line = (f"[slc2 sweep] cells: {self.skipped + done}/{self.total} done, {running} running, {failed} failed"
                + (f" ({self.skipped} from before)" if self.skipped else "")
                + f", {_eta(time.perf_counter() - self.t0, finished, left)}")
        key = (done, running, failed)
        if not self.quiet and key != self.last:
            print(line, file=sys.stderr, flush=True)
        self.last = key


def _check_reachable(address: str, timeout: float = 5.0) -> None:
    """A ``HOST:PORT`` address must accept a TCP connection (Ray itself retries for minutes before failing)."""
    import socket

    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit():
        return  # "auto" and the like: Ray resolves them and fails fast when there is nothing
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as exc:
        raise SweepError(f"--address: no Ray head at {address} ({exc.strerror or exc}); start one with "
                         f"`ray start --head --port {port}`") from None


def _init_ray(ray, opts: SweepOptions) -> None:
    common = dict(include_dashboard=False, log_to_driver=not opts.quiet, logging_level="ERROR")
    if opts.address:
        _check_reachable(opts.address)
        try:
            ray.init(address=opts.address, runtime_env={"env_vars": worker_env()}, **common)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise SweepError(f"--address: cannot join the Ray cluster at {opts.address}: {first}") from None
        return
    # A local Ray's workers inherit the driver's environment, so set it for the start instead of passing a
    # runtime_env: Ray's pre-started workers then run the first cells (a runtime_env costs a fresh worker per
    # cell slot, 3-4 s each on a loaded 2-core machine).
    env, saved = worker_env(), dict(os.environ)
    os.environ.update(env)
    try:
        ray.init(num_cpus=opts.num_cpus or os.cpu_count() or 1, object_store_memory=opts.object_store_mb * 2**20,
                 **common)
    finally:
        os.environ.clear()
        os.environ.update(saved)


def pending_cells(spec: Spec, out: str, resume: bool) -> list[Cell]:
    """Cells to run: all, or under ``resume`` those without an ``ok`` status for their current SPEC entry
    (a cell whose dataset, frames, seed, flags, overrides or evals changed runs again)."""
    cells = spec.cells()
    if not resume:
        return cells
    todo = []
    for c in cells:
        st = read_status(out, c) or {}
        if st.get("status") != "ok" or st.get("spec") != json.loads(json.dumps(signature(c, spec.evals))):
            todo.append(c)
    return todo


def run_sweep(spec: Spec, opts: SweepOptions) -> dict:
    """Run the cells (all, or under ``resume`` those not ``ok``), then write the summary; returns it."""
    import ray

    out = opts.out
    todo = pending_cells(spec, out, opts.resume)
    total = len(spec.cells())
    prog = _Progress(total, total - len(todo), opts.quiet)
    if todo:
        _init_ray(ray, opts)  # first: a Ray that cannot start leaves no --out behind
        try:
            Path(out).mkdir(parents=True, exist_ok=True)
            _run_tasks(ray, todo, spec, opts, prog)
        finally:
            ray.shutdown()
    else:
        prog.show(0, 0, 0)
    Path(out).mkdir(parents=True, exist_ok=True)
    return write_summary(spec, out)


def _run_tasks(ray, todo: list[Cell], spec: Spec, opts: SweepOptions, prog: _Progress) -> None:
    gpus = opts.gpus_per_cell if opts.device == "cuda" else 0
    task = ray.remote(num_cpus=opts.cpus_per_cell, num_gpus=gpus, max_retries=0)(run_cell)
    capacity = max(1, int(ray.cluster_resources().get("CPU", 1) // opts.cpus_per_cell))
    if gpus:
        capacity = min(capacity, max(1, int(ray.cluster_resources().get("GPU", 0) // gpus)))
    limit = opts.max_parallel or len(todo)
    queue = list(todo)
    in_flight: dict = {}
    done = failed = 0
    while queue or in_flight:
        while queue and len(in_flight) < limit:
            c = queue.pop(0)
            ref = task.remote(c, str(Path(opts.out).resolve()), spec.evals, opts.cpus_per_cell, opts.device)
            in_flight[ref] = c
        prog.show(done, min(len(in_flight), capacity), failed)
        # A timeout keeps the main thread returning to Python, so SIGTERM / Ctrl-C stop the sweep promptly.
        ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=1.0)
        for ref in ready:
            c = in_flight.pop(ref)
            try:
                st = ray.get(ref)
            except ray.exceptions.RayError as exc:  # the worker died (killed, out of memory, node lost)
                msg = str(exc).strip().splitlines()
                st = record_failure(c, opts.out, f"Ray task failed: {msg[0] if msg else type(exc).__name__}",
                                    spec.evals)
            if st["status"] == "ok":
                done += 1
            else:
                failed += 1
                if not opts.quiet:
                    print(f"[slc2 sweep] cell {c.rel_dir} failed: {st.get('error')}", file=sys.stderr, flush=True)
    prog.show(done, 0, failed)
