"""The life of a run folder (`slc2.app.run_folder`): every way a run can stop leaves a folder that the command
its message names can finish; Ctrl-C at frame k resumes at frame k and ends bit for bit like an uncut run.

In-process through `slc2.cli.main` (the command's parser, checks and exit statuses) on a 12-frame scene, with
the least SLAM budget (the rules do not depend on it)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import threading

import numpy as np
import pytest
import torch
import yaml

from _slam_helpers import RULES

from slc2.app import pipeline
from slc2.app.run_folder import folder_state
from slc2.data.synth import SynthConfig, synthesize
from slc2.slam.system import SLAM

QUIET = ("--no-mesh", "--no-report", "--quiet")


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    return synthesize(tmp_path_factory.mktemp("life") / "seq", SynthConfig(seed=2, frames=12, width=80, height=60))


@pytest.fixture(scope="module")
def rules(tmp_path_factory):
    path = tmp_path_factory.mktemp("cfg") / "rules.yaml"
    path.write_text(yaml.safe_dump(RULES))  # checkpoints only after frame 0 and at the end (every 100)
    return str(path)


@pytest.fixture
def cli(capsys):
    from slc2.cli import main

    def run(*args) -> tuple[int, str]:
        threads = torch.get_num_threads()  # the preset sets torch's threads for the run
        try:
            code = main([str(a) for a in args])
        finally:
            torch.set_num_threads(threads)
        cap = capsys.readouterr()
        return code, cap.err + cap.out

    return run


def _signal_at(monkeypatch, frame: int, sig: int) -> None:
    """Send ``sig`` to this process right after the SLAM finished frame ``frame - 1``."""
    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers need the main thread")
    real = SLAM.step

    def step(self, *a, **k):
        rec = real(self, *a, **k)
        if self.next_frame == frame:
            os.kill(os.getpid(), sig)
        return rec

    monkeypatch.setattr(SLAM, "step", step)


def _copy(seq, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(seq, dst)
    return dst


def _zero_depth(scene, frame: int) -> None:
    import cv2

    p = scene / "results" / f"depth{frame:06d}.png"
    d = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(p), np.zeros_like(d))


def _whole_and_cut(seq, config, cli, tmp_path, monkeypatch):
    """Frames 0:10 run whole (``ref``) and again stopped by Ctrl-C after frame 5 (``cut``): both folders and
    the stopped run's stderr."""
    ref, out = tmp_path / "ref", tmp_path / "cut"
    code, err = cli("run", seq, "--frames", "0:10", "--out", ref, "--config", config, *QUIET)
    assert code == 0, err
    _signal_at(monkeypatch, 6, signal.SIGINT)
    code, err = cli("run", seq, "--frames", "0:10", "--out", out, "--config", config, *QUIET)
    assert code == 130, err
    return ref, out, err


def test_ctrl_c_saves_the_frame_reached_and_resume_is_bit_exact(seq, rules, cli, tmp_path, monkeypatch):
    ref, out, err = _whole_and_cut(seq, rules, cli, tmp_path, monkeypatch)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "stopped at frame 6 of 10" in lines[0]
    assert f"slc2 run --resume {out}" in lines[0]
    st = folder_state(out)
    assert st.kind == "unfinished" and st.next_frame == 6 and st.total == 10
    monkeypatch.undo()
    # the folder is the run's: a rerun is refused with the command that finishes it; --out with --resume too
    code, err = cli("run", seq, "--frames", "0:10", "--out", out, "--config", rules, *QUIET)
    assert code == 2 and f"slc2 run --resume {out}" in err and "stopped at frame 6 of 10" in err
    code, err = cli("run", seq, "--resume", out, "--out", tmp_path / "other")
    assert code == 2 and "--out: not allowed with --resume" in err
    code, err = cli("run", seq, "--resume", out)
    assert code == 0, err
    assert "4 frames (of the run's 10; resumed)" in err  # the original --quiet holds: the summary on stderr
    assert (out / "trajectory.txt").read_bytes() == (ref / "trajectory.txt").read_bytes()
    rep = json.loads((out / "run.json").read_text())
    assert rep["frames_run"] == 4 and rep["frames"] == 10 and rep["resumed"]
    assert [c[-2:] for c in rep["commands"]] == [["--no-report", "--quiet"], ["--resume", str(out)]]
    # the original --no-mesh / --no-report choices hold for the resumed part
    assert not (out / "mesh.ply").exists() and not (out / "report.html").exists()


def test_resume_with_odometry_init_is_bit_exact(seq, cli, tmp_path, monkeypatch):
    """``tracking.init: odometry`` (the cpu preset's) starts each frame from the previous frame's images: a
    resumed run reads that frame again, so it ends bit for bit like an uncut run; the init is not a no-op."""
    odo = tmp_path / "odometry.yaml"
    odo.write_text(yaml.safe_dump({**RULES, "tracking": {**RULES["tracking"], "init": "odometry"}}))
    ref, out, _ = _whole_and_cut(seq, odo, cli, tmp_path, monkeypatch)
    monkeypatch.undo()
    code, err = cli("run", seq, "--resume", out)
    assert code == 0, err
    assert (out / "trajectory.txt").read_bytes() == (ref / "trajectory.txt").read_bytes()
    vel = tmp_path / "velocity.yaml"
    vel.write_text(yaml.safe_dump({**RULES, "tracking": {**RULES["tracking"], "init": "velocity"}}))
    plain = tmp_path / "plain"
    code, err = cli("run", seq, "--frames", "0:10", "--out", plain, "--config", vel, *QUIET)
    assert code == 0, err
    assert (plain / "trajectory.txt").read_bytes() != (ref / "trajectory.txt").read_bytes()  # it was used


def test_sigterm_stops_at_a_frame_too(seq, rules, cli, tmp_path, monkeypatch):
    out = tmp_path / "t"
    _signal_at(monkeypatch, 3, signal.SIGTERM)
    code, err = cli("run", seq, "--frames", "0:10", "--out", out, "--config", rules, *QUIET)
    assert code == 143 and "terminated: stopped at frame 3 of 10" in err and "--resume" in err
    assert folder_state(out).next_frame == 3


def test_stopped_while_writing_outputs_is_finished_by_resume(seq, rules, cli, tmp_path, monkeypatch):
    out = tmp_path / "m"

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline, "_mesh", interrupted)
    code, err = cli("run", seq, "--frames", "0:4", "--out", out, "--config", rules, "--quiet")
    assert code == 130
    assert folder_state(out).kind == "outputs" and not (out / "run.json").exists()
    code, err = cli("run", seq, "--frames", "0:4", "--out", out, "--config", rules, "--quiet")
    assert code == 2 and f"finish them with `slc2 run --resume {out}`" in err
    code, err = cli("report", out)
    assert code == 2 and "stopped before its outputs were written" in err and "--resume" in err
    monkeypatch.undo()
    code, err = cli("run", seq, "--resume", out)
    assert code == 0, err
    assert "finishing the outputs" not in err  # --quiet held
    for name in ("run.json", "mesh.ply", "metrics.json", "report.html", "trajectory.txt"):
        assert (out / name).is_file(), name
    rep = json.loads((out / "run.json").read_text())
    assert rep["frames"] == 4 and rep["frames_run"] == 4 and len(rep["commands"]) == 2
    assert folder_state(out).kind == "complete"


def test_bad_frame_mid_run_is_saved_and_resumes_past_it(seq, rules, cli, tmp_path):
    scene = _copy(seq, tmp_path)
    _zero_depth(scene, 5)
    out = tmp_path / "b"
    code, err = cli("run", scene, "--frames", "0:8", "--out", out, "--config", rules, *QUIET)
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "frame 5: no valid depth" in err and "the run is saved at frame 5" in err
    assert f"slc2 run --resume {out} --skip-bad-frames" in err
    assert folder_state(out).next_frame == 5
    code, err = cli("run", scene, "--resume", out, "--skip-bad-frames")
    assert code == 0, err
    assert "warning: skipped frame 5" in err and "1 frame skipped" in err
    rep = json.loads((out / "run.json").read_text())
    assert rep["frames"] == 7 and rep["frames_skipped"] == 1 and rep["skipped"][0]["source_index"] == 5


def test_failure_before_the_first_checkpoint_leaves_nothing(seq, rules, cli, tmp_path):
    """A depth scale 1000x off: the start names depth_scale and the value that fits, frame 0 then fails, and
    the run removes what it wrote, so the same command works once the data is fixed."""
    scene = _copy(seq, tmp_path)
    meta = json.loads((scene / "scene.json").read_text())
    good = meta["depth_scale"]
    meta["depth_scale"] = good / 1000
    (scene / "scene.json").write_text(json.dumps(meta))
    out = tmp_path / "deep" / "f"
    args = ("run", scene, "--frames", "0:3", "--out", out, "--config", rules, "--no-mesh", "--no-report")
    code, err = cli(*args)
    assert code == 2
    assert f"depth_scale {good:g} would give" in err and "is the dataset's depth_scale right?" in err
    assert not out.exists() and not out.parent.exists()
    meta["depth_scale"] = good
    (scene / "scene.json").write_text(json.dumps(meta))
    # what a killed run before its first checkpoint leaves (config.yaml) is no obstacle either
    out.mkdir(parents=True)
    (out / "config.yaml").write_text("stale: true\n")
    code, err = cli(*args)
    assert code == 0, err
    assert "median" in err and "warning" not in err


@pytest.mark.parametrize("seed", ["-1", "9223372036854775807", "99999999999999999999999"])
def test_seeds_out_of_range_are_one_line(seq, cli, tmp_path, seed):
    code, err = cli("run", seq, "--out", tmp_path / "s", "--seed", seed)
    assert code == 2 and "--seed: must be in [0, 2147483647]" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "s").exists()


def test_disk_full_while_checkpointing_names_the_file_and_stays_resumable(seq, rules, cli, tmp_path, monkeypatch):
    from slc2.app import checkpoint

    out = tmp_path / "d"
    real, calls = checkpoint.torch.save, []

    def full(obj, f, *a, **k):
        calls.append(f)
        if len(calls) == 2:  # the final checkpoint; the one after frame 0 is written
            try:
                raise OSError(28, "No space left on device")
            except OSError as exc:  # torch.save's writer reports it as two chained RuntimeErrors
                raise RuntimeError("[enforce fail at inline_container.cc] . PytorchStreamWriter failed "
                                   "writing file data/0: file write failed") from exc
        return real(obj, f, *a, **k)

    monkeypatch.setattr(checkpoint.torch, "save", full)
    code, err = cli("run", seq, "--frames", "0:4", "--out", out, "--config", rules, *QUIET)
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "no space left on device" in err and "MB free under" in err and "checkpoint.pt" in err
    assert f"the run is saved at frame 1: free some space and run `slc2 run --resume {out}`" in err
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temp file left
    monkeypatch.undo()
    code, err = cli("run", seq, "--resume", out)
    assert code == 0, err


def test_frame_ranges_threads_and_missing_gt_are_named(seq, rules, cli, tmp_path):
    scene = _copy(seq, tmp_path)
    code, err = cli("run", scene, "--frames", "100:140", "--out", tmp_path / "x", "--config", rules, "--preset",
                    "paper", *QUIET)
    assert code == 2 and "has 12 frames" in err and "bad-frame" not in err
    assert "--preset paper is Co-SLAM's GPU setting" in err and not (tmp_path / "x").exists()
    traj = (scene / "traj.txt").read_text().splitlines()
    traj[9] = " ".join(["nan"] * 16)
    (scene / "traj.txt").write_text("\n".join(traj) + "\n")
    out = tmp_path / "r"
    code, err = cli("run", scene, "--frames", "8:1000", "--threads", "1000", "--out", out, "--config", rules,
                    "--no-mesh", "--no-report")
    assert code == 0, err
    assert "--frames 8:1000 reaches past the sequence's 12 frames: running 8:12" in err
    assert "--threads 1000 is more than this machine's" in err
    assert "1 of the 4 frames have no valid ground-truth pose" in err and "(1 frame without GT left out)" in err
    rep = json.loads((out / "run.json").read_text())
    assert rep["threads"] <= (os.cpu_count() or 1) and rep["metrics"]["frames_without_gt"] == 1


def test_progress_shows_the_time_left(capsys, monkeypatch):
    prog = pipeline.Progress(100, quiet=False, every=10, start=20)
    monkeypatch.setattr(pipeline.time, "perf_counter", lambda: prog.t0 + 8.0)
    prog.update(40, 0.5)  # 20 frames in 8 s: 2.5 fps, 60 to go
    assert "frame 40/100 2.50 fps ETA 24 s" in capsys.readouterr().err
    assert pipeline.format_duration(185) == "3 min 05 s" and pipeline.format_duration(3725) == "1 h 02 min"
