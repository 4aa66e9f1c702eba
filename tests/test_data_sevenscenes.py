"""7-Scenes reader: generated fixtures for the layout and its validation, and the real RedKitchen copy."""

from __future__ import annotations

import numpy as np
import pytest
from _data_helpers import assert_frame_gap, reprojection_residuals, truncate, write_depth, write_pose, write_rgb

from slc2.data import DatasetError, open_dataset
from slc2.data.sevenscenes import SevenScenesDataset


def make_7scenes(root, n=4, h=24, w=32, ext="png"):
    root.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        write_rgb(root / f"frame-{i:06d}.color.{ext}", h, w, seed=i)
        raw = np.full((h, w), 1500 + i, np.uint16)
        raw[0, 0] = 65535
        raw[0, 1] = 0
        write_depth(root / f"frame-{i:06d}.depth.png", raw)
        pose = np.eye(4)
        pose[0, 3] = 0.1 * i
        write_pose(root / f"frame-{i:06d}.pose.txt", pose)
    return root


def test_fixture_layout(tmp_path):
    root = make_7scenes(tmp_path / "seq", ext="jpg")
    ds = open_dataset(root)
    assert isinstance(ds, SevenScenesDataset) and len(ds) == 4
    f = ds[2]
    assert f.rgb.shape == (24, 32, 3) and f.rgb.dtype == np.uint8
    assert f.depth.dtype == np.float32 and f.depth[0, 0] == 0 and f.depth[0, 1] == 0  # 65535 and 0 invalid
    assert f.depth[5, 5] == pytest.approx(1.502)
    assert f.pose[0, 3] == pytest.approx(0.2) and f.semantics is None
    np.testing.assert_allclose(f.K, [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
    assert [fr.index for fr in ds] == [0, 1, 2, 3]


def test_missing_pose_and_bad_pose_policy(tmp_path):
    root = make_7scenes(tmp_path / "seq")
    (root / "frame-000001.pose.txt").unlink()
    np.savetxt(root / "frame-000002.pose.txt", np.full((4, 4), np.nan))
    ds = open_dataset(root)
    assert ds[1].pose is None and ds[2].pose is None and ds[3].pose is not None
    assert [i for i, _ in ds.info.invalid_poses] == [1, 2]
    assert "non-finite" in ds.info.invalid_poses[1][1] and "frame-000002.pose.txt" in ds.info.invalid_poses[1][1]
    with pytest.raises(DatasetError, match=r"frame-000001\.pose\.txt: file not found"):
        open_dataset(root, on_bad_pose="error")
    with pytest.warns(UserWarning):
        ds = open_dataset(root, on_bad_pose="skip")
    assert [ds.source_index(i) for i in range(len(ds))] == [0, 3]


def test_missing_colour_named(tmp_path):
    root = make_7scenes(tmp_path / "seq")
    (root / "frame-000003.color.png").unlink()
    with pytest.raises(DatasetError, match=r"frame-000003\.color\.png: file not found"):
        open_dataset(root)


def test_truncated_depth_found_lazily(tmp_path):
    root = make_7scenes(tmp_path / "seq", h=48, w=64)
    truncate(root / "frame-000001.depth.png", 0.6)
    ds = open_dataset(root)  # the header survives, pixels do not
    with pytest.raises(DatasetError, match=r"frame-000001\.depth\.png: corrupt or truncated"):
        ds[1]


@pytest.fixture(scope="module")
def kitchen(redkitchen):
    return open_dataset(redkitchen)


def test_redkitchen_first_last(kitchen):
    ds = kitchen
    assert len(ds) == 1000 and ds.info.name.startswith("7scenes/")
    np.testing.assert_allclose(ds.K, [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
    first, last = ds[0], ds[-1]
    assert last.index == 999 and last.source_index == 999
    for f in (first, last):
        assert f.rgb.shape == (480, 640, 3) and f.depth.shape == (480, 640)
        assert f.depth.dtype == np.float32 and np.isfinite(f.depth).all()
        valid = f.depth[f.depth > 0]
        assert valid.size > 0.5 * f.depth.size and 0.3 < np.median(valid) < 5.0
        assert f.depth.max() < 10.0  # 65535 would read as 65.5 m
        np.testing.assert_allclose(f.pose[3], [0, 0, 0, 1])
    np.testing.assert_allclose(first.pose[:3, 3], [-0.34045634, 0.01646982, 0.29656917], atol=1e-7)
    poses = ds.poses()
    assert poses.shape == (1000, 4, 4) and np.isfinite(poses).all()
    assert np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).max() < 0.05


def test_redkitchen_pose_convention_by_reprojection(kitchen):
    ds = kitchen
    for t in (0, 500, 998):
        a, b = ds[t], ds[t + 1]
        res = reprojection_residuals(a.depth, b.depth, ds.K, a.pose, b.pose)
        assert res.size > 20000
        assert np.median(res) < 0.02, (t, np.median(res))
    # The README's loop pair agrees too, and reading the poses as w2c instead breaks the agreement.
    a, b = ds[945], ds[250]
    res = reprojection_residuals(a.depth, b.depth, ds.K, a.pose, b.pose)
    bad = reprojection_residuals(a.depth, b.depth, ds.K, np.linalg.inv(a.pose), np.linalg.inv(b.pose))
    assert np.median(res) < 0.02 and np.median(bad) > 0.1


def test_redkitchen_scaled(redkitchen):
    ds = open_dataset(redkitchen, scale=0.5, stride=100)
    assert len(ds) == 10 and ds.size == (240, 320)
    f = ds[9]
    assert f.source_index == 900 and f.rgb.shape == (240, 320, 3)
    np.testing.assert_allclose(f.K, [[292.5, 0, 159.75], [0, 292.5, 119.75], [0, 0, 1]])
    res = reprojection_residuals(ds[0].depth, open_dataset(redkitchen, scale=0.5, start=1, max_frames=1)[0].depth,
                                 f.K, ds[0].pose, open_dataset(redkitchen, start=1, max_frames=1)[0].pose, step=1)
    assert np.median(res) < 0.02


def test_scene_folder_of_sequences_named_in_error(tmp_path):
    make_7scenes(tmp_path / "chess" / "seq-01", n=2)
    make_7scenes(tmp_path / "chess" / "seq-02", n=2)
    with pytest.raises(DatasetError, match="these subfolders are datasets, give one of them: seq-01, seq-02"):
        open_dataset(tmp_path / "chess")
    ds = open_dataset(tmp_path / "chess" / "seq-02")
    assert ds.info.name == "7scenes/chess/seq-02" and len(ds) == 2


def test_missing_depth_keeps_later_frames_index_and_timestamp(tmp_path):
    root = make_7scenes(tmp_path / "seq", n=6, ext="jpg")
    (root / "camera-intrinsics.txt").write_text("585 0 320\n0 585 240\n0 0 1\n")
    (root / "frame-000003.depth.png").unlink()
    ds = assert_frame_gap(root, "frame-000003.depth.png", 3, 6)
    np.testing.assert_allclose(ds.poses()[:, 0, 3], [0.0, 0.1, 0.2, 0.4, 0.5])  # GT stays with its frame
    # every file of frame 3 gone: the gap is still a frame, reported as missing, never renumbered
    for p in root.glob("frame-000003.*"):
        p.unlink()
    assert_frame_gap(root, "frame-000003.color.jpg", 3, 6)


def test_missing_colour_named_with_the_sequence_extension(tmp_path):
    root = make_7scenes(tmp_path / "seq", ext="jpg")
    (root / "frame-000002.color.jpg").unlink()
    with pytest.raises(DatasetError, match=r"frame-000002\.color\.jpg: file not found"):
        open_dataset(root)


def test_missing_intrinsics_file_warns_once(tmp_path):
    root = make_7scenes(tmp_path / "seq")
    with pytest.warns(UserWarning, match=r"camera-intrinsics\.txt not found: using the published") as rec:
        open_dataset(root)
    assert len([w for w in rec if "camera-intrinsics" in str(w.message)]) == 1
    (root / "camera-intrinsics.txt").write_text("500 0 16\n0 500 12\n0 0 1\n")
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert open_dataset(root).K[0, 0] == 500
