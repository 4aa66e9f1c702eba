"""ScanNet reader on a generated fixture: resizing colour to depth, -inf poses, NYU40 label mapping."""

from __future__ import annotations

import numpy as np
import pytest
from _data_helpers import assert_frame_gap, write_depth, write_rgb
from PIL import Image

from slc2.data import DatasetError, open_dataset
from slc2.data.scannet import NYU40_CLASSES, ScanNetDataset


def make_scannet(root, n=4, labels=True, tsv=True):
    for d in ("color", "depth", "pose", "intrinsic"):
        (root / d).mkdir(parents=True, exist_ok=True)
    K = np.eye(4)
    K[0, 0], K[1, 1], K[0, 2], K[1, 2] = 30.0, 30.0, 15.5, 11.5
    np.savetxt(root / "intrinsic" / "intrinsic_depth.txt", K)
    for i in range(n):
        write_rgb(root / "color" / f"{i}.jpg", 48, 64, seed=i)  # colour larger than depth, as in ScanNet
        write_depth(root / "depth" / f"{i}.png", np.full((24, 32), 1000 + 10 * i))
        pose = np.eye(4)
        pose[2, 3] = 0.01 * i
        np.savetxt(root / "pose" / f"{i}.txt", pose)
        if labels:
            (root / "label-filt").mkdir(exist_ok=True)
            lab = np.zeros((48, 64), np.uint16)
            lab[:, 32:] = 1  # raw id 1 ("wall")
            lab[24:, :32] = 7  # raw id 7 -> nyu40 id 5 ("chair" in this fixture table)
            Image.fromarray(lab).save(root / "label-filt" / f"{i}.png")
    if tsv:
        (root / "scannetv2-labels.combined.tsv").write_text(
            "id\traw_category\tcategory\tcount\tnyu40id\teigen13id\tnyu40class\n"
            "1\twall\twall\t100\t1\t12\twall\n7\tchair\tchair\t50\t5\t4\tchair\n9\tthing\tthing\t1\t0\t0\tvoid\n"
        )
    return root


def test_reads_fixture(tmp_path):
    root = make_scannet(tmp_path / "scene0000_00")
    ds = open_dataset(root)
    assert isinstance(ds, ScanNetDataset) and len(ds) == 4 and ds.size == (24, 32)
    f = ds[1]
    assert f.rgb.shape == (24, 32, 3)  # colour resized to the depth size
    assert f.depth[3, 3] == pytest.approx(1.01)
    np.testing.assert_allclose(f.K, [[30, 0, 15.5], [0, 30, 11.5], [0, 0, 1]])
    assert ds.info.class_names == NYU40_CLASSES
    assert f.semantics.shape == (24, 32)
    assert (f.semantics[:, 16:] == 1).all() and (f.semantics[12:, :16] == 5).all()
    assert (f.semantics[:12, :16] == -1).all()  # raw 0 = unannotated


def test_raw_ids_without_tsv(tmp_path):
    root = make_scannet(tmp_path / "scene0001_00", tsv=False)
    ds = open_dataset(root)
    f = ds[0]
    assert ds.info.class_names == [] and (f.semantics[12:, :16] == 7).all() and f.semantics.min() == -1


def test_inf_pose_marked_invalid(tmp_path):
    root = make_scannet(tmp_path / "scene0002_00", labels=False)
    np.savetxt(root / "pose" / "2.txt", np.full((4, 4), -np.inf))
    ds = open_dataset(root)
    assert ds[2].pose is None and ds[2].semantics is None
    (idx, why), = ds.info.invalid_poses
    assert idx == 2 and "2.txt" in why and "non-finite" in why
    with pytest.warns(UserWarning, match="skipping frame 2"):
        ds = open_dataset(root, on_bad_pose="skip")
    assert len(ds) == 3 and ds.info.skipped[0][0] == 2


def test_missing_intrinsics_and_bad_tsv(tmp_path):
    root = make_scannet(tmp_path / "scene0003_00")
    (root / "scannetv2-labels.combined.tsv").write_text("a\tb\n1\t2\n")
    with pytest.raises(DatasetError, match="needs the columns 'id' and 'nyu40id'"):
        open_dataset(root)
    (root / "intrinsic" / "intrinsic_depth.txt").unlink()
    with pytest.raises(DatasetError, match=r"intrinsic_depth\.txt: file not found"):
        open_dataset(root, kind="scannet")


def test_missing_depth_keeps_index_and_timestamp(tmp_path):
    root = make_scannet(tmp_path / "scene0000_00", n=4, labels=False)
    (root / "depth" / "1.png").unlink()
    assert_frame_gap(root, "depth/1.png", 1, 4)
