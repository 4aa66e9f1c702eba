"""One sweep cell: ``slc2 run`` (and the SPEC's ``slc2 eval``s) in a child process, written atomically.

The cell is built in ``<config>/.seed-<n>.partial/`` and renamed to ``seed-<n>/`` once its ``status.json``
is written, so a crash at any point leaves either a complete cell (status ``ok`` or ``failed``) or none;
``--resume`` re-runs every cell whose folder is missing or whose status is not ``ok``. The child runs the
same command a user would (``python -m slc2 run ...``), with its stdout/stderr in the cell folder; a child
killed by a signal or exiting non-zero makes a ``failed`` cell whose ``error`` is the child's last stderr line.

Nothing here imports Ray: :mod:`slc2.app.sweep.engine` wraps :func:`run_cell` as a Ray task.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import yaml

from ..._atomic import atomic_write
from ...data.frame_range import parse_frame_range
from .spec import Cell

__all__ = ["run_cell", "record_failure", "read_status", "cell_dir", "flatten_metrics", "signature", "STATUS"]

STATUS = "status.json"


def cell_dir(out: str | Path, cell: Cell) -> Path:
    return Path(out) / cell.rel_dir


def _partial_dir(out: str | Path, cell: Cell) -> Path:
    final = cell_dir(out, cell)
    return final.parent / f".{final.name}.partial"


def read_status(out: str | Path, cell: Cell) -> dict | None:
    """The cell's ``status.json`` (None when the cell folder or the file is missing or unreadable)."""
    try:
        return json.loads((cell_dir(out, cell) / STATUS).read_text())
    except (OSError, ValueError):
        return None


def signature(cell: Cell, evals: tuple[str, ...]) -> dict:
    """What a cell's result depends on (recorded in status.json; ``--resume`` re-runs a cell whose SPEC
    entry has changed since)."""
    d, c = cell.dataset, cell.config
    return {"path": d.path, "frames": d.frames, "kind": d.kind, "seed": cell.seed, "preset": c.preset,
            "no_loop": c.no_loop, "align_first_gt": c.align_first_gt, "skip_bad_frames": c.skip_bad_frames,
            "overrides": c.overrides, "evals": list(evals)}


def flatten_metrics(data: dict, prefix: str = "") -> dict[str, float]:
    """Numeric leaves of a nested dict as ``{"mesh.accuracy_cm": 1.2, ...}`` (bools, None, text dropped)."""
    out: dict[str, float] = {}
    for k, v in data.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten_metrics(v, name + "."))
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            out[name] = float(v)
    return out


def _finish(partial: Path, final: Path, status: dict) -> dict:
    atomic_write(partial / STATUS, json.dumps(status, indent=2) + "\n")
    if final.exists():
        shutil.rmtree(final)  # an earlier failed attempt of this cell
    os.replace(partial, final)
    return status


def _die_with_parent() -> None:
    """In the child: SIGTERM when the Ray worker that started it dies (a killed sweep leaves no orphans)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _child(cmd: list[str], folder: Path, env: dict, log: str) -> tuple[int, str]:
    """Run ``cmd`` with its output appended to ``folder/stdout.txt`` / ``stderr.txt``; (status, last stderr
    line)."""
    err_path = folder / "stderr.txt"
    with open(folder / "stdout.txt", "a") as out, open(err_path, "a") as err:
        err.write(f"$ {log}\n")
        err.flush()
        start = err.tell()
        proc = subprocess.Popen(cmd, stdout=out, stderr=err, env=env, cwd=folder,
                                preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None)
        try:
            rc = proc.wait()
        except BaseException:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
            raise
    with open(err_path) as f:
        f.seek(start)
        lines = [ln.strip() for ln in f.read().splitlines() if ln.strip()]
    last = lines[-1] if lines else ""
    return rc, last


def _describe(rc: int, last: str) -> str:
    if rc < 0:
        try:
            name = signal.Signals(-rc).name
        except ValueError:
            name = f"signal {-rc}"
        return f"killed by {name}" + (f" (last stderr line: {last})" if last else "")
    return last or f"exit status {rc}"


def _run_command(cell: Cell, folder: Path, threads: int, device: str) -> list[str]:
    d, c = cell.dataset, cell.config
    cmd = [sys.executable, "-m", "slc2", "run", d.path, "--out", str(folder), "--overwrite", "--quiet",
           "--preset", c.preset, "--seed", str(cell.seed), "--threads", str(threads), "--device", device]
    if c.overrides:
        cmd += ["--config", str(folder / "sweep-config.yaml")]
    if d.frames:
        cmd += ["--frames", d.frames]
    if d.kind:
        cmd += ["--kind", d.kind]
    for flag in ("no_loop", "align_first_gt", "skip_bad_frames"):
        if getattr(c, flag):
            cmd.append("--" + flag.replace("_", "-"))
    return cmd


def _slc2_json(args: list[str], folder: Path, env: dict) -> tuple[dict | None, str]:
    """``python -m slc2 <args> --json`` in the cell: (its JSON, "") or (None, the error line)."""
    cmd = [sys.executable, "-m", "slc2", *args, "--json"]
    out_file = folder / f".eval-{args[1]}.json"
    with open(out_file, "w") as out, open(folder / "stderr.txt", "a") as err:
        err.write("$ slc2 " + " ".join(args) + " --json\n")
        err.flush()
        start = err.tell()
        rc = subprocess.run(cmd, stdout=out, stderr=err, env=env, cwd=folder,
                            preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None).returncode
    text = out_file.read_text()
    out_file.unlink()
    if rc == 0:
        try:
            return json.loads(text), ""
        except ValueError:
            return None, "output is not JSON"
    with open(folder / "stderr.txt") as f:
        f.seek(start)
        lines = [ln.strip() for ln in f.read().splitlines() if ln.strip()]
    return None, _describe(rc, lines[-1] if lines else "")


def _evaluate(cell: Cell, evals: tuple[str, ...], folder: Path, env: dict) -> tuple[dict, list[str]]:
    """Metrics of a finished run (names as in metrics.json, nested) and notes on evaluations the data did not
    allow. ``fps`` and ``peak_rss_mb`` / ``peak_gpu_mb`` come from run.json."""
    run = json.loads((folder / "run.json").read_text())
    metrics: dict = {"fps": run["fps"], "peak_rss_mb": run["peak_rss_mb"]}
    if run.get("peak_gpu_mb") is not None:
        metrics["peak_gpu_mb"] = run["peak_gpu_mb"]
    notes: list[str] = []
    mj = folder / "metrics.json"
    saved = json.loads(mj.read_text()) if mj.is_file() else {}
    if "traj" in evals:
        if "ate_rmse_cm" in saved:
            metrics.update({k: saved[k] for k in ("ate_rmse_cm", "ate_rmse_cm_unaligned") if k in saved})
            res, err = _slc2_json(["eval", "traj", str(folder / "trajectory.txt"), cell.dataset.path], folder, env)
            if res is None:
                notes.append(f"traj: {err}")
            else:
                metrics["rpe_trans_cm"] = res["rpe_trans_m"] * 100.0 if res.get("rpe_trans_m") is not None else None
                metrics["rpe_rot_deg"] = res.get("rpe_rot_deg")
        else:
            notes.append("traj: the dataset has no ground-truth poses for these frames")
    if "mesh" in evals:
        if "mesh" in saved:
            metrics["mesh"] = saved["mesh"]
        else:
            notes.append("mesh: no mesh metrics (the dataset has no ground-truth mesh, or the mesh is disabled)")
    if "loops" in evals:
        args = ["eval", "loops", cell.dataset.path, "--seed", str(cell.seed)]
        a, b = parse_frame_range(cell.dataset.frames or None)
        from_start = a == 0
        if b is not None and from_start:
            args += ["--max-frames", str(b)]
        if from_start:  # the run covers every protocol keyframe: the latent methods join (latent-random, latent)
            args += ["--run", str(folder)]
        res, err = _slc2_json(args, folder, env)
        if res is None:
            notes.append(f"loops: {err}")
        else:
            metrics["loops"] = {name: {"f1": m["f1"], "recall_at_1": m["recall_at"][0], "precision": m["precision"],
                                       "recall": m["recall"]} for name, m in res["methods"].items()}
    if "semantics" in evals:
        res, err = _slc2_json(["eval", "semantics", str(folder), cell.dataset.path], folder, env)
        if res is None:
            notes.append(f"semantics: {err}")
        else:
            metrics["miou"], metrics["pixel_acc"] = res["miou"], res["pixel_acc"]
    return metrics, notes


def run_cell(cell: Cell, out: str, evals: tuple[str, ...], threads: int = 1, device: str = "cpu") -> dict:
    """Run one cell into ``<out>/<cell.rel_dir>`` (see the module doc); returns its status.json content.

    ``threads``: the cell's CPU share (``--threads`` and OMP/MKL thread counts of the child)."""
    final, partial = cell_dir(out, cell), _partial_dir(out, cell)
    if partial.exists():
        shutil.rmtree(partial)
    partial.mkdir(parents=True)
    if cell.config.overrides:
        atomic_write(partial / "sweep-config.yaml", yaml.safe_dump(cell.config.overrides, sort_keys=False))
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    status = {"dataset": cell.dataset.key, "config": cell.config.name, "seed": cell.seed, "status": "failed",
              "metrics": {}, "error": None, "notes": [], "host": socket.gethostname(), "threads": threads,
              "started": time.time(), "spec": signature(cell, evals)}
    t0 = time.perf_counter()
    cmd = _run_command(cell, partial, threads, device)
    status["command"] = " ".join(["slc2", *cmd[3:]])
    rc, last = _child(cmd, partial, env, status["command"])
    status["command"] = status["command"].replace(str(partial), str(final))  # where the files end up
    if rc != 0:
        status["error"] = _describe(rc, last)
    else:
        try:
            status["metrics"], status["notes"] = _evaluate(cell, evals, partial, env)
            status["status"] = "ok"
        except (OSError, ValueError, KeyError) as exc:
            status["error"] = f"reading the run's results: {exc}"
    status["seconds"] = time.perf_counter() - t0
    status["finished"] = time.time()
    return _finish(partial, final, status)


def record_failure(cell: Cell, out: str, error: str, evals: tuple[str, ...] = ()) -> dict:
    """A failed cell for a task that died without writing one (worker killed, node lost): keeps whatever
    the partial folder holds (its logs) under ``seed-<n>/``."""
    final, partial = cell_dir(out, cell), _partial_dir(out, cell)
    partial.mkdir(parents=True, exist_ok=True)
    status = {"dataset": cell.dataset.key, "config": cell.config.name, "seed": cell.seed, "status": "failed",
              "metrics": {}, "error": error, "notes": [], "finished": time.time(), "spec": signature(cell, evals)}
    return _finish(partial, final, status)
