"""``slc2 sweep``: SPEC validation, the mean +- std table, and real sweeps on a local Ray (2 CPUs) over tiny
synthetic scenes: a failing cell, and --resume after the sweep is killed midway."""

from __future__ import annotations

import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "python"))

from slc2.cli import main  # noqa: E402
from slc2.app.sweep.engine import worker_env  # noqa: E402
from slc2.app.sweep.spec import SpecError, load_spec  # noqa: E402
from slc2.app.sweep.table import render_markdown, summarize  # noqa: E402

# Small enough that a cell takes seconds on a loaded 2-core machine.
TINY = ("tiny: {preset: cpu, no_loop: true, image_width: 32, mesh.enabled: false, "
        "mapping: {first_iters: 20, iters: 3}, tracking: {iters: 5, extra_iters: 0}}")
# Metrics that depend only on the (deterministic, one-thread) computation, not on timing or memory.
EXACT = ("ate_rmse_cm", "ate_rmse_cm_unaligned", "rpe_trans_cm", "rpe_rot_deg")


def _env() -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "python"), env.get("PYTHONPATH", "")])
    return env


def _slc2(*args, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "slc2", *args], capture_output=True, text=True, env=_env(),
                          timeout=600, **kw)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory) -> Path:
    """Two tiny synthetic scenes (a, b) and a corrupt copy of a (one depth image is not a PNG)."""
    try:
        import ray  # noqa: F401
    except ImportError:
        pytest.fail("Ray is not installed: pip install '.[sweep]' (scripts/run.sh test installs it)")
    root = tmp_path_factory.mktemp("scenes")
    for name, seed in (("a", 0), ("b", 1)):
        r = _slc2("synth", "--out", str(root / name), "--frames", "12", "--size", "64x48", "--seed", str(seed),
                  "--quiet")
        assert r.returncode == 0, r.stderr
    shutil.copytree(root / "a", root / "corrupt")
    depth = sorted((root / "corrupt" / "results").glob("depth*.png"))[5]
    depth.write_bytes(b"this is not a png")
    return root


def _spec(folder: Path, datasets: str, name: str = "spec.yaml") -> Path:
    p = folder / name
    p.write_text(f"datasets: {datasets}\nseeds: [0, 1]\nconfigs:\n  {TINY}\nevals: [traj, mesh]\n")
    return p


def _sweep(spec: Path, out: Path, *extra) -> subprocess.CompletedProcess:
    return _slc2("sweep", str(spec), "--out", str(out), "--num-cpus", "2", *extra)


# ---- SPEC validation (no Ray) -------------------------------------------------------------------------

@pytest.mark.parametrize("body, named", [
    ("datasets: [a]\nseedz: [0]\n", "seedz"),
    ("datasets: [{path: a, frame: '0:5'}]\n", "datasets[0].frame"),
    ("datasets: [{path: a, frames: '5:2'}]\n", "datasets[0].frames"),
    ("datasets: [nowhere]\n", "datasets[0].path"),
    ("datasets: [a, a]\n", "datasets[1]"),
    ("datasets: [a]\nseeds: [0, -1]\n", "seeds"),
    ("datasets: [a]\nconfigs: {x: {preset: gpu}}\n", "configs.x.preset"),
    ("datasets: [a]\nconfigs: {x: {tracking: {iterz: 3}}}\n", "configs.x.tracking.iterz"),
    ("datasets: [a]\nconfigs: {x: {tracking.iters: -3}}\n", "configs.x.tracking.iters"),
    ("datasets: [a]\nconfigs: {x: {no_loop: 1}}\n", "configs.x.no_loop"),
    ("datasets: [a]\nevals: [traj, psnr]\n", "evals"),
    ("datasets: [a\n", "not valid YAML"),
])
def test_spec_errors_name_the_key(tmp_path, capsys, body, named):
    (tmp_path / "a").mkdir()
    spec = tmp_path / "spec.yaml"
    spec.write_text(body)
    assert main(["sweep", str(spec), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and named in err, err
    assert not (tmp_path / "out").exists()  # nothing written before the SPEC is valid


def test_spec_cells_labels_and_overrides(tmp_path):
    (tmp_path / "d" / "scene-a").mkdir(parents=True)
    (tmp_path / "k").mkdir()
    spec = tmp_path / "spec.yaml"
    spec.write_text("datasets: [d/scene-a, {path: k, name: k300, frames: '0:300', seeds: [7]}]\nseeds: [0, 1]\n"
                    "configs: {cpu: {preset: cpu}, fast: {preset: cpu, no_loop: true, tracking.iters: 3, "
                    "mapping: {iters: 2}}}\n")
    s = load_spec(spec)
    assert [c.rel_dir for c in s.cells()] == [
        "scene-a/cpu/seed-0", "scene-a/cpu/seed-1", "scene-a/fast/seed-0", "scene-a/fast/seed-1",
        "k300/cpu/seed-7", "k300/fast/seed-7"]
    assert [d.key for d in s.datasets] == ["d/scene-a", "k300"]  # the summary's keys, as written
    assert s.datasets[0].path == str((tmp_path / "d" / "scene-a").resolve())  # relative to the SPEC's folder
    fast = s.configs[1]
    assert fast.no_loop and fast.overrides == {"tracking": {"iters": 3}, "mapping": {"iters": 2}}
    assert s.evals == ("traj",)


def test_without_ray_one_line_install_hint(tmp_path, capsys, monkeypatch):
    (tmp_path / "a").mkdir()
    spec = tmp_path / "spec.yaml"
    spec.write_text("datasets: [a]\n")
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    assert main(["sweep", str(spec), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "pip install 'slc2[sweep]'" in err, err


def test_worker_env_loads_this_tree(tmp_path):
    env = worker_env({"PYTHONPATH": "python", "SLC2_NATIVE_DIR": "build/dev", "HOME": "/x"})
    paths = env["PYTHONPATH"].split(os.pathsep)
    assert all(os.path.isabs(p) for p in paths) and str(ROOT / "python") in paths
    assert env["SLC2_NATIVE_DIR"] == str(Path("build/dev").resolve()) and "HOME" not in env


# ---- the table ---------------------------------------------------------------------------------------

def test_summary_statistics_by_hand():
    cells = [
        {"dataset": "a", "config": "c", "seed": 0, "status": "ok", "metrics": {"ate_rmse_cm": 1.0, "mesh": {"accuracy_cm": 2.0}}},
        {"dataset": "a", "config": "c", "seed": 1, "status": "ok", "metrics": {"ate_rmse_cm": 2.0, "mesh": {"accuracy_cm": 4.0}}},
        {"dataset": "a", "config": "c", "seed": 2, "status": "ok", "metrics": {"ate_rmse_cm": 6.0}},
        {"dataset": "b", "config": "c", "seed": 0, "status": "ok", "metrics": {"ate_rmse_cm": 5.0}},
        {"dataset": "b", "config": "c", "seed": 1, "status": "failed", "metrics": {}, "error": "boom"},
        {"dataset": "b", "config": "c", "seed": 2, "status": "missing", "metrics": {}},
    ]
    s = summarize(cells)
    ate = s["table"]["a"]["c"]["ate_rmse_cm"]
    assert ate["n"] == 3 and ate["mean"] == pytest.approx(3.0)
    assert ate["std"] == pytest.approx(((2 ** 2 + 1 + 3 ** 2) / 2) ** 0.5)  # sample std, ddof = 1
    assert s["table"]["a"]["c"]["mesh.accuracy_cm"] == pytest.approx({"mean": 3.0, "std": 2 ** 0.5, "n": 2})
    assert s["table"]["b"]["c"]["ate_rmse_cm"] == {"mean": 5.0, "std": None, "n": 1}
    assert s["average"]["c"]["ate_rmse_cm"] == pytest.approx({"mean": 4.0, "n": 2})
    md = render_markdown(s)
    assert "| a | c | 3 ± 2.65 (3) | 3 ± 1.41 (2) |" in md and "| **average** | c | 4 (2) | 3 (1) |" in md
    assert "b / c / seed 1: boom" in md and "4 of 6 cells ok" in md


def test_report_renders_a_sweep_summary(tmp_path):
    from slc2.app.report import ReportError, build_report

    cells = [{"dataset": "a", "config": "c", "seed": k, "status": "ok", "metrics": {"ate_rmse_cm": v}}
             for k, v in enumerate((1.0, 2.0, 6.0))]
    cells.append({"dataset": "a", "config": "c", "seed": 3, "status": "failed", "metrics": {}, "error": "boom"})
    (tmp_path / "summary.json").write_text(json.dumps(summarize(cells)))
    page = build_report(tmp_path).read_text()
    assert "<td>3 ± 2.65 (3)</td>" in page and "boom" in page and "<script" not in page
    assert page.count("<table>") == 1 and "<th>dataset</th>" in page
    (tmp_path / "summary.json").write_text(json.dumps({"cells": []}))
    with pytest.raises(ReportError, match="not an slc2 sweep summary"):
        build_report(tmp_path)


# ---- real sweeps on a local Ray ---------------------------------------------------------------------

def _cell_metrics(cell: Path) -> dict:
    m = json.loads((cell / "metrics.json").read_text())
    run = json.loads((cell / "run.json").read_text())
    return {"ate_rmse_cm": m["ate_rmse_cm"], "fps": run["fps"], "threads": run["threads"]}


@pytest.fixture(scope="module")
def full_sweep(scenes, tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "out"
    # Two seeds of a (the mean and std by hand), one of b (the average over datasets), one failing cell.
    spec = _spec(scenes, "[a, {path: b, seeds: [0]}, {path: corrupt, seeds: [0]}]", "full.yaml")
    r = _sweep(spec, out)
    return out, r


@pytest.mark.slow
def test_sweep_table_matches_the_cells(full_sweep):
    out, r = full_sweep
    assert r.returncode == 1, r.stderr  # a failed cell: exit status 1, the others complete
    assert "3 of 4 cells ok, 1 failed" in r.stdout
    assert "cells: 3/4 done, 0 running, 1 failed" in r.stderr  # progress lines
    s = json.loads((out / "summary.json").read_text())
    assert sorted((c["dataset"], c["seed"], c["status"]) for c in s["cells"]) == [
        ("a", 0, "ok"), ("a", 1, "ok"), ("b", 0, "ok"), ("corrupt", 0, "failed")]
    assert set(s["table"]) == {"a", "b"} and set(s["table"]["a"]) == {"tiny"}
    for d, seeds in (("a", (0, 1)), ("b", (0,))):
        cells = [_cell_metrics(out / d / "tiny" / f"seed-{k}") for k in seeds]
        assert all(c["threads"] == 1 for c in cells)  # the cell's CPU share
        for metric in ("ate_rmse_cm", "fps"):
            vals = [c[metric] for c in cells]
            got = s["table"][d]["tiny"][metric]
            assert got["n"] == len(seeds)
            assert got["mean"] == pytest.approx(statistics.mean(vals), rel=1e-12)
            if len(seeds) > 1:
                assert got["std"] == pytest.approx(statistics.stdev(vals), rel=1e-9)
            else:
                assert got["std"] is None  # no sample std of one seed
        for k in seeds:
            cell = out / d / "tiny" / f"seed-{k}"
            assert (cell / "stdout.txt").is_file() and "slc2 run" in (cell / "stderr.txt").read_text()
    avg = s["average"]["tiny"]["ate_rmse_cm"]
    assert avg["mean"] == pytest.approx((s["table"]["a"]["tiny"]["ate_rmse_cm"]["mean"]
                                         + s["table"]["b"]["tiny"]["ate_rmse_cm"]["mean"]) / 2)
    md = (out / "summary.md").read_text()
    assert "| a | tiny |" in md and "| **average** | tiny |" in md and "corrupt / tiny / seed 0" in md
    assert not list(out.rglob(".*.partial"))


@pytest.mark.slow
def test_failed_cell_records_its_error(full_sweep):
    out, _ = full_sweep
    st = json.loads((out / "corrupt" / "tiny" / "seed-0" / "status.json").read_text())
    assert st["status"] == "failed" and "depth" in st["error"] and st["metrics"] == {}
    assert st["error"] in (out / "corrupt" / "tiny" / "seed-0" / "stderr.txt").read_text()


@pytest.mark.slow
def test_earlier_sweep_needs_resume_and_summary_rebuilds(full_sweep, scenes, capsys):
    out, _ = full_sweep
    spec = scenes / "full.yaml"
    assert main(["sweep", str(spec), "--out", str(out)]) == 2
    assert "--resume" in capsys.readouterr().err
    before = json.loads((out / "summary.json").read_text())
    (out / "summary.json").unlink()
    assert main(["sweep", str(spec), "--out", str(out), "--summary"]) == 1  # the failed cell is still failed
    assert json.loads((out / "summary.json").read_text()) == before


@pytest.mark.slow
def test_resume_after_kill_runs_only_missing_cells(scenes, full_sweep, tmp_path):
    out = tmp_path / "out"
    spec = _spec(scenes, "[a]", "resume.yaml")  # two cells: one finishes, the stop lands in the other
    cmd = [sys.executable, "-m", "slc2", "sweep", str(spec), "--out", str(out), "--num-cpus", "2",
           "--max-parallel", "1"]
    # A background job starts with SIGTERM's default handler: slc2 turns it into a clean stop.
    proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # The deadline only guards against a hang: a loaded machine may take minutes over the first cell.
    deadline = time.time() + 1200
    while time.time() < deadline and not list(out.glob("*/tiny/seed-*/status.json")):
        if proc.poll() is not None:
            break
        time.sleep(0.5)
    assert list(out.glob("*/tiny/seed-*/status.json")), "no cell finished before the stop signal"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode != 0, err
    done = {p.parent.relative_to(out).as_posix(): json.loads(p.read_text())["started"]
            for p in out.glob("*/tiny/seed-*/status.json")}
    assert len(done) == 1, (done, err)
    time.sleep(2)  # a child left running would show up as a new cell folder now
    assert {p.parent.relative_to(out).as_posix() for p in out.glob("*/tiny/seed-*/status.json")} == set(done)

    r = _slc2("sweep", str(spec), "--out", str(out), "--num-cpus", "2", "--resume")
    assert r.returncode == 0, r.stderr
    assert f"({len(done)} from before)" in r.stderr
    for rel, started in done.items():  # the complete cells were not run again
        assert json.loads((out / rel / "status.json").read_text())["started"] == started
    assert len(list(out.glob("*/tiny/seed-*/status.json"))) == 2 and not list(out.rglob(".*.partial"))
    # Same summary as the uninterrupted sweep (one-thread CPU runs are deterministic; fps and memory aside).
    resumed = json.loads((out / "summary.json").read_text())
    first = json.loads((full_sweep[0] / "summary.json").read_text())
    for m in EXACT:
        assert resumed["table"]["a"]["tiny"][m] == pytest.approx(first["table"]["a"]["tiny"][m], rel=1e-9)
    assert [(c["dataset"], c["seed"], c["status"]) for c in resumed["cells"]] == [
        (c["dataset"], c["seed"], c["status"]) for c in first["cells"] if c["dataset"] == "a"]


def test_ci_installs_the_sweep_extra():
    """scripts/run.sh's test job installs the same Ray requirement as pyproject's `sweep` extra."""
    req = next(ln for ln in (ROOT / "pyproject.toml").read_text().splitlines() if ln.startswith("sweep = "))
    spec = req.split('"')[1]
    assert f'pipi "{spec}"' in (ROOT / "scripts" / "run.sh").read_text()


def test_resume_reruns_cells_whose_spec_entry_changed(tmp_path):
    from slc2.app.sweep.cell import cell_dir, signature
    from slc2.app.sweep.engine import pending_cells

    (tmp_path / "a").mkdir()
    spec = tmp_path / "spec.yaml"
    spec.write_text("datasets: [a]\nseeds: [0, 1, 2]\nconfigs: {c: {tracking.iters: 3}}\n")
    s = load_spec(spec)
    out = tmp_path / "out"
    for cell, status in zip(s.cells(), ("ok", "failed")):  # seed 2: no folder
        cell_dir(out, cell).mkdir(parents=True)
        (cell_dir(out, cell) / "status.json").write_text(json.dumps({"status": status,
                                                                      "spec": signature(cell, s.evals)}))
    assert [c.seed for c in pending_cells(s, str(out), resume=True)] == [1, 2]
    assert [c.seed for c in pending_cells(s, str(out), resume=False)] == [0, 1, 2]
    spec.write_text("datasets: [a]\nseeds: [0, 1, 2]\nconfigs: {c: {tracking.iters: 4}}\n")
    assert [c.seed for c in pending_cells(load_spec(spec), str(out), resume=True)] == [0, 1, 2]


def test_killed_cell_is_recorded_atomically(tmp_path, monkeypatch):
    """A child killed by a signal (the OOM killer, say) gives a complete 'failed' cell naming the signal."""
    from slc2.app.sweep import cell as cellmod

    (tmp_path / "a").mkdir()
    spec = tmp_path / "spec.yaml"
    spec.write_text("datasets: [a]\n")
    c = load_spec(spec).cells()[0]
    suicide = [sys.executable, "-c", "import os, signal, sys; print('working', file=sys.stderr, flush=True); "
               "os.kill(os.getpid(), signal.SIGKILL)"]
    monkeypatch.setattr(cellmod, "_run_command", lambda *a: suicide)
    st = cellmod.run_cell(c, str(tmp_path / "out"), ("traj",))
    folder = tmp_path / "out" / "a" / "cpu" / "seed-0"
    assert st["status"] == "failed" and st["error"] == "killed by SIGKILL (last stderr line: working)"
    assert json.loads((folder / "status.json").read_text()) == st
    assert not list((tmp_path / "out").rglob(".*.partial"))


@pytest.mark.slow
def test_unreachable_address_is_one_line(tmp_path, capsys):
    import socket

    (tmp_path / "a").mkdir()
    spec = tmp_path / "spec.yaml"
    spec.write_text("datasets: [a]\n")
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    assert main(["sweep", str(spec), "--out", str(tmp_path / "out"), "--address", f"127.0.0.1:{port}"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--address" in err and "ray start --head" in err, err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("args, named", [
    (["--max-parallel", "-1"], "--max-parallel"),
    (["--cpus-per-cell", "0"], "--cpus-per-cell"),
    (["--address", "h:1", "--num-cpus", "2"], "--num-cpus"),
    (["--summary"], "--out"),  # nothing to summarise yet
])
def test_bad_options_are_one_line(tmp_path, capsys, args, named):
    (tmp_path / "a").mkdir()
    spec = tmp_path / "spec.yaml"
    spec.write_text("datasets: [a]\n")
    assert main(["sweep", str(spec), "--out", str(tmp_path / "out"), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and named in err, err
