"""Replica (NICE-SLAM layout) reader on generated fixtures, and the options every reader shares."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _data_helpers import assert_frame_gap, write_depth, write_rgb
from PIL import Image

from slc2.data import DatasetError, detect_kind, open_dataset
from slc2.data.replica import ReplicaDataset


def make_replica(root, n=6, h=20, w=30, cam=True, semantic=True):
    res = root / "results"
    res.mkdir(parents=True)
    lines = []
    for i in range(n):
        write_rgb(res / f"frame{i:06d}.jpg", h, w, seed=i)
        raw = np.full((h, w), 6553.5 * (1.0 + 0.1 * i), np.float64).round()
        raw[1, 2] = 0
        write_depth(res / f"depth{i:06d}.png", raw)
        pose = np.eye(4)
        pose[:3, 3] = [0.1 * i, 0.0, 0.5]
        lines.append(" ".join(f"{x:.6f}" for x in pose.reshape(-1)))
        if semantic:
            (root / "semantic").mkdir(exist_ok=True)
            lab = np.full((h, w), i % 5, np.uint8)
            lab[0, 0] = 255
            Image.fromarray(lab).save(root / "semantic" / f"semantic{i:06d}.png")
    (root / "traj.txt").write_text("\n".join(lines) + "\n")
    if cam:
        (root / "cam_params.json").write_text(json.dumps(
            {"camera": {"w": w, "h": h, "fx": 25.0, "fy": 24.0, "cx": 14.5, "cy": 9.5, "scale": 6553.5}}))
    return root


def test_reads_fixture(tmp_path):
    root = make_replica(tmp_path / "room0")
    assert detect_kind(root) == "replica"
    ds = open_dataset(root)
    assert isinstance(ds, ReplicaDataset) and len(ds) == 6 and ds.size == (20, 30)
    f = ds[3]
    assert f.depth[0, 0] == pytest.approx(1.3, abs=1e-4) and f.depth[1, 2] == 0
    assert f.pose[0, 3] == pytest.approx(0.3)
    np.testing.assert_allclose(f.K, [[25, 0, 14.5], [0, 24, 9.5], [0, 0, 1]])
    assert f.semantics[0, 0] == -1 and f.semantics[5, 5] == 3
    assert ds.timestamps()[3] == pytest.approx(3 / 30)


def test_default_intrinsics_only_for_replica_size(tmp_path):
    root = make_replica(tmp_path / "r", cam=False, semantic=False)
    with pytest.raises(DatasetError, match="add cam_params.json"):
        open_dataset(root)
    K = np.array([[20.0, 0, 15], [0, 20, 10], [0, 0, 1]])
    np.testing.assert_allclose(open_dataset(root, K=K).K, K)


def test_scale_stride_start_max(tmp_path):
    root = make_replica(tmp_path / "r", n=10, h=40, w=60)
    (root / "cam_params.json").write_text(json.dumps({"camera": {"fx": 50, "fy": 50, "cx": 29.5, "cy": 19.5}}))
    ds = open_dataset(root, scale=0.5, stride=3, start=1, max_frames=2)
    assert len(ds) == 2 and [ds.source_index(i) for i in range(2)] == [1, 4]
    f = ds[1]
    assert f.rgb.shape == (20, 30, 3) and f.depth.shape == (20, 30) and f.semantics.shape == (20, 30)
    assert f.index == 1 and f.source_index == 4
    # the principal point stays at the image centre, focal lengths halve
    np.testing.assert_allclose(f.K, [[25, 0, 14.5], [0, 25, 9.5], [0, 0, 1]])
    # a point seen at the centre pixel of the full image projects to the centre of the scaled one
    assert ds[1].depth[10, 15] == pytest.approx(open_dataset(root)[4].depth[20, 30])
    with pytest.raises(IndexError):
        ds[2]
    assert ds[-1].source_index == 4


def test_attached_semantics_replace_and_count(tmp_path):
    root = make_replica(tmp_path / "r", n=4)
    masks = tmp_path / "masks"
    masks.mkdir()
    for i in range(4):
        np.save(masks / f"m{i}.npy", np.full((20, 30), 10 + i, np.int64))
    ds = open_dataset(root, semantics=masks)
    assert (ds[2].semantics == 12).all()
    (masks / "m3.npy").unlink()
    with pytest.raises(DatasetError, match="has 3 semantic masks but the sequence has 4 frames"):
        open_dataset(root, semantics=masks)
    with pytest.raises(DatasetError, match="semantic mask folder not found"):
        open_dataset(root, semantics=tmp_path / "nope")


def test_semantic_folder_count_mismatch(tmp_path):
    root = make_replica(tmp_path / "r", n=4)
    (root / "semantic" / "semantic000002.png").unlink()
    with pytest.raises(DatasetError, match=r"semantic: has 3 masks but results/ has 4 frames"):
        open_dataset(root)


def test_traj_validation(tmp_path):
    root = make_replica(tmp_path / "r", n=4)
    lines = (root / "traj.txt").read_text().splitlines()
    (root / "traj.txt").write_text("\n".join(lines[:3]) + "\n")
    with pytest.raises(DatasetError, match=r"traj\.txt: has 3 poses but results/ numbers 4 frames"):
        open_dataset(root)
    lines[1] = " ".join(["nan"] * 16)
    lines[2] = "1 2 3"
    (root / "traj.txt").write_text("\n".join(lines) + "\n")
    ds = open_dataset(root)
    assert ds[1].pose is None and ds[2].pose is None and ds[3].pose is not None
    reasons = dict(ds.info.invalid_poses)
    assert "non-finite" in reasons[1] and "line 3 has 3 numbers" in reasons[2]
    assert np.isnan(ds.poses()[1]).all()
    with pytest.raises(DatasetError, match="non-finite"):
        open_dataset(root, on_bad_pose="error")


def test_non_rigid_pose_is_invalid(tmp_path):
    root = make_replica(tmp_path / "r", n=3)
    lines = (root / "traj.txt").read_text().splitlines()
    m = np.eye(4)
    m[0, 0] = 2.0
    lines[0] = " ".join(map(str, m.reshape(-1)))
    (root / "traj.txt").write_text("\n".join(lines) + "\n")
    ds = open_dataset(root)
    assert ds[0].pose is None and "not orthonormal" in ds.info.invalid_poses[0][1]


def test_kind_and_options_errors(tmp_path):
    root = make_replica(tmp_path / "r", n=2)
    with pytest.raises(DatasetError, match=r"unknown option\(s\) \['colour'\]"):
        open_dataset(root, colour=True)
    with pytest.raises(DatasetError, match="unknown dataset kind 'nerf'"):
        open_dataset(root, kind="nerf")
    with pytest.raises(DatasetError, match="scale must be in"):
        open_dataset(root, scale=2.0)
    with pytest.raises(DatasetError, match="on_bad_frame must be one of"):
        open_dataset(root, on_bad_frame="ignore")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DatasetError, match=r"empty: dataset folder is empty \(no files in it\)$"):
        open_dataset(empty)
    (empty / ".DS_Store").write_text("")  # hidden files do not count
    with pytest.raises(DatasetError, match="dataset folder is empty"):
        open_dataset(empty, kind="replica")
    (empty / "notes.txt").write_text("")
    with pytest.raises(DatasetError, match=r"unknown dataset layout \(known layouts: replica.*7scenes"):
        open_dataset(empty)
    (empty / "notes.txt").unlink()
    with pytest.raises(DatasetError, match="dataset folder not found"):
        open_dataset(tmp_path / "missing")
    (empty / "results").mkdir()
    (empty / "traj.txt").write_text("")
    with pytest.raises(DatasetError, match="empty sequence"):
        open_dataset(empty, kind="replica", K=np.eye(3))


def test_missing_depth_keeps_index_timestamp_and_pose(tmp_path):
    root = make_replica(tmp_path / "r", n=6)
    (root / "results" / "depth000002.png").unlink()
    ds = assert_frame_gap(root, "depth000002.png", 2, 6)
    np.testing.assert_allclose(ds.poses()[:, 0, 3], [0.0, 0.1, 0.3, 0.4, 0.5])  # traj.txt line i is frame i
