"""TUM RGB-D reader on a generated fixture: association, ground-truth interpolation, intrinsics."""

from __future__ import annotations

import numpy as np
import pytest
from _data_helpers import write_depth, write_rgb
from scipy.spatial.transform import Rotation

from slc2.data import DatasetError, open_dataset
from slc2.data.tum import TUMDataset


def make_tum(root, n=5, h=12, w=16):
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb, dep = ["# color images", "# file: 'x.bag'", "# timestamp filename"], ["# depth maps"]
    for i in range(n):
        t = 100.0 + i / 30.0
        write_rgb(root / "rgb" / f"{t:.6f}.png", h, w, seed=i)
        write_depth(root / "depth" / f"{t + 0.004:.6f}.png", np.full((h, w), 5000 + 100 * i))
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        dep.append(f"{t + 0.004:.6f} depth/{t + 0.004:.6f}.png")
    rgb.append(f"{200.0:.6f} rgb/lonely.png")  # no depth within max_dt: not part of the sequence
    (root / "rgb.txt").write_text("\n".join(rgb) + "\n")
    (root / "depth.txt").write_text("\n".join(dep) + "\n")
    gt = ["# timestamp tx ty tz qx qy qz qw"]
    for k in range(0, 30):  # 100 Hz, a slow yaw and a linear walk in x
        t = 99.99 + k * 0.01
        q = Rotation.from_euler("z", 0.1 * k, degrees=True).as_quat()
        gt.append(f"{t:.4f} {0.01 * k:.6f} 0 1 {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}")
    (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    return root


def test_reads_fixture(tmp_path):
    root = make_tum(tmp_path / "rgbd_dataset_freiburg1_desk")
    ds = open_dataset(root)
    assert isinstance(ds, TUMDataset) and len(ds) == 5
    assert ds.info.extra["unmatched_rgb_lines"] == [9]  # rgb/lonely.png: left out, but on record
    np.testing.assert_allclose(ds.K, [[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]])
    f = ds[2]
    assert f.timestamp == pytest.approx(100.0 + 2 / 30.0)
    assert f.depth[0, 0] == pytest.approx((5000 + 200) / 5000.0)
    # interpolated ground truth at the colour timestamp: x = t - 99.99, yaw = 10 deg/s
    t = f.timestamp
    assert f.pose[0, 3] == pytest.approx(t - 99.99, abs=1e-6)
    yaw = np.degrees(np.arctan2(f.pose[1, 0], f.pose[0, 0]))
    assert yaw == pytest.approx(10.0 * (t - 99.99), abs=1e-4)


def test_camera_choice(tmp_path):
    root = make_tum(tmp_path / "sequence")
    with pytest.raises(DatasetError, match="unknown TUM camera None: the folder name must contain freiburg1/2/3"):
        open_dataset(root)
    ds = open_dataset(root, camera="fr3")
    assert ds.K[0, 0] == pytest.approx(535.4)


def test_pose_outside_groundtruth_is_none(tmp_path):
    root = make_tum(tmp_path / "rgbd_dataset_freiburg2_xyz")
    lines = (root / "groundtruth.txt").read_text().splitlines()
    (root / "groundtruth.txt").write_text("\n".join(lines[:10]) + "\n")  # gt ends at 100.08
    ds = open_dataset(root)
    assert ds[0].pose is not None and ds[4].pose is None
    assert ds.K[0, 0] == pytest.approx(520.9)


def test_nan_groundtruth_reported(tmp_path):
    root = make_tum(tmp_path / "rgbd_dataset_freiburg1_room")
    lines = (root / "groundtruth.txt").read_text().splitlines()
    lines[12] = "100.1100 nan 0 1 0 0 0 1"  # bracketing frame 3 (t = 100.1)
    (root / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    ds = open_dataset(root)
    assert ds[3].pose is None and ds[2].pose is not None
    assert "non-finite" in dict(ds.info.invalid_poses)[3]


def test_malformed_lists(tmp_path):
    root = make_tum(tmp_path / "rgbd_dataset_freiburg1_desk")
    (root / "depth.txt").write_text("100.0\n")
    with pytest.raises(DatasetError, match=r"depth\.txt: line 1 has 1 fields, expected 2"):
        open_dataset(root)
    (root / "depth.txt").write_text("abc depth/x.png\n")
    with pytest.raises(DatasetError, match=r"depth\.txt: line 1: timestamp 'abc' is not a number"):
        open_dataset(root)
    (root / "depth.txt").write_text("500.0 depth/x.png\n")
    with pytest.raises(DatasetError, match="no colour frame has a depth frame within max_dt"):
        open_dataset(root)
