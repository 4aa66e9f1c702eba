"""Bad or odd inputs a new user tries, run as the real command (a subprocess of this checkout's code): each
must end with exit status 2 and one stderr line naming the culprit, no traceback, nothing left behind."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _env() -> dict:
    """This checkout's code first on the path, whatever slc2 the interpreter has installed."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "python"), env.get("PYTHONPATH", "")])
    return env


def slc2(*args: str, cwd: Path | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "slc2", *args], capture_output=True, text=True, env=_env(),
                          cwd=cwd, timeout=timeout)


def assert_user_error(run: subprocess.CompletedProcess, *culprits: str) -> str:
    """Exit 2, exactly one stderr line naming every culprit, no traceback; returns the line."""
    assert run.returncode == 2, (run.returncode, run.stderr)
    assert "Traceback" not in run.stderr, run.stderr
    lines = run.stderr.splitlines()
    assert len(lines) == 1, run.stderr
    for c in culprits:
        assert c in lines[0], (c, lines[0])
    return lines[0]


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


# ---------------------------------------------------------------------------------------------- synth
@pytest.mark.parametrize("args, culprit", [
    (["--seed", "-5"], "--seed must be >= 0, got -5"),
    (["--frames", "-1"], "--frames must be >= 2, got -1"),
    (["--frames", "0"], "--frames must be >= 2, got 0"),
    (["--rooms", "0"], "--rooms must be >= 1, got 0"),
    (["--ssaa", "0"], "--ssaa must be >= 1, got 0"),
    (["--size", "0x0"], "--size: width and height must be >= 8, got 0x0"),
    (["--noise", "holes=2"], "--noise: holes must be in [0, 0.5], got 2"),
    (["--noise", "depth_sigma=-1"], "--noise: depth_sigma must be in [0, 10], got -1"),
    (["--noise", "grazing_deg=100"], "--noise: grazing_deg must be in [0, 90], got 100"),
    (["--noise", "color_sigma=1000"], "--noise: color_sigma must be in [0, 64], got 1000"),
    (["--rooms", "100000"], "--rooms 100000"),  # ~4 TB: refused on any machine
    # 5 TB of output (or, on a small machine, 2.6 GB of memory): refused from the estimates, before writing
    (["--frames", "2000000", "--size", "1000x1000"], "--frames 2000000"),
])
def test_synth_option_out_of_range(tmp_path, args, culprit):
    line = assert_user_error(slc2("synth", "--out", str(tmp_path / "s"), "--quiet", *args), culprit)
    if "100000" in args:
        assert "GB of memory" in line
    if "2000000" in args:
        assert "GB of memory" in line or "writes about 5000.0 GB" in line  # refused before allocating
    assert leftovers(tmp_path) == []


def test_synth_out_is_a_file_or_empty_or_unwritable(tmp_path):
    f = tmp_path / "a_file"
    f.write_text("x")
    assert_user_error(slc2("synth", "--out", str(f), "--quiet"), f"--out: {f} is a file")
    assert_user_error(slc2("synth", "--out", "", "--quiet"), "--out: empty path")
    assert_user_error(slc2("synth", "--out", str(f / "sub"), "--quiet"), f"--out: {f} is a file")
    if Path("/proc").is_dir():  # writable for no one, not even root
        assert_user_error(slc2("synth", "--out", "/proc/slc2-scene", "--quiet"), "--out: folder /proc is not writable")
    assert leftovers(tmp_path) == ["a_file"]


def _default_sigint() -> None:
    # A shell's background job starts with SIGINT ignored, and Python keeps an ignored SIGINT ignored: give
    # the child the default, which Python turns into KeyboardInterrupt, as a terminal user's process has.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.parametrize("sig, status, word", [(signal.SIGTERM, 128 + 15, "terminated"),
                                               (signal.SIGINT, 130, "interrupted")])
def test_synth_signal_cleans_up_its_temp_folder(tmp_path, sig, status, word):
    # into folders that do not exist yet: they are made, and removed again with the temp folder
    proc = subprocess.Popen([sys.executable, "-m", "slc2", "synth", "--out", str(tmp_path / "a" / "b" / "s"),
                             "--frames", "2000", "--size", "64x48", "--quiet"], stderr=subprocess.PIPE, text=True,
                            env=_env(), preexec_fn=_default_sigint)
    deadline = time.time() + 600  # guards against a hang only: a loaded machine may start slowly
    while time.time() < deadline and not any(tmp_path.glob("a/b/.s.tmp-*/results/depth000001.png")):
        time.sleep(0.05)  # until frames are being written
    assert any(tmp_path.glob("a/b/.s.tmp-*/results/depth000001.png"))
    proc.send_signal(sig)
    err = proc.communicate(timeout=120)[1]
    assert proc.returncode == status, err
    assert "Traceback" not in err and err.strip() == f"slc2 synth: {word}"
    assert leftovers(tmp_path) == []


# ---------------------------------------------------------------------------------------------- pgo, demo
def _tiny_g2o(path: Path) -> Path:
    info = " ".join(["1 0 0 0 0 0", "1 0 0 0 0", "1 0 0 0", "1 0 0", "1 0", "1"])
    path.write_text("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nVERTEX_SE3:QUAT 1 1 0 0 0 0 0 1\n"
                    "VERTEX_SE3:QUAT 2 2 0 0 0 0 0 1\n"
                    f"EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 {info}\nEDGE_SE3:QUAT 1 2 1 0 0 0 0 0 1 {info}\nFIX 0\n")
    return path


def test_pgo_out_checked_before_optimising(tmp_path):
    g = _tiny_g2o(tmp_path / "in.g2o")
    assert_user_error(slc2("pgo", str(g), "--out", str(tmp_path / "no" / "o.g2o")), "--out", "does not exist")
    assert_user_error(slc2("pgo", str(g), "--out", str(tmp_path)), f"--out: {tmp_path} is a folder")
    assert_user_error(slc2("pgo", str(g), "--out", ""), "--out: empty path")
    if Path("/proc").is_dir():
        run = slc2("pgo", str(g), "--out", "/proc/o.g2o")
        assert_user_error(run, "--out: folder /proc is not writable")
        assert run.stdout == ""  # refused before optimising, not after
    assert leftovers(tmp_path) == ["in.g2o"]


def test_demo_out_is_a_file_or_unwritable(tmp_path):
    f = tmp_path / "a_file"
    f.write_text("x")
    assert_user_error(slc2("demo", "--out", str(f)), f"--out: {f} is a file")
    if Path("/proc").is_dir():
        assert_user_error(slc2("demo", "--out", "/proc/d"), "--out: folder /proc is not writable")
    assert leftovers(tmp_path) == ["a_file"]


# ---------------------------------------------------------------------------------------------- pipes
def _closed_pipe(*args: str) -> subprocess.CompletedProcess:
    """Run with stdout a pipe whose reader has gone (``| head`` after its line), as a shell would."""
    proc = subprocess.Popen([sys.executable, "-m", "slc2", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=_env())
    proc.stdout.close()  # before the command has written anything: its write gets EPIPE
    err = proc.stderr.read()
    proc.wait(timeout=300)
    return subprocess.CompletedProcess(proc.args, proc.returncode, "", err)


def test_info_into_a_closed_pipe_is_quiet():
    run = _closed_pipe("info", "--json")
    assert "Traceback" not in run.stderr and "BrokenPipe" not in run.stderr, run.stderr
    assert run.returncode == 128 + signal.SIGPIPE


# ---------------------------------------------------------------------------------------------- eval traj
def _tum(path: Path, n: int, stamp=lambda k: k / 30.0) -> Path:
    rows = [f"{stamp(k):.6f} {0.1 * k:.6f} {np.sin(k / 5):.6f} 0 0 0 0 1" for k in range(n)]
    path.write_text("\n".join(rows) + "\n")
    return path


def test_traj_estimate_is_a_folder(tmp_path):
    gt = _tum(tmp_path / "gt.txt", 20)
    assert_user_error(slc2("eval", "traj", str(tmp_path), str(gt)), f"{tmp_path}: is a folder, expected a TUM")


def test_traj_plot_into_a_missing_folder_names_the_option_not_a_temp_file(tmp_path):
    gt = _tum(tmp_path / "gt.txt", 20)
    line = assert_user_error(slc2("eval", "traj", str(gt), str(gt), "--plot", str(tmp_path / "no" / "x.png")),
                             "--plot", str(tmp_path / "no"), "does not exist")
    assert "x.png_" not in line
    assert leftovers(tmp_path) == ["gt.txt"]


def test_traj_stamps_that_barely_match_are_refused(tmp_path):
    # an estimate stamped 0, 1, 2, ... against stamps k/30 pairs only every 30th pose
    gt = _tum(tmp_path / "gt.txt", 300)
    est = _tum(tmp_path / "est.txt", 300, stamp=float)
    run = slc2("eval", "traj", str(est), str(gt))
    assert_user_error(run, "10 of 300 estimate poses", "--assoc index", "--max-diff")
    assert run.stdout == ""


def test_traj_delta_too_long_and_bad_ranges(tmp_path):
    gt = _tum(tmp_path / "gt.txt", 20)
    assert_user_error(slc2("eval", "traj", str(gt), str(gt), "--delta", "5000"), "--delta 5000 must be smaller")
    assert_user_error(slc2("eval", "traj", str(gt), str(gt), "--delta", "0"), "--delta must be >= 1, got 0")
    assert_user_error(slc2("eval", "traj", str(gt), str(gt), "--max-diff", "-1"), "--max-diff must be >= 0")


def test_traj_into_a_closed_pipe_is_quiet(tmp_path):
    gt = _tum(tmp_path / "gt.txt", 20)
    run = _closed_pipe("eval", "traj", str(gt), str(gt))
    assert "Traceback" not in run.stderr and "BrokenPipe" not in run.stderr, run.stderr
    assert run.returncode == 128 + signal.SIGPIPE


# ---------------------------------------------------------------------------------------------- datasets
def _seven_scenes(root: Path, n: int = 8) -> Path:
    from PIL import Image

    root.mkdir(parents=True)
    for i in range(n):
        Image.fromarray(np.full((12, 16, 3), 10 * i, np.uint8)).save(root / f"frame-{i:06d}.color.jpg")
        Image.fromarray(np.full((12, 16), 1500, np.uint16)).save(root / f"frame-{i:06d}.depth.png")
        pose = np.eye(4)
        pose[:3, 3] = [0.1 * i, np.sin(i / 5), 0.0]  # the path _tum writes
        np.savetxt(root / f"frame-{i:06d}.pose.txt", pose)
    return root


def test_missing_depth_in_a_7scenes_copy_is_named_not_renumbered(tmp_path):
    seq = _seven_scenes(tmp_path / "seq")
    (seq / "camera-intrinsics.txt").write_text("585 0 320\n0 585 240\n0 0 1\n")
    est = _tum(tmp_path / "est.txt", 8)
    (seq / "frame-000005.depth.png").unlink()
    assert_user_error(slc2("eval", "traj", str(est), str(seq)), "frame-000005.depth.png: file not found")
    (seq / "frame-000005.color.jpg").unlink()
    (seq / "frame-000005.pose.txt").unlink()  # the whole frame gone: still a gap, not a shift
    assert_user_error(slc2("eval", "traj", str(est), str(seq)), "frame-000005.color.jpg: file not found")


def test_7scenes_without_intrinsics_file_says_so_once(tmp_path):
    seq = _seven_scenes(tmp_path / "seq")
    est = _tum(tmp_path / "est.txt", 8)
    run = slc2("eval", "traj", str(est), str(seq), "--json")
    assert run.returncode == 0, run.stderr
    lines = run.stderr.splitlines()
    assert lines == [f"slc2 eval: warning: {seq / 'camera-intrinsics.txt'} not found: using the published 7-Scenes "
                     "intrinsics fx=fy=585, cx=320, cy=240"]
    assert json.loads(run.stdout)["ate_rmse_m"] < 1e-6


# ---------------------------------------------------------------------------------------------- eval loops
@pytest.mark.parametrize("args, culprit", [
    (["--method", "orb-bow", "--vocab", "0"], "--vocab must be >= 1, got 0"),
    (["--stride", "0"], "--stride must be >= 1, got 0"),
    (["--max-frames", "0"], "--max-frames must be >= 1, got 0"),
    (["--keyframe-every", "0"], "--keyframe-every must be >= 1, got 0"),
    (["--exclude-window", "-1"], "--exclude-window must be >= 0, got -1"),
    (["--place-overlap", "0"], "--place-overlap must be in (0, 1], got 0"),
    (["--true-dist", "0"], "--true-dist must be > 0, got 0"),
    (["--true-overlap", "1.5"], "--true-overlap must be in (0, 1], got 1.5"),
    (["--place-spacing", "-1"], "--place-spacing must be >= 0, got -1"),
    (["--criterion", "overlaps"], "argument --criterion: invalid choice: 'overlaps'"),
])
def test_loops_option_out_of_range(tmp_path, args, culprit):
    seq = _seven_scenes(tmp_path / "seq")
    assert_user_error(slc2("eval", "loops", str(seq), *args), culprit)


def test_loops_missing_folder_is_the_only_line(tmp_path):
    assert_user_error(slc2("eval", "loops", str(tmp_path / "nope")), str(tmp_path / "nope"), "not found")


def test_loops_bad_ground_truth_names_the_file_and_the_frame_number(tmp_path):
    seq = _seven_scenes(tmp_path / "seq")
    (seq / "camera-intrinsics.txt").write_text("585 0 320\n0 585 240\n0 0 1\n")
    (seq / "frame-000004.pose.txt").unlink()
    # with --stride 2 frame 4 is keyframe 2: the message names the file's own number
    run = slc2("eval", "loops", str(seq), "--stride", "2", "--keyframe-every", "1", "--method", "random")
    assert_user_error(run, "frame-000004.pose.txt: frame 4 (keyframe 2) has no valid ground-truth pose "
                      "(file not found)")


def test_loops_without_true_places_says_so(tmp_path):
    seq = _seven_scenes(tmp_path / "seq")  # a straight line: nothing is revisited
    (seq / "camera-intrinsics.txt").write_text("20 0 8\n0 20 6\n0 0 1\n")
    run = slc2("eval", "loops", str(seq), "--keyframe-every", "1", "--true-dist", "0.05", "--method", "random",
               "--json")
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout)
    assert out["positives"] == 0 and out["methods"]["random"]["f1"] == 0.0
    assert "warning: no query has a true place" in run.stderr and "Traceback" not in run.stderr


# ---------------------------------------------------------------------------------------------- eval mesh
def _ply(path: Path) -> Path:
    path.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
                    "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
                    "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    return path


@pytest.mark.parametrize("args, culprit", [
    (["--samples", "0"], "--samples must be >= 1, got 0"),
    (["--threshold", "0"], "--threshold must be > 0, got 0"),
    (["--cull-stride", "0"], "--cull-stride must be >= 1, got 0"),
    (["--samples", "100000000000000"], "--samples 100000000000000 needs about"),  # 60 PB: refused, not OOM-killed
])
def test_mesh_option_out_of_range(tmp_path, args, culprit):
    m = _ply(tmp_path / "m.ply")
    assert_user_error(slc2("eval", "mesh", str(m), str(m), *args), culprit)


def test_mesh_bad_file_keeps_stdout_for_the_result(tmp_path):
    m = _ply(tmp_path / "m.ply")
    bad = tmp_path / "bad.ply"
    bad.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1\n")
    run = slc2("eval", "mesh", str(bad), str(m), "--json")
    assert_user_error(run, "bad.ply: not a readable triangle mesh")
    assert run.stdout == ""
    assert_user_error(slc2("eval", "mesh", str(tmp_path), str(m)), f"{tmp_path}: is a folder")


def test_mesh_dataset_missing_is_the_only_line(tmp_path):
    m = _ply(tmp_path / "m.ply")
    assert_user_error(slc2("eval", "mesh", str(m), str(m), "--dataset", str(tmp_path / "nope")),
                      str(tmp_path / "nope"), "not found")


def test_unknown_layout_hints_only_at_what_the_command_can_do(tmp_path):
    # the Python-only "pass kind=" / "pass K=" hints meant nothing to a command-line user
    (tmp_path / "scene" / "seq-01").mkdir(parents=True)
    _seven_scenes(tmp_path / "scene" / "seq-02")
    gt = _tum(tmp_path / "gt.txt", 5)
    line = assert_user_error(slc2("eval", "traj", str(gt), str(tmp_path / "scene")), "unknown dataset layout",
                             "give one of them: seq-02")
    assert "pass kind" not in line


def test_tum_folder_without_camera_name(tmp_path):
    seq = tmp_path / "my_tum_copy"
    seq.mkdir()
    (seq / "rgb.txt").write_text("0.0 rgb/0.png\n")
    (seq / "depth.txt").write_text("0.0 depth/0.png\n")
    gt = _tum(tmp_path / "gt.txt", 5)
    line = assert_user_error(slc2("eval", "traj", str(gt), str(seq)), "unknown TUM camera", "freiburg1/2/3")
    assert "pass camera" not in line


def test_replica_without_intrinsics_names_the_file_to_add(tmp_path):
    from PIL import Image

    res = tmp_path / "room" / "results"
    res.mkdir(parents=True)
    for i in range(3):
        Image.fromarray(np.zeros((12, 16, 3), np.uint8)).save(res / f"frame{i:06d}.jpg")
        Image.fromarray(np.full((12, 16), 6553, np.uint16)).save(res / f"depth{i:06d}.png")
    (tmp_path / "room" / "traj.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n" * 3)
    gt = _tum(tmp_path / "gt.txt", 3)
    line = assert_user_error(slc2("eval", "traj", str(gt), str(tmp_path / "room")), "add cam_params.json")
    assert "pass K" not in line


def test_interruption_found_through_an_import_error():
    # a signal that lands inside a C extension's import surfaces as ImportError raised from our exception
    from slc2.cli import _interruption

    try:
        try:
            raise SystemExit(143)
        except SystemExit as inner:
            raise ImportError("initialization failed") from inner
    except ImportError as exc:
        assert isinstance(_interruption(exc), SystemExit) and _interruption(exc).code == 143
    assert _interruption(ValueError("x")) is None


@pytest.mark.parametrize("args, culprit", [
    (["synth", "--out", "x", "--frames", "abc"], "slc2 synth: error: argument --frames: invalid int value: 'abc'"),
    (["eval", "traj", "a.txt"], "slc2 eval traj: error: the following arguments are required: gt"),
    (["eval", "loops", "d", "--no-such-option"], "unrecognized arguments: --no-such-option"),
])
def test_argument_errors_are_one_line(tmp_path, args, culprit):
    assert_user_error(slc2(*args, cwd=tmp_path), culprit, "--help")
    assert leftovers(tmp_path) == []


# ---------------------------------------------------------------------------------------------- wrong pairings
def _fake_run(folder: Path, dataset: Path, n: int = 8) -> Path:
    """A run folder as far as the eval commands look before loading it: run.json (the dataset recorded as
    `slc2 run` records it, absolute) and trajectory.txt (the path _seven_scenes walks, stamped k/30)."""
    folder.mkdir()
    (folder / "run.json").write_text(json.dumps({"dataset": str(dataset.resolve()), "frames": n}))
    _tum(folder / "trajectory.txt", n)
    return folder


def test_loops_with_one_place_warns_that_it_cannot_separate_methods(tmp_path):
    seq = _seven_scenes(tmp_path / "still")
    (seq / "camera-intrinsics.txt").write_text("20 0 8\n0 20 6\n0 0 1\n")
    for i in range(8):  # the camera never moves: every keyframe sees what the first saw, one place
        np.savetxt(seq / f"frame-{i:06d}.pose.txt", np.eye(4))
    run = slc2("eval", "loops", str(seq), "--keyframe-every", "1", "--exclude-window", "0", "--method",
               "random,hsv", "--json")
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout)
    assert out["places"] == 1 and out["positives"] == 7
    assert out["methods"]["random"]["f1"] == out["methods"]["hsv"]["f1"] == 1.0  # why it must be said
    # The camera never moves: every criterion, the overlap one too, holds for every pair.
    assert {c: v["positives"] for c, v in out["criteria"].items()} == {"paper": 7, "strict": 7, "overlap": 7}
    warn = [ln for ln in run.stderr.splitlines() if "warning" in ln]
    assert len(warn) == 1 and "only 1 place (fewer than 3)" in warn[0] and "cannot separate the methods" in warn[0]
    assert "--place-overlap" in warn[0] and "Traceback" not in run.stderr


def test_loops_run_of_another_dataset_is_refused(tmp_path):
    a, b = _seven_scenes(tmp_path / "a"), _seven_scenes(tmp_path / "b")
    run_dir = _fake_run(tmp_path / "run", a)
    # refused before the run is loaded (this fake one could not be) or any frame read
    assert_user_error(slc2("eval", "loops", str(b), "--run", str(run_dir), "--method", "latent"),
                      f"--run: {run_dir} is a run of {a.resolve()}, not of {b}")
    # the recorded folder gone (moved to b, say): a warning, and b's frames are read
    a.rename(tmp_path / "a-moved")
    r = slc2("eval", "loops", str(b), "--run", str(run_dir), "--method", "latent")
    assert r.stderr.splitlines()[0] == (f"slc2 eval loops: warning: {run_dir} is a run of {a.resolve()}, which no "
                                        f"longer exists (moved?); reading its frames from {b}")
    assert "Traceback" not in r.stderr


def test_traj_of_a_run_against_another_dataset_warns(tmp_path):
    a, b = _seven_scenes(tmp_path / "a"), _seven_scenes(tmp_path / "b")  # the same stamps: they line up
    for seq in (a, b):
        (seq / "camera-intrinsics.txt").write_text("585 0 320\n0 585 240\n0 0 1\n")
    est = _fake_run(tmp_path / "run", a) / "trajectory.txt"
    ok = slc2("eval", "traj", str(est), str(a), "--json")
    assert ok.returncode == 0 and ok.stderr == "", ok.stderr
    other = slc2("eval", "traj", str(est), str(b), "--json")
    assert other.returncode == 0, other.stderr
    assert other.stderr.splitlines() == [
        f"slc2 eval traj: warning: {est} is from a run of {a.resolve()} (its run.json), but the ground truth is of "
        f"{b}: another dataset, whose timestamps may line up by chance"]
    assert json.loads(other.stdout)["ate_rmse_m"] < 1e-6  # still evaluated: a warning, not a refusal



def test_traj_ground_truth_file_is_judged_by_the_folder_it_sits_in(tmp_path, capsys):
    from slc2.commands.eval import warn_other_dataset

    a, b = _seven_scenes(tmp_path / "a"), _seven_scenes(tmp_path / "b")
    est = str(_fake_run(tmp_path / "run", a) / "trajectory.txt")
    warn_other_dataset(est, str(_tum(b / "groundtruth.txt", 8)))  # a GT file inside another dataset's folder
    assert f"but the ground truth is of {b}: another dataset" in capsys.readouterr().err
    for gt in (_tum(a / "groundtruth.txt", 8), _tum(tmp_path / "gt.txt", 8)):  # its own; one of no dataset
        warn_other_dataset(est, str(gt))
        assert capsys.readouterr().err == ""
    (a / "link").symlink_to(a, target_is_directory=True)  # the same folder by another path
    warn_other_dataset(est, str(a / "link"))
    warn_other_dataset(str(tmp_path / "est.txt"), str(b))  # not a run's trajectory: nothing recorded
    assert capsys.readouterr().err == ""


# ---------------------------------------------------------------------------------------------- dataset files
def test_intrinsics_with_fx_zero_name_the_file_and_key(tmp_path):
    seq = _seven_scenes(tmp_path / "seq")
    (seq / "camera-intrinsics.txt").write_text("0 0 320\n0 585 240\n0 0 1\n")
    est = _tum(tmp_path / "est.txt", 8)
    assert_user_error(slc2("eval", "traj", str(est), str(seq)),
                      f"{seq / 'camera-intrinsics.txt'}: fx (row 1, column 1): must be > 0, got 0")


def test_empty_dataset_folder_says_it_is_empty(tmp_path):
    (tmp_path / "empty").mkdir()
    est = _tum(tmp_path / "est.txt", 8)
    assert_user_error(slc2("eval", "traj", str(est), str(tmp_path / "empty")),
                      f"{tmp_path / 'empty'}: dataset folder is empty (no files in it)")
    out = tmp_path / "out"
    assert_user_error(slc2("run", str(tmp_path / "empty"), "--out", str(out)), "dataset folder is empty")
    assert leftovers(tmp_path) == ["empty", "est.txt"]


def test_run_config_with_a_yaml_slip_names_file_line_and_column(tmp_path):
    seq = _seven_scenes(tmp_path / "seq")
    cfg = tmp_path / "mine.yaml"
    cfg.write_text("tracking:\n  iters: 3\n mapping:\n    iters: 2\n")  # line 3: one space, not two
    line = assert_user_error(slc2("run", str(seq), "--config", str(cfg), "--out", str(tmp_path / "out")),
                             f"{cfg}: line 3, column 2: not valid YAML (")
    assert line.startswith("slc2 run: error: ")
    assert leftovers(tmp_path) == ["mine.yaml", "seq"]
