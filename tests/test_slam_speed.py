"""Issue 13's levers and instruments: the op profiler, converged tracking, fewer uniform tracking samples."""

import json

import numpy as np
import pytest
import torch
from torch.profiler import record_function

from _slam_helpers import FAST

from slc2.data import open_dataset
from slc2.data.synth import SynthConfig, synthesize
from slc2.slam.config import ConfigError, load_config
from slc2.slam.frames import SLAMView, to_tensors
from slc2.slam.profile import OpProfiler
from slc2.app.pipeline import RunOptions, run_slam
from slc2.slam.system import SLAM
from slc2.slam.tracker import track_frame


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    return synthesize(tmp_path_factory.mktemp("speed") / "seq", SynthConfig(seed=4, frames=24, width=80, height=60))


def test_profiler_charges_backward_to_the_forward_scope():
    """A matmul under encode and a sum under loss: the matmul's backward (one matmul, as only ``a`` needs a
    gradient) is charged to track/encode.backward, and no matmul to the loss. Attribution is checked by which
    scope each op landed in, never by comparing times (which a loaded CI machine scrambles)."""
    prof = OpProfiler(block=1, period=1)
    a = torch.randn(300, 300, requires_grad=True)
    b = torch.randn(300, 300)
    phases = {}
    with prof.frame(1, phases):
        with record_function("slc2.track"):
            with record_function("slc2/encode"):
                y = a @ b
            with record_function("slc2/loss"):
                loss = y.sum()
            loss.backward()
    ops = prof.op_us
    assert ops["track/encode.backward"] > 0 and ops["track/encode"] > 0
    mm = {scope: n for (scope, op), n in prof.calls.items() if op == "aten::mm"}
    assert mm == {"track/encode": 1, "track/encode.backward": 1}, mm
    assert not prof.wants(0) and OpProfiler(5, 50).wants(5) and not OpProfiler(5, 50).wants(6)
    rep = prof.report({"track": 1.0}, 1, 1.0)
    assert set(rep) >= {"phases", "ops", "top_ops", "profiled_frames"} and rep["profiled_frames"] == 1
    assert 0.0 <= sum(v["share"] for v in rep["ops"].values()) <= 1.0 + 1e-6
    assert any(o["op"] == "aten::mm" for o in rep["top_ops"])


@pytest.mark.slow
def test_run_profile_writes_profile_json(seq, tmp_path):
    import yaml

    cfgfile = tmp_path / "fast.yaml"
    cfgfile.write_text(yaml.safe_dump(FAST))
    out = tmp_path / "run"
    rep = run_slam(RunOptions(dataset=str(seq), out=str(out), config=str(cfgfile), frames=(0, 8), quiet=True,
                              mesh=False, profile=True))
    prof = json.loads((out / "profile.json").read_text())
    assert prof["profiled_frames"] == 5  # frames 1-5 of every 50
    assert prof["frames"] == rep["frames"] - 5  # the phase table covers the frames the profiler left alone
    from slc2 import _backend

    # The fused field is one op (one category); the twin splits it into the hash grid and the MLPs.
    field = ["field"] if _backend.field_backend("cpu") == "cpu" else ["encode", "mlp"]
    keys = [f"{ph}/{c}{bw}" for ph in ("track", "map") for c in field for bw in ("", ".backward")]
    for key in (*keys, "map/optim"):
        assert prof["ops"][key]["ms_per_frame"] > 0, key
    assert set(prof["phases"]) >= {"track", "map", "read"}
    # Without --profile there is no profile.json, and a rerun removes a stale one.
    run_slam(RunOptions(dataset=str(seq), out=str(out), config=str(cfgfile), frames=(0, 3), quiet=True,
                        mesh=False, overwrite_ok=True))
    assert not (out / "profile.json").exists()


def test_tracking_stops_when_converged(seq):
    cfg = load_config("cpu", overrides={**FAST, "mapping": {**FAST["mapping"], "first_iters": 150}})
    ds = open_dataset(seq, max_frames=1)
    slam = SLAM(SLAMView(ds), cfg, seed=0)
    slam.step()
    ft = to_tensors(ds[0])
    start = slam.pose(0)
    base = dict(cfg.tracking.__dict__, iters=40, extra_iters=0, converge_tol=0.0)
    from slc2.slam.config import TrackingConfig

    full = track_frame(slam.field, ft, start, TrackingConfig(**base), cfg.sampling, cfg.loss, cfg.sharpness,
                       cfg.truncation, torch.Generator().manual_seed(1))
    early = track_frame(slam.field, ft, start, TrackingConfig(**{**base, "converge_tol": 0.02}), cfg.sampling,
                        cfg.loss, cfg.sharpness, cfg.truncation, torch.Generator().manual_seed(1))
    assert full.iters == 40 and early.iters < 40
    assert early.loss <= early.first_loss


@pytest.mark.parametrize("override, key", [
    ({"tracking": {"n_uniform": -2}}, "tracking.n_uniform"),
    ({"tracking": {"n_uniform": 0}, "sampling": {"n_surface": 0, "n_uniform": 4}}, "tracking.n_uniform"),
    ({"tracking": {"converge_tol": 1.0}}, "tracking.converge_tol"),
    ({"tracking": {"converge_window": 0}}, "tracking.converge_window"),
])
def test_new_tracking_keys_are_validated(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config("cpu", overrides=override)


def test_fewer_uniform_tracking_samples_still_track(seq, tmp_path):
    import yaml

    cfgfile = tmp_path / "c.yaml"
    cfgfile.write_text(yaml.safe_dump({**FAST, "tracking": {**FAST["tracking"], "n_uniform": 4,
                                                            "converge_tol": 0.01}}))
    rep = run_slam(RunOptions(dataset=str(seq), out=str(tmp_path / "r"), config=str(cfgfile), frames=(0, 12),
                              quiet=True, mesh=False))
    assert rep["metrics"]["ate_rmse_cm"] < 3.0
    assert rep["tracking_iters_mean"] < FAST["tracking"]["iters"] + FAST["tracking"]["extra_iters"]
