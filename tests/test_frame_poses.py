"""``mapping.frame_poses``: how frames between keyframes follow the keyframes' later corrections."""

import numpy as np
import pytest
import torch

from slc2.data import open_dataset
from slc2.data.synth import SynthConfig, synthesize
from slc2.geometry.lie import se3_exp_matrix
from slc2.slam.config import ConfigError, load_config
from slc2.slam.frames import SLAMView
from slc2.slam.system import SLAM


@pytest.fixture(scope="module")
def view(tmp_path_factory):
    seq = synthesize(tmp_path_factory.mktemp("fp") / "seq", SynthConfig(seed=2, frames=4, width=40, height=30))
    return SLAMView(open_dataset(seq))


def _slam(view, mode):
    slam = SLAM(view, load_config("cpu", overrides={"mapping": {"frame_poses": mode}}), seed=0)
    # Frames 0..7, keyframes at 0 and 5; tracked poses walk along x by 1 cm a frame.
    tracked = [torch.eye(4) for _ in range(8)]
    for i, t in enumerate(tracked):
        t[0, 3] = 0.01 * i
    slam.frame_ids = list(range(8))
    slam.kf_frames = [0, 5]
    slam.frame_kf = [0, 0, 0, 0, 0, 1, 1, 1]
    slam.tracked = tracked
    slam.kf_poses = torch.stack([tracked[0], tracked[5]])
    slam.kf_corr = torch.eye(4).expand(2, 4, 4).clone()  # no loop correction (loop.correct: trajectory)
    slam.rel_poses = [torch.linalg.inv(slam.kf_poses[k]) @ t for k, t in zip(slam.frame_kf, tracked)]
    return slam, tracked


@pytest.mark.parametrize("mode", ["anchor", "interpolate"])
def test_uncorrected_keyframes_leave_the_tracked_poses(view, mode):
    slam, tracked = _slam(view, mode)
    np.testing.assert_allclose(slam.poses(), torch.stack(tracked).double().numpy(), atol=1e-6)


def test_interpolation_spreads_the_next_keyframes_correction(view):
    """Keyframe 5 moved by BA (2 cm along y and 3 degrees about z): frames 1-4 take t = 1/5..4/5 of that move
    under ``interpolate`` and none under ``anchor``; keyframes and the frames after the last keyframe agree."""
    xi = [0.0, 0.02, 0.0, 0.0, 0.0, float(np.radians(3.0))]
    delta = se3_exp_matrix(torch.tensor(xi))
    out = {}
    for mode in ("anchor", "interpolate"):
        slam, tracked = _slam(view, mode)
        slam.kf_poses = torch.stack([slam.kf_poses[0], delta @ slam.kf_poses[1]])  # a world-frame correction
        out[mode] = slam.poses()
    a, b = out["anchor"], out["interpolate"]
    np.testing.assert_allclose(a[[0, 5, 6, 7]], b[[0, 5, 6, 7]], atol=1e-6)
    np.testing.assert_allclose(a[1:5], torch.stack(tracked[1:5]).double().numpy(), atol=1e-6)
    for i in range(1, 5):
        expect = se3_exp_matrix(torch.tensor(xi, dtype=torch.float64) * (i / 5)) @ tracked[i].double()
        np.testing.assert_allclose(b[i], expect.numpy(), atol=1e-6)
    # The step onto keyframe 5 is now one fifth of the correction, not all of it.
    assert np.linalg.norm(b[5, :3, 3] - b[4, :3, 3] - 0.01 * b[5, :3, 0]) < np.linalg.norm(a[5, :3, 3] - a[4, :3, 3])


def test_unknown_mode_is_a_config_error():
    with pytest.raises(ConfigError, match="mapping.frame_poses"):
        load_config("cpu", overrides={"mapping": {"frame_poses": "smooth"}})


@pytest.mark.parametrize("mode", ["anchor", "interpolate"])
def test_trajectory_corrections_move_the_reported_poses_not_the_map_frame(view, mode):
    slam, tracked = _slam(view, mode)
    shift = torch.eye(4)
    shift[1, 3] = 0.2  # keyframe 1's map-to-world correction (a loop closed at it)
    slam.kf_corr = torch.stack([torch.eye(4), shift])
    np.testing.assert_allclose(slam.map_poses(), torch.stack(tracked).double().numpy(), atol=1e-6)
    world = slam.poses()
    np.testing.assert_allclose(world[5:, 1, 3], 0.2, atol=1e-6)  # keyframe 1 and the frames after it
    np.testing.assert_allclose(world[0, 1, 3], 0.0, atol=1e-6)
    if mode == "interpolate":  # frames between the keyframes take their share of the correction
        np.testing.assert_allclose(world[1:5, 1, 3], 0.2 * np.arange(1, 5) / 5, atol=1e-6)
    else:
        np.testing.assert_allclose(world[1:5, 1, 3], 0.0, atol=1e-6)
