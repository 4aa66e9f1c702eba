"""Tracking-ray sampling: uniform (Co-SLAM) and gradient-weighted (``tracking.edge_fraction``)."""

from __future__ import annotations

import pytest
import torch

from slc2.slam.config import ConfigError, load_config
from slc2.slam.frames import FrameTensors
from slc2.slam.tracker import gradient_weights, sample_pixels


def _frame(h=40, w=60, edge_col=None):
    rgb = torch.full((h, w, 3), 0.5)
    depth = torch.full((h, w), 2.0)
    if edge_col is not None:  # a step in colour and depth at one column
        rgb[:, edge_col:] = 0.9
        depth[:, edge_col:] = 2.5
    return FrameTensors(index=0, rgb=rgb, depth=depth, labels=None, K=torch.eye(3))


def test_edge_fraction_zero_is_the_uniform_draw():
    f = _frame(edge_col=30)
    a = sample_pixels(f, 100, 3, torch.Generator().manual_seed(5))
    g = torch.Generator().manual_seed(5)
    v = torch.randint(3, 37, (100,), generator=g)
    u = torch.randint(3, 57, (100,), generator=g)
    assert torch.equal(a.pixels, torch.stack([u, v], 1).float())
    b = sample_pixels(f, 100, 3, torch.Generator().manual_seed(5), edge_fraction=0.0)
    assert torch.equal(a.pixels, b.pixels)


def test_edge_rays_land_on_the_gradient_and_respect_the_border():
    f = _frame(edge_col=30)
    w = gradient_weights(f)
    assert float(w[:, :28].abs().sum()) == 0.0 and float(w[1:-1, 29:31].min()) > 0
    batch = sample_pixels(f, 400, 3, torch.Generator().manual_seed(1), edge_fraction=0.5)
    u, v = batch.pixels[:, 0].long(), batch.pixels[:, 1].long()
    assert len(u) == 400 and u.min() >= 3 and u.max() < 57 and v.min() >= 3 and v.max() < 37
    near = ((u - 29.5).abs() <= 1).sum().item()
    # 200 edge rays all within a pixel of the step, plus the uniform ones that happen to fall there
    assert 200 <= near < 260
    # values are read at the drawn pixels
    assert torch.equal(batch.depth, f.depth[v, u]) and torch.equal(batch.rgb, f.rgb[v, u])


def test_featureless_frame_falls_back_to_uniform_and_invalid_depth_has_no_weight():
    f = _frame()
    batch = sample_pixels(f, 50, 2, torch.Generator().manual_seed(0), edge_fraction=1.0)
    assert len(batch.pixels) == 50
    g = _frame(edge_col=30)
    g.depth[:, 25:35] = 0.0  # the edge lies in a hole: no weight there
    assert float(gradient_weights(g)[:, 24:36].abs().sum()) == 0.0


def test_edge_fraction_is_validated():
    assert load_config("cpu", overrides={"tracking": {"edge_fraction": 0.5}}).tracking.edge_fraction == 0.5
    with pytest.raises(ConfigError, match=r"tracking\.edge_fraction"):
        load_config("cpu", overrides={"tracking": {"edge_fraction": 1.5}})


def test_depth_inliers_drop_the_rays_the_map_does_not_hold():
    from slc2.slam.tracker import depth_inliers

    measured = torch.tensor([2.0, 2.0, 2.0, 2.0, 2.0, 0.0, 3.0])
    rendered = torch.tensor([2.01, 1.99, 2.02, 2.0, 2.5, 1.0, 1.2])  # ray 4: 0.5 m off, 6: a wall not mapped
    keep = depth_inliers(rendered, measured, 10.0)
    # the (lower) median error over the valid rays is 0.01 m: 0.5 and 1.8 m are beyond 10x; the ray without
    # depth stays
    assert keep.tolist() == [True, True, True, True, False, True, False]
    assert depth_inliers(rendered, measured, 200.0).all()
    # a perfect map: the 0.1 mm floor keeps every ray rather than a noise-free cut at 0
    assert depth_inliers(measured, measured, 10.0).all()
    assert depth_inliers(rendered, torch.zeros(7), 10.0).all()  # no depth at all: nothing to judge by


def test_outlier_factor_is_validated_and_off_by_default():
    assert load_config("paper").tracking.outlier_factor == 0.0
    with pytest.raises(ConfigError, match="tracking.outlier_factor"):
        load_config("cpu", overrides={"tracking": {"outlier_factor": -1}})


def test_odometry_init_recovers_the_motion_between_two_frames(tmp_path):
    """``tracking.init: odometry``: dense RGB-D odometry between consecutive frames of a synthetic scene is
    within millimetres of the ground-truth relative motion (read here, by the test); a frame without depth
    gives None (the tracker then starts from the constant-velocity guess)."""
    import numpy as np

    from slc2.data.synth import SynthConfig, synthesize
    from slc2.data import open_dataset
    from slc2.geometry.se3 import rotation_angle_deg
    from slc2.slam.frames import to_tensors
    from slc2.slam.odometry import relative_motion

    ds = open_dataset(synthesize(tmp_path / "seq", SynthConfig(seed=3, frames=6, width=160, height=120)))
    gt = ds.poses()
    a, b = to_tensors(ds[2]), to_tensors(ds[4])
    T = relative_motion(a, b).double().numpy()
    truth = np.linalg.inv(gt[2]) @ gt[4]
    err = np.linalg.inv(truth) @ T
    assert np.linalg.norm(truth[:3, 3]) > 0.01  # the camera moved
    assert np.linalg.norm(err[:3, 3]) < 0.005 and rotation_angle_deg(err[:3, :3]) < 0.5
    assert all(torch.equal(relative_motion(a, b), relative_motion(a, b)) for _ in range(3))  # reproducible
    b.depth.zero_()
    assert relative_motion(a, b) is None


def test_odometry_pyramid_keeps_its_coarsest_level_at_least_40_pixels_wide():
    from slc2.slam.odometry import PYRAMID_ITERS, pyramid_iters

    assert pyramid_iters(320) == pyramid_iters(160) == PYRAMID_ITERS == (10, 5, 3)
    assert pyramid_iters(159) == pyramid_iters(80) == (10, 5)
    assert pyramid_iters(79) == pyramid_iters(8) == (10,)


def test_tracking_init_is_validated_velocity_in_the_paper_preset():
    assert load_config("paper").tracking.init == "velocity" and load_config("cpu").tracking.init == "odometry"
    assert load_config("cpu", overrides={"tracking": {"init": "odometry"}}).tracking.init == "odometry"
    with pytest.raises(ConfigError, match=r"tracking\.init"):
        load_config("cpu", overrides={"tracking": {"init": "imu"}})
