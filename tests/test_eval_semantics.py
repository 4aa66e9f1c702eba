"""`slc2 eval semantics`: IoU arithmetic by hand, and the command on a finished run."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from slc2.data.synth import SynthConfig, synthesize
from slc2.eval.semantics import confusion_matrix, heldout_positions, scores_from_confusion
from slc2.app.pipeline import RunOptions, run_slam

ROOT = Path(__file__).resolve().parents[1]
FAST = {"mapping": {"first_iters": 80, "iters": 5, "rays": 512, "current_rays": 128},
        "tracking": {"iters": 8, "extra_iters": 0, "rays": 192}, "mesh": {"voxel_size": 0.08},
        "field": {"voxel_size": 0.04}}


def test_iou_by_hand():
    gt = np.array([[0, 0, 1, 1], [2, 2, -1, 1]])
    pred = np.array([[0, 1, 1, 1], [2, 0, 0, 7]])  # 7: no class
    cm = confusion_matrix(pred, gt, 3)
    assert cm.shape == (3, 4) and cm.sum() == 7  # the unknown pixel is left out
    s = scores_from_confusion(cm, ["a", "b", "c"])
    # a: TP 1, FN 1 (as b), FP 1 (c predicted a) -> 1/3; b: TP 2, FN 1 (no class), FP 1 -> 2/4; c: TP 1, FN 1 -> 1/2
    assert s.classes == pytest.approx({"a": 1 / 3, "b": 0.5, "c": 0.5})
    assert s.miou == pytest.approx((1 / 3 + 0.5 + 0.5) / 3) and s.pixel_acc == pytest.approx(4 / 7)
    # A class absent from the masks has no IoU and does not count in the mean.
    s2 = scores_from_confusion(confusion_matrix(np.array([0, 1]), np.array([0, 0]), 2), ["a", "b"])
    assert s2.classes == {"a": 0.5} and s2.miou == 0.5
    with pytest.raises(ValueError, match="pixels"):
        confusion_matrix(np.zeros(3), np.zeros(4), 2)


def test_heldout_frames_lie_halfway_between_keyframes():
    # keyframes 0, 5, 10, 11; frames 0..12 processed, frame 3 skipped
    ids = [0, 1, 2, 4, 5, 6, 7, 8, 9, 10, 11, 12]
    pos = heldout_positions([0, 5, 10, 11], ids)
    assert [ids[p] for p in pos] == [2, 7]  # (0+5)//2, (5+10)//2; 10 -> 11 has no frame between
    assert heldout_positions([0, 6], [0, 1, 2, 4, 5, 6]) == []  # the midpoint 3 was not processed
    assert heldout_positions([4], [4, 5]) == []


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    base = tmp_path_factory.mktemp("sem")
    seq = synthesize(base / "seq", SynthConfig(seed=3, frames=12, width=80, height=60))
    cfg = base / "fast.yaml"
    cfg.write_text(yaml.safe_dump(FAST))
    run_slam(RunOptions(dataset=str(seq), out=str(base / "run"), config=str(cfg), quiet=True, mesh=False, views=0))
    return seq, base / "run"


def _cli(*args):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT / "python"), os.environ.get("PYTHONPATH", "")]))
    return subprocess.run([sys.executable, "-m", "slc2", "eval", "semantics", *map(str, args)], capture_output=True,
                          text=True, env=env, timeout=300)


@pytest.mark.slow  # a SLAM run and the labels rendered at every keyframe: 34 s of the unit tier's 3 min
def test_cli_on_a_run(finished_run):
    seq, run = finished_run
    r = _cli(run, seq, "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out) >= {"miou", "pixel_acc", "classes"} and 0 < out["miou"] <= 1 and out["views"] == 3
    assert out["pixel_acc"] > 0.5  # a short run already renders most labels right
    # Held-out frames 2 and 7 (halfway between keyframes 0, 5, 10), at their estimated poses: scored apart
    # from the keyframes SemNet was trained on, so the two sets differ.
    held = out["heldout"]
    assert set(held) >= {"miou", "pixel_acc", "classes", "views"} and held["views"] == 2
    assert 0 < held["miou"] <= 1 and held["pixel_acc"] > 0.3
    assert held["pixels"] > 0 and held["pixel_acc"] != out["pixel_acc"]
    names = json.loads((seq / "scene.json").read_text()).get("class_names") or []
    assert set(out["classes"]) <= set(names) | {f"class_{i}" for i in range(64)}
    # Default dataset: the one the run recorded.
    assert json.loads(_cli(run, "--json").stdout) == out


@pytest.mark.slow  # shares that run
def test_cli_errors(finished_run, tmp_path):
    seq, run = finished_run
    for args, culprit in [((tmp_path / "none",), "run folder not found"),
                          ((run, tmp_path / "nodata"), "dataset folder not found"),
                          ((run, "--every", "0"), "--every"),
                          ((tmp_path,), "checkpoint")]:
        r = _cli(*args)
        assert r.returncode == 2 and culprit in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1
