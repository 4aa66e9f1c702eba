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


# ------------------------------------------------------------------ colour-depth association (associate.py)
def _associate_py(first: list[float], second: list[float], max_difference: float = 0.02) -> list[tuple]:
    """The TUM benchmark's ``associate.py`` (offset 0), as published: every pair closer than
    ``max_difference``, the closest first, each timestamp used once; sorted by the first list's time."""
    first_keys, second_keys = list(first), list(second)
    potential = sorted((abs(a - b), a, b) for a in first_keys for b in second_keys if abs(a - b) < max_difference)
    matches = []
    for _, a, b in potential:
        if a in first_keys and b in second_keys:
            first_keys.remove(a)
            second_keys.remove(b)
            matches.append((a, b))
    return sorted(matches)


def _nearest_rule(first, second, max_dt=0.02) -> list[tuple]:
    """The reader's former rule: each colour frame in order takes its nearest depth, dropped when taken."""
    used, out = set(), []
    for a in first:
        j = int(np.argmin(np.abs(np.asarray(second) - a)))
        if abs(second[j] - a) <= max_dt and j not in used:
            used.add(j)
            out.append((a, second[j]))
    return out


def test_associate_takes_the_closest_pairs_first():
    from slc2.data.tum import associate

    # colour 0.010's nearest depth is 0.008, colour 0.000's too; 0.000 also has -0.012 within 0.02 s
    c, d = [0.000, 0.010], [0.008, -0.012]
    assert _nearest_rule(c, d) == [(0.000, 0.008)]  # the old rule lost colour 0.010
    assert associate(np.array(c), np.array(d)) == [(0, 1), (1, 0)]
    assert [(c[i], d[j]) for i, j in associate(np.array(c), np.array(d))] == _associate_py(c, d)
    assert associate(np.array([0.0]), np.array([0.02])) == []  # strictly closer than max_difference
    assert associate(np.array([]), np.array([1.0])) == [] and associate(np.array([1.0]), np.array([])) == []


def test_associate_equals_associate_py_on_jittered_streams():
    from slc2.data.tum import associate

    rng = np.random.default_rng(0)
    differs = 0
    for trial in range(20):
        # two ~30 Hz Kinect streams with jitter, dropped frames and an offset between them
        c = np.sort(np.round(100 + np.arange(150) / 30 + rng.normal(0, 0.004, 150), 6))
        d = np.sort(np.round(100 + np.arange(150) / 30 + 0.012 + rng.normal(0, 0.006, 150), 6))
        c, d = c[rng.random(150) > 0.05], d[rng.random(150) > 0.05]
        got = [(c[i], d[j]) for i, j in associate(c, d)]
        want = _associate_py(c.tolist(), d.tolist())
        assert got == want, trial
        differs += len(_nearest_rule(c.tolist(), d.tolist())) < len(want)
    assert differs > 0  # the old rule keeps fewer pairs on such streams


def test_reader_keeps_the_frames_associate_py_keeps(tmp_path):
    root = tmp_path / "rgbd_dataset_freiburg1_rpy"
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    c_t = [100.000, 100.010, 100.040, 100.050]
    d_t = [99.988, 100.008, 100.028, 100.048]
    for k, t in enumerate(c_t):
        write_rgb(root / "rgb" / f"{k}.png", 12, 16, seed=k)
    for k, t in enumerate(d_t):
        write_depth(root / "depth" / f"{k}.png", np.full((12, 16), 5000 + 100 * k))
    (root / "rgb.txt").write_text("".join(f"{t:.6f} rgb/{k}.png\n" for k, t in enumerate(c_t)))
    (root / "depth.txt").write_text("".join(f"{t:.6f} depth/{k}.png\n" for k, t in enumerate(d_t)))
    # the former reader: 100.000 took 100.008, the nearest depth of 100.010 too, so 100.010 was dropped (and
    # 100.050 likewise), although 99.988 and 100.028 were free and within 0.02 s
    assert len(_nearest_rule(c_t, d_t)) == 2
    ds = open_dataset(root)
    assert len(ds) == 4 and ds.info.extra["unmatched_rgb_lines"] == []
    np.testing.assert_allclose(ds.timestamps(), c_t)  # in colour-time order
    # each colour frame with the depth associate.py gives it
    assert [ds.files(i).depth.name for i in range(4)] == ["0.png", "1.png", "2.png", "3.png"]
    assert ds[2].depth[0, 0] == pytest.approx((5000 + 200) / 5000.0)
