"""`slc2 eval loops --method latent...`: the loop layer's latent-code VLAD on a finished run under the loop
protocol. A tiny synthetic run that revisits its start; the method reads only the run's estimated poses (every
GT access of the run's dataset raises); the CLI's JSON shape, semantics sources and one-line errors."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import yaml

from _slam_helpers import FAST as BASE_FAST, NoGT

from slc2.data import open_dataset
from slc2.data.synth import SynthConfig, synthesize
from slc2.eval.datasets import load_keyframes
from slc2.eval.latent import LatentMethod, latent_source
from slc2.eval.loops import LoopProtocol, evaluate_loops, evaluation_set_from_frames
from slc2.slam.frames import SLAMView
from slc2.app.pipeline import RunOptions, load_run, run_slam

FAST = {**BASE_FAST,
        # loop closure on with label-free uniform sampling: its place database must hold the very pixels the
        # latent-random method draws for the same frames (the same sampler, the same seeds)
        "loop": {"semantics_source": "random", "samples": 256, "codebook_size": 8, "exclude_recent": 10}}
PROTO = ["--keyframe-every", "5", "--exclude-window", "10", "--true-dist", "0.5", "--true-angle", "35"]


def _proto() -> LoopProtocol:
    return LoopProtocol(keyframe_every=5, exclude_window=10, true_dist_m=0.5, true_angle_deg=35)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A 40-frame synthetic loop (closing near frame 35, 160x120) with masks, its fast run (frames 0:40), and a
    mask-free copy of its first 12 frames with a run of them."""
    import torch

    base = tmp_path_factory.mktemp("latent")
    seq = synthesize(base / "seq", SynthConfig(seed=2, frames=40, width=160, height=120))  # ORB needs 160x120
    cfg = base / "fast.yaml"
    cfg.write_text(yaml.safe_dump(FAST))
    threads = torch.get_num_threads()
    try:
        run_slam(RunOptions(dataset=str(seq), out=str(base / "run"), config=str(cfg), quiet=True, mesh=False,
                            views=0))
        from slc2.data.folder import write_folder

        nomask = base / "nomask"
        write_folder(open_dataset(seq, max_frames=12), nomask)
        shutil.rmtree(nomask / "semantic", ignore_errors=True)
        meta = json.loads((nomask / "intrinsics.json").read_text())
        meta.pop("class_names", None)
        (nomask / "intrinsics.json").write_text(json.dumps(meta))
        run_slam(RunOptions(dataset=str(nomask), out=str(base / "run-nomask"), config=str(cfg), quiet=True,
                            mesh=False, views=0, frames=(0, 8)))
    finally:
        torch.set_num_threads(threads)
    return {"seq": seq, "run": base / "run", "nomask": nomask, "run_nomask": base / "run-nomask"}


@pytest.mark.slow
def test_latent_on_a_run_reads_no_ground_truth(tiny):
    slam, ds = load_run(tiny["run"])
    # the protocol builds its set from GT; the method's side must never touch it
    slam.view = SLAMView(NoGT(ds, who="the latent method"))
    frames = load_keyframes(tiny["seq"], 5)
    proto = _proto()
    es = evaluation_set_from_frames(frames, proto)
    assert es.positives.any()  # the sequence revisits its start
    methods = [LatentMethod(slam, source="auto"), LatentMethod(slam, source="random", name="latent-random"),
               LatentMethod(slam, source="input", name="latent-input"),
               LatentMethod(slam, source="geometric", name="latent-geometric")]
    assert methods[0].source == "rendered"  # the run has SemNet
    out = evaluate_loops(frames, methods, proto)
    assert set(out["methods"]) == {"latent", "latent-random", "latent-input", "latent-geometric"}
    for m in out["methods"].values():
        assert set(m) == {"precision", "recall", "f1", "recall_at", "ms_per_query"}
        assert all(0 <= r <= 1 for r in m["recall_at"]) and m["recall_at"] == sorted(m["recall_at"])
        assert m["ms_per_query"] > 0
    # The codebook came from the method's own place frames, chosen under the estimated poses.
    assert 1 <= len(methods[0].place_positions) < len(frames)
    # Better than chance is asserted on two places below (test_latent_beats_chance_on_two_rooms): this loop has
    # one place, so chance scores 1.0 here.
    # Descriptors are unit VLAD vectors, deterministic per frame; a frame still carrying GT is refused.
    d = methods[0].describe(_strip(frames[3]))
    assert d.shape == (8 * slam.field.grid.n_output_dims,)  # codebook_size x code width
    assert np.linalg.norm(d) == pytest.approx(1.0, abs=1e-5)
    assert np.array_equal(d, methods[0].describe(_strip(frames[3])))
    with pytest.raises(ValueError, match="ground-truth pose"):
        methods[0].describe(frames[3])


@pytest.mark.slow
def test_latent_uses_the_loop_layers_sampler_and_the_estimated_poses(tiny):
    import torch

    from slc2.loop.detector import query_descriptor, sample_frame

    slam, _ = load_run(tiny["run"])
    frames = load_keyframes(tiny["seq"], 5)
    m = LatentMethod(slam, source="random", name="latent-random")
    m.fit([_strip(f) for f in frames])
    db = slam.loops.db
    assert len(db) >= 1
    for p, frame in enumerate(db.frames):  # the run's own place samples: the same pixels, the same points
        got = m._samples(m._pos[slam.view.source_index(frame)])
        assert torch.equal(got.points, db.points[db.group == p])
    # The descriptor is the loop layer's query descriptor at the run's *estimated* pose of that frame ...
    f = _strip(frames[4])
    i = m._pos[f.source_index]
    ft = m._tensors(i)
    s = sample_frame(ft.depth.numpy(), slam.view.K, np.zeros(ft.depth.shape, np.int64), slam.cfg.loop,
                     slam.seed * 1_000_003 + slam.frame_ids[i])
    want = query_descriptor(slam.field, s, torch.from_numpy(slam.poses()[i]).float(), m.centres, slam.cfg.loop)
    np.testing.assert_allclose(m.describe(f), want.numpy(), atol=1e-6)
    # ... so moving that estimate (GT untouched) changes it.
    m._poses[i, :3, 3] += 0.3
    assert np.linalg.norm(m.describe(f) - want.numpy()) > 0.1


def _strip(f):
    import dataclasses

    return dataclasses.replace(f, pose=None)


@pytest.mark.slow
def test_latent_scores_follow_the_estimated_poses_only(tiny):
    """The same run, GT poses of the protocol's frames replaced by garbage after the evaluation set is built:
    the method's scores do not change (it never reads them)."""
    from slc2.eval.loops import score_method, split_frames

    slam, _ = load_run(tiny["run"])
    frames = load_keyframes(tiny["seq"], 5)
    es = evaluation_set_from_frames(frames, _proto())
    places, queries = split_frames(frames, es)
    a = LatentMethod(slam, source="geometric")
    s1, _ = score_method(a, places, queries, es, fit_frames=frames)
    rng = np.random.default_rng(0)
    for f in frames:
        f.pose = rng.normal(size=(4, 4))
    s2, _ = score_method(LatentMethod(slam, source="geometric"), places, queries, es, fit_frames=frames)
    assert np.isfinite(s1[es.candidates]).all() and np.array_equal(s1, s2)


def test_latent_source_names():
    assert latent_source("latent", "geometric") == "geometric"
    assert latent_source("latent-random", "auto") == "random"
    assert latent_source("latent-input", "auto") == "input"
    with pytest.raises(ValueError, match="unknown latent method"):
        latent_source("latent-magic", "auto")


def _cli(*args, cwd=None):
    import slc2

    # The slc2 this process imports (installed package in CI; a source tree with SLC2_NATIVE_DIR in development).
    pkg_parent = os.path.dirname(os.path.dirname(os.path.abspath(slc2.__file__)))
    env = {"PYTHONPATH": pkg_parent, "PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1"}
    env.update({k: v for k, v in os.environ.items() if k.startswith("SLC2_")})
    return subprocess.run([sys.executable, "-m", "slc2", "eval", "loops", *map(str, args)], capture_output=True,
                          text=True, env=env, cwd=cwd, timeout=600)


@pytest.mark.slow
def test_cli_latent_methods_json(tiny):
    r = _cli(tiny["seq"], "--run", tiny["run"], "--method", "random,hsv,latent-random,latent,latent-geometric",
             "--json", *PROTO)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out) == {"places", "queries", "positives", "methods", "criterion", "criteria"} and out["positives"] > 0
    assert out["criteria"]["paper"]["methods"] == out["methods"]
    assert list(out["methods"]) == ["random", "hsv", "latent-random", "latent", "latent-geometric"]
    for m in out["methods"].values():
        assert set(m) == {"precision", "recall", "f1", "recall_at", "ms_per_query"} and len(m["recall_at"]) == 3
    # --semantics-source picks the source of `latent`: geometric gives latent-geometric's figures.
    r2 = _cli(tiny["seq"], "--run", tiny["run"], "--method", "latent", "--semantics-source", "geometric",
              "--json", *PROTO)
    assert r2.returncode == 0, r2.stderr
    got = json.loads(r2.stdout)["methods"]["latent"]
    want = out["methods"]["latent-geometric"]
    assert {k: got[k] for k in ("precision", "recall", "f1", "recall_at")} == \
        {k: want[k] for k in ("precision", "recall", "f1", "recall_at")}


@pytest.mark.slow
def test_cli_all_includes_latent_only_with_a_run(tiny):
    r = _cli(tiny["seq"], "--run", tiny["run"], "--method", "all", "--vocab", "50", "--json", *PROTO)
    assert r.returncode == 0, r.stderr
    assert list(json.loads(r.stdout)["methods"]) == ["random", "hsv", "orb-bow", "latent-random", "latent"]


@pytest.mark.slow
def test_cli_latent_errors(tiny, tmp_path, capsys):
    from slc2.cli import main as cli_main

    seq, run = tiny["seq"], tiny["run"]
    (tmp_path / "empty").mkdir()
    cases = [
        ((seq, "--run", tmp_path / "none", "--method", "latent"), "--run", "run folder not found"),
        ((seq, "--run", tmp_path / "empty", "--method", "latent"), "--run", "checkpoint"),
        # 7-Scenes-like data without masks: `input` cannot be, whether chosen by option or by name
        ((tiny["nomask"], "--run", tiny["run_nomask"], "--method", "latent", "--semantics-source", "input",
          "--max-frames", "8"), "--semantics-source input", "needs semantic masks"),
        ((tiny["nomask"], "--run", tiny["run_nomask"], "--method", "latent-rendered", "--max-frames", "8"),
         "--method latent-rendered", "needs SemNet"),
        # the run estimated frames 0-7 only; the protocol wants keyframe 10
        ((tiny["nomask"], "--run", tiny["run_nomask"], "--method", "latent", "--keyframe-every", "5"),
         "frame 10", "not estimated by the run"),
        ((seq, "--run", run, "--method", "latent", "--semantics-source", "magic"), "--semantics-source", "magic"),
    ]
    for args, culprit, why in cases:
        try:
            rc = cli_main(["eval", "loops", *map(str, args)])
        except SystemExit as exc:  # argparse's own errors exit
            rc = exc.code
        err = capsys.readouterr().err
        assert rc == 2, (args, err)
        assert culprit in err and why in err and "Traceback" not in err, (args, err)
        assert len(err.strip().splitlines()) == 1, (args, err)


@pytest.mark.slow
def test_cli_latent_without_run_makes_one_then_reuses_it(tiny, tmp_path):
    data = tiny["nomask"]
    out = tmp_path / "own-run"
    args = (data, "--method", "latent,latent-random", "--run-out", out, "--json", "--max-frames", "8",
            "--keyframe-every", "2", "--exclude-window", "2")
    r = _cli(*args, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "no --run given: running `slc2 run" in r.stderr and f"the run is in {out}" in r.stderr
    assert (out / "run.json").is_file() and (out / "checkpoint.pt").is_file()
    assert json.loads((out / "run.json").read_text())["frames"] == 8
    first = json.loads(r.stdout)
    assert set(first["methods"]) == {"latent", "latent-random"}
    r2 = _cli(*args, cwd=tmp_path)
    assert r2.returncode == 0, r2.stderr
    assert f"using the finished run of {data} in {out}" in r2.stderr and "running `slc2 run" not in r2.stderr
    strip = lambda o: {k: {q: v for q, v in m.items() if q != "ms_per_query"} for k, m in o["methods"].items()}
    assert strip(json.loads(r2.stdout)) == strip(first)
    # A --run-out that holds something else is refused, not overwritten.
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "x.txt").write_text("mine")
    r3 = _cli(data, "--method", "latent", "--run-out", tmp_path / "other", "--max-frames", "8", cwd=tmp_path)
    assert r3.returncode == 2 and "--run-out" in r3.stderr and len(r3.stderr.strip().splitlines()) == 1
    assert (tmp_path / "other" / "x.txt").read_text() == "mine"


@pytest.mark.slow
@pytest.mark.parametrize("frames, with_run", [(None, True), ("0:40", True), ("5:40", False)])
def test_sweep_cell_loops_eval_passes_its_run(tiny, monkeypatch, capsys, frames, with_run):
    """A sweep cell's `loops` evaluation gives `slc2 eval loops` the cell's own run (so latent-random and latent
    join) whenever the run covers the protocol's keyframes, i.e. its frames start at 0."""
    from slc2.cli import main as cli_main
    from slc2.app.sweep import cell as cellmod
    from slc2.app.sweep.spec import Cell, Dataset, RunConfig

    seen = []

    def fake(args, folder, env):
        seen.append(list(args))
        if args[1] != "loops":
            return None, "not this test's"
        cli_main([*args, "--json", "--vocab", "50", "--exclude-window", "10"])  # the tiny images: a small vocabulary
        return json.loads(capsys.readouterr().out), ""

    monkeypatch.setattr(cellmod, "_slc2_json", fake)
    c = Cell(Dataset(key="tiny", label="tiny", path=str(tiny["seq"]), frames=frames), RunConfig(name="cpu"), 0)
    metrics, notes = cellmod._evaluate(c, ("loops",), tiny["run"], {})
    args = seen[0]
    assert ("--run" in args) == with_run and (not with_run or args[args.index("--run") + 1] == str(tiny["run"]))
    names = set(metrics["loops"])
    assert names == ({"random", "hsv", "orb-bow", "latent-random", "latent"} if with_run else {"random", "hsv", "orb-bow"})
    assert all(set(v) == {"f1", "recall_at_1", "precision", "recall"} for v in metrics["loops"].values())


@pytest.fixture(scope="module")
def two_rooms(tmp_path_factory):
    """120 frames through two rooms and back (a second pass looking the other way; 80x60), its fast run with
    loop closure on and SemNet, and the protocol's evaluation set: 2 places, 22 queries, 8 with a true place."""
    import torch

    base = tmp_path_factory.mktemp("latent2")
    seq = synthesize(base / "seq", SynthConfig(seed=2, frames=120, width=80, height=60, rooms=2, second_pass=True))
    cfg = base / "fast.yaml"
    cfg.write_text(yaml.safe_dump({**FAST, "loop": {**FAST["loop"], "semantics_source": "auto"}}))
    threads = torch.get_num_threads()
    try:
        run_slam(RunOptions(dataset=str(seq), out=str(base / "run"), config=str(cfg), quiet=True, mesh=False,
                            views=0))
    finally:
        torch.set_num_threads(threads)
    return seq, base / "run"


@pytest.mark.slow
def test_latent_beats_chance_on_two_rooms(two_rooms):
    """The map's codes find the right place: recorded F1 1.000 and recall@1 1.000 for latent (SLAM seeds 0
    and 1; latent-random 0.857 / 0.933) against chance's F1 0.300 and recall@1 0.5625 (2026-12-21). Whether
    semantic guidance beats uniform sampling is measured over seeds in bench_loops.py, not asserted here."""
    from slc2.eval.loops import expected_random_metrics

    seq, run = two_rooms
    slam, ds = load_run(run)
    slam.view = SLAMView(NoGT(ds, who="the latent method"))
    frames = load_keyframes(seq, 5)
    proto = LoopProtocol(keyframe_every=5, exclude_window=20, true_dist_m=0.5, true_angle_deg=35)
    es = evaluation_set_from_frames(frames, proto)
    assert es.truth.shape[1] == 2 and es.positives.sum() >= 5  # places to tell apart, and revisits of them
    chance = expected_random_metrics(es)
    got = evaluate_loops(frames, [LatentMethod(slam, source="auto")], proto)["methods"]["latent"]
    assert got["f1"] >= 0.8 and got["f1"] > chance.f1 + 0.3, (got, chance)
    assert got["recall_at"][0] >= 0.8 and got["recall_at"][0] > chance.recall_at[0] + 0.2, (got, chance)

