"""The SLAM core: tracking accuracy on a fitted map, an end-to-end run, the GT-leak guard, bit-exact resume,
configuration validation."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from _slam_helpers import FAST, RULES, NoGT

from slc2.data import open_dataset
from slc2.data.synth import SynthConfig, synthesize
from slc2.geometry.lie import se3_exp_matrix, skew
from slc2.slam.config import ConfigError, load_config
from slc2.slam.frames import SLAMView, to_tensors
from slc2.app.pipeline import RunOptions, run_slam
from slc2.slam.system import SLAM
from slc2.slam.tracker import track_frame

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    return synthesize(tmp_path_factory.mktemp("slam") / "seq", SynthConfig(seed=2, frames=30, width=80, height=60))


def test_se3_exp_matrix_matches_matrix_exponential():
    torch.manual_seed(0)
    for s in (1e-7, 1e-3, 0.3, 2.0):
        xi = torch.randn(6, 6, dtype=torch.float64) * s
        a = torch.zeros(6, 4, 4, dtype=torch.float64)
        a[:, :3, :3] = skew(xi[:, 3:])
        a[:, :3, 3] = xi[:, :3]
        assert torch.allclose(se3_exp_matrix(xi), torch.linalg.matrix_exp(a), atol=1e-12)


def _pose_error(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    d = np.linalg.inv(a) @ b
    ang = math.degrees(math.acos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(d[:3, 3])), ang


@pytest.mark.slow
def test_tracking_recovers_a_perturbed_pose(seq):
    """Map fitted to frame 0 only; frame 0 re-tracked from a pose 3 cm / 1.5 degrees off."""
    torch.manual_seed(0)
    # 300 mapping iterations (was 600: the same checks, measured here with wider margins at 300: floor 0.22 cm /
    # 0.07 deg, recovered to 1.15 cm / 0.24 deg of 2.9 cm / 1.45 deg; at 600 0.41 cm / 0.08, 1.43 cm / 0.30 deg).
    cfg = load_config("cpu", overrides={"mapping": {"first_iters": 300}})
    ds = open_dataset(seq, max_frames=1)
    slam = SLAM(SLAMView(ds), cfg, seed=0)
    slam.step()
    ft = to_tensors(ds[0])
    true = slam.pose(0)
    delta = se3_exp_matrix(torch.tensor([0.02, -0.015, 0.015, 0.01, -0.02, 0.012]))
    start = true @ delta
    t0, r0 = _pose_error(true.double().numpy(), start.double().numpy())
    assert t0 > 0.025 and r0 > 1.0
    for p in slam.field.parameters():
        p.grad = None
    tcfg = load_config("cpu", overrides={"tracking": {"iters": 60, "extra_iters": 0, "rays": 512,
                                                      "converge_tol": 0.0}}).tracking
    # Where the map puts the frame: tracked from the true pose itself. Where a map of one 80x60 frame has its
    # optimum depends on the CPU's rounding (tracking from the true pose lands 1.6 cm from it on a VM without
    # AVX-512; from the perturbed pose 0.35 cm on an AVX-512 VM), so tracking from 3 cm / 1.5 degrees off must
    # land where the map puts the frame and recover most of the offset.
    floor = track_frame(slam.field, ft, true, tcfg, cfg.sampling, cfg.loss, cfg.sharpness, cfg.truncation, slam.gen)
    res = track_frame(slam.field, ft, start, tcfg, cfg.sampling, cfg.loss, cfg.sharpness, cfg.truncation, slam.gen)
    t1, r1 = _pose_error(true.double().numpy(), res.c2w.double().numpy())
    tf, rf = _pose_error(floor.c2w.double().numpy(), res.c2w.double().numpy())
    assert tf < 0.01 and rf < 0.5, (tf, rf)
    assert t1 < 0.7 * t0 and r1 < 0.35 * r0, (t1, t0, r1, r0)
    assert res.loss < res.first_loss
    # Tracking never touched the map.
    assert all(p.grad is None for p in slam.field.parameters())


@pytest.mark.slow
def test_run_end_to_end(seq, tmp_path):
    out = tmp_path / "run"
    cfgfile = tmp_path / "fast.yaml"
    import yaml

    cfgfile.write_text(yaml.safe_dump(FAST))
    rep = run_slam(RunOptions(dataset=str(seq), out=str(out), config=str(cfgfile), quiet=True, align_first_gt=True))
    for name in ("trajectory.txt", "keyframes.txt", "mesh.ply", "mesh_semantic.ply", "config.yaml",
                 "trajectory.png", "run.json", "metrics.json", "checkpoint.pt"):
        assert (out / name).is_file(), name
    run = json.loads((out / "run.json").read_text())
    for key in ("fps", "seconds", "frames", "frames_skipped", "peak_rss_mb", "phases", "bounds_source",
                "backends", "versions"):
        assert key in run
    assert run["frames"] == 30 and run["frames_skipped"] == 0 and run["keyframes"] == 6
    assert run["bounds_source"] == "dataset"  # synthetic bounds, usable under --align-first-gt
    # The scene's own box is tight around its walls: a few cm of pose error puts some wall points outside.
    assert 0.0 <= run["out_of_bounds_fraction"] < 0.1
    m = json.loads((out / "metrics.json").read_text())
    assert m["frames"] == 30
    # Recorded on this run (2026-12-21, AMD EPYC without AVX-512), seeds 0 / 1 / 2: ATE 5.97 / 4.35 / 5.80 cm,
    # unaligned (started at GT frame 0) 7.39 / 5.22 / 8.01 cm. The camera moves slowly over 30 frames, so the
    # aligned ATE hardly tells tracking from none (2 tracking iterations a frame: 4.54 cm); the unaligned error
    # does (18.3 cm), and a map without its SDF loss is off in both (42 / 70 cm). Bounds: the unaligned error at
    # 1.5x the worst seed; the aligned one kept at its earlier 8 cm (1.34x the worst seed).
    assert m["ate_rmse_cm"] < 8.0, m
    assert m["ate_rmse_cm_unaligned"] < 12.0, m
    lines = [l for l in (out / "trajectory.txt").read_text().splitlines() if not l.startswith("#")]
    assert len(lines) == 30
    stamps = np.array([float(l.split()[0]) for l in lines])
    assert np.allclose(stamps, open_dataset(seq).timestamps())
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(out / "mesh.ply"))
    v = np.asarray(mesh.vertices)
    assert len(v) > 100 and len(mesh.triangles) > 100
    lo, hi = np.array(run["bounds"])
    assert (v >= lo - 0.1).all() and (v <= hi + 0.1).all()
    assert mesh.has_vertex_colors()
    # Recorded 26.2 % of the GT surface within 5 cm, accuracy 8.1 cm (seed 0): half and twice that.
    assert "mesh" in m and m["mesh"]["completion_ratio_pct"] > 13.0 and m["mesh"]["accuracy_cm"] < 16.0, m["mesh"]


@pytest.mark.parametrize("align_first", [False, True])
def test_slam_never_reads_ground_truth(seq, align_first):
    ds = open_dataset(seq, max_frames=12)
    guarded = NoGT(ds, allow_first=align_first)
    # The least budget: GT access does not depend on it, every stage (tracking, BA, keyframes, loops) still runs.
    slam = SLAM(SLAMView(guarded, align_first_gt=align_first), load_config("cpu", overrides=RULES), seed=0)
    while slam.next_frame < len(ds):
        slam.step()
    assert slam.poses().shape == (12, 4, 4)
    assert guarded.first_reads == (1 if align_first else 0)
    if align_first:
        assert np.allclose(slam.poses()[0], ds[0].pose, atol=1e-6)
    else:
        assert np.allclose(slam.poses()[0], np.eye(4))


def test_resume_gives_the_same_trajectory_bit_for_bit(seq, tmp_path, monkeypatch):
    import yaml

    cfgfile = tmp_path / "c.yaml"
    # Bit-exactness does not depend on the budget: the least one (tracking, BA every 5th frame, keyframes).
    cfgfile.write_text(yaml.safe_dump({**RULES, "checkpoint_every": 10}))
    common = dict(dataset=str(seq), config=str(cfgfile), quiet=True, frames=(0, 20), mesh=False)
    run_slam(RunOptions(out=str(tmp_path / "full"), **common))

    real_step = SLAM.step

    def crashing(self, *a, **k):
        if self.next_frame == 15:
            raise KeyboardInterrupt
        return real_step(self, *a, **k)

    monkeypatch.setattr(SLAM, "step", crashing)
    with pytest.raises(KeyboardInterrupt):
        run_slam(RunOptions(out=str(tmp_path / "cut"), **common))
    cut = tmp_path / "cut"
    assert (cut / "checkpoint.pt").is_file() and not (cut / "trajectory.txt").exists()
    assert not [p for p in cut.iterdir() if p.name.startswith(".")]  # no temp files left
    ck = torch.load(cut / "checkpoint.pt", weights_only=True)
    assert ck["state"]["next_frame"] == 10
    monkeypatch.setattr(SLAM, "step", real_step)
    rep = run_slam(RunOptions(out=str(cut), resume=True, **common))
    assert rep["resumed"]
    assert (cut / "trajectory.txt").read_bytes() == (tmp_path / "full" / "trajectory.txt").read_bytes()


def test_config_validation_names_the_key(tmp_path):
    with pytest.raises(ConfigError, match=r"tracking\.itres: unknown key"):
        load_config("cpu", overrides={"tracking": {"itres": 3}})
    with pytest.raises(ConfigError, match=r"mapping\.rays: must be >= 1"):
        load_config("cpu", overrides={"mapping": {"rays": 0}})
    with pytest.raises(ConfigError, match=r"field\.hidden: expected an integer"):
        load_config("cpu", overrides={"field": {"hidden": "wide"}})
    with pytest.raises(ConfigError, match="preset"):
        load_config("fast")
    bad = tmp_path / "bad.yaml"
    bad.write_text("tracking: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config("cpu", bad)
    for preset in ("cpu", "paper"):
        cfg = load_config(preset)
        assert cfg.sampling.n_surface == 11


def _cli(*args, cwd=None):
    env = {"PYTHONPATH": str(ROOT / "python"), "PATH": "/usr/bin:/bin"}
    import os

    env.update({k: v for k, v in os.environ.items() if k.startswith("SLC2_")})
    return subprocess.run([sys.executable, "-m", "slc2", *args], capture_output=True, text=True, env=env, cwd=cwd)


def test_cli_bad_inputs(seq, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("mapping:\n  raysx: 3\n")
    cases = [
        (["run", str(seq), "--config", str(bad), "--out", str(tmp_path / "o1")], "mapping.raysx"),
        (["run", str(tmp_path / "nope"), "--out", str(tmp_path / "o2")], "nope"),
        (["run", str(seq), "--frames", "5:2", "--out", str(tmp_path / "o3")], "--frames"),
        (["run", str(seq), "--resume", str(tmp_path / "o4")], "checkpoint"),
    ]
    for args, needle in cases:
        r = _cli(*args)
        assert r.returncode == 2, (args, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0] and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "o1").exists() or not any((tmp_path / "o1").iterdir())
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    r = _cli("run", str(seq), "--out", str(tmp_path / "full"))
    assert r.returncode == 2 and "not empty" in r.stderr


def test_nan_depth_frame_is_named(seq, tmp_path):
    ds = open_dataset(seq, max_frames=3)
    f = ds[1]
    f.depth[0, 0] = np.nan
    from slc2.slam.frames import FrameError

    with pytest.raises(FrameError, match="frame 1: depth has NaN"):
        to_tensors(f)


def test_run_reads_no_ground_truth_before_the_metrics(seq, tmp_path, monkeypatch):
    """The whole `run_slam` path (not only the SLAM class): GT poses are touched only by the metrics."""
    import slc2.data
    import slc2.app.pipeline as run_mod

    real_open, real_metrics = slc2.data.open_dataset, run_mod._metrics
    guards = []

    def guarded_open(*a, **k):
        g = NoGT(real_open(*a, **k))
        guards.append(g)
        return g

    def metrics_after_the_loop(ds, *a, **k):
        # The SLAM has finished: from here on (metrics, then the loop plot's GT overlay) GT may be read.
        ds.poses = ds._ds.poses
        return real_metrics(ds._ds, *a, **k)

    monkeypatch.setattr(slc2.data, "open_dataset", guarded_open)
    monkeypatch.setattr(run_mod, "_metrics", metrics_after_the_loop)
    import yaml

    cfgfile = tmp_path / "rules.yaml"
    cfgfile.write_text(yaml.safe_dump(RULES))
    rep = run_slam(RunOptions(dataset=str(seq), out=str(tmp_path / "r"), config=str(cfgfile), quiet=True,
                              frames=(0, 10), mesh=False))
    assert guards and rep["frames"] == 10 and rep["bounds_source"] == "estimate"
    assert rep["metrics"]["frames"] == 10


def test_short_runs_overwrite_and_resume_rules(seq, tmp_path, capsys):
    """In-process through `slc2.cli.main` (the same parser, checks and exit statuses as the command; the
    subprocess tests above cover the tracebacks and the process's exit)."""
    import yaml

    from slc2.cli import main

    def cli(*args) -> tuple[int, str]:
        threads = torch.get_num_threads()  # the preset sets torch's threads for the run
        try:
            code = main(list(args))
        finally:
            torch.set_num_threads(threads)
        return code, capsys.readouterr().err

    out = tmp_path / "o"
    fast = tmp_path / "rules.yaml"  # the rules do not depend on the budget: the least one keeps this test short
    fast.write_text(yaml.safe_dump(RULES))
    # Two frames: too few for an ATE; the run still completes with run.json and no metrics.
    code, err = cli("run", str(seq), "--frames", "0:2", "--out", str(out), "--quiet", "--no-mesh", "--config", str(fast))
    assert code == 0, err
    assert (out / "run.json").is_file() and not (out / "metrics.json").exists()
    # A finished run cannot be resumed; flags that would change it are refused with --resume.
    code, err = cli("run", str(seq), "--resume", str(out))
    assert code == 2 and "complete" in err and len(err.strip().splitlines()) == 1, err
    code, err = cli("run", str(seq), "--resume", str(out), "--frames", "0:5")
    assert code == 2 and "--frames" in err, err
    # --overwrite clears every output of the earlier run (no stale mesh beside a mesh-less run).
    (out / "mesh.ply").write_text("stale")
    code, err = cli("run", str(seq), "--frames", "0:3", "--out", str(out), "--overwrite", "--quiet", "--no-mesh",
                    "--config", str(fast))
    assert code == 0, err
    assert not (out / "mesh.ply").exists()
    assert json.loads((out / "run.json").read_text())["frames"] == 3


@pytest.mark.parametrize("override, key", [
    ({"field": {"n_levels": 0}}, "field.n_levels"),
    ({"loss": {"rgb": float("nan")}}, "loss.rgb"),
    ({"loss": {"sdf": -1.0}}, "loss.sdf"),
    ({"tracking": {"lr_rot": -1.0}}, "tracking.lr_rot"),
    ({"mapping": {"lr_grid": 0.0}}, "mapping.lr_grid"),
    ({"field": {"hidden": 0}}, "field.hidden"),
    ({"sampling": {"perturb": True}}, "sampling.perturb"),
    ({"bounds": {"source": "config", "min": [0, 0, 0], "max": [1, 0, 1]}}, "bounds.max"),
])
def test_config_ranges(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config("cpu", overrides=override)


def test_n_classes_below_the_dataset_is_a_config_error(seq):
    ds = open_dataset(seq, max_frames=1)
    slam = SLAM(SLAMView(ds), load_config("cpu", overrides={**FAST, "field": {"n_classes": 2}}), seed=0)
    with pytest.raises(ConfigError, match="field.n_classes"):
        slam.step()


def test_too_small_bounds_are_reported(seq, tmp_path, capsys):
    import yaml

    cfgfile = tmp_path / "small.yaml"
    cfgfile.write_text(yaml.safe_dump({**FAST, "bounds": {"source": "config", "min": [-0.5, -0.5, 0.0],
                                                          "max": [0.5, 0.5, 1.0]}}))
    rep = run_slam(RunOptions(dataset=str(seq), out=str(tmp_path / "r"), config=str(cfgfile), quiet=True,
                              frames=(0, 5), mesh=False))
    assert rep["bounds_source"] == "config" and rep["out_of_bounds_fraction"] > 0.5
    assert "outside the map bounds" in capsys.readouterr().err
