"""Validation shared by all readers: corrupt, missing and mismatched files, the bad-frame policy, imageio."""

from __future__ import annotations

import numpy as np
import pytest
from _data_helpers import truncate, write_rgb
from PIL import Image
from test_data_replica import make_replica

from slc2.data import DatasetError, open_dataset
from slc2.data import imageio


@pytest.fixture
def seq(tmp_path):
    return make_replica(tmp_path / "r", n=5, h=40, w=60)


def test_missing_colour_error_and_skip(seq):
    (seq / "results" / "frame000002.jpg").unlink()
    with pytest.raises(DatasetError, match=r"frame000002\.jpg: file not found"):
        open_dataset(seq)
    with pytest.warns(UserWarning, match="skipping frame 2"):
        ds = open_dataset(seq, on_bad_frame="skip")
    assert len(ds) == 4 and [f.source_index for f in ds] == [0, 1, 3, 4]
    assert ds.info.skipped == [(2, f"{seq / 'results' / 'frame000002.jpg'}: file not found")]
    assert [f.index for f in ds] == [0, 1, 2, 3]


def test_size_mismatch(seq):
    write_rgb(seq / "results" / "frame000001.jpg", 40, 59, fmt="JPEG")
    with pytest.raises(DatasetError, match=r"frame000001\.jpg: colour is 59x40 but depth depth000001\.png is 60x40"):
        open_dataset(seq)
    Image.fromarray(np.zeros((30, 60), np.uint16)).save(seq / "results" / "depth000003.png")
    with pytest.warns(UserWarning):
        ds = open_dataset(seq, on_bad_frame="skip")
    assert [i for i, _ in ds.info.skipped] == [1, 3]
    assert "depth is 60x30, the sequence is 60x40" in ds.info.skipped[1][1]


def test_garbage_and_empty_files(seq):
    (seq / "results" / "frame000000.jpg").write_bytes(b"not an image at all")
    with pytest.raises(DatasetError, match=r"frame000000\.jpg: not a readable image"):
        open_dataset(seq)
    (seq / "results" / "frame000000.jpg").write_bytes(b"")
    with pytest.raises(DatasetError, match=r"frame000000\.jpg: file is empty"):
        open_dataset(seq)


def test_truncated_jpeg_error_and_lazy_skip(seq):
    truncate(seq / "results" / "frame000003.jpg", 0.5)
    ds = open_dataset(seq)  # header intact: found when decoded
    with pytest.raises(DatasetError, match=r"frame000003\.jpg: corrupt or truncated"):
        ds[3]
    with pytest.raises(DatasetError, match="corrupt or truncated"):
        list(ds)
    ds = open_dataset(seq, on_bad_frame="skip")
    with pytest.warns(UserWarning, match="skipping frame 3"):
        frames = list(ds)
    assert [f.source_index for f in frames] == [0, 1, 2, 4]
    assert ds.info.skipped[0][0] == 3 and "corrupt" in ds.info.skipped[0][1]
    with pytest.raises(DatasetError):  # random access never returns a different frame
        ds[3]


def test_check_exists_defers_size_errors(seq):
    write_rgb(seq / "results" / "frame000001.jpg", 40, 59, fmt="JPEG")
    ds = open_dataset(seq, check="exists")
    assert len(ds) == 5
    with pytest.raises(DatasetError, match="colour is 59x40 but depth is 60x40"):
        ds[1]


def test_all_frames_bad_is_empty(seq):
    for p in (seq / "results").glob("frame*.jpg"):
        p.unlink()
    with pytest.warns(UserWarning):
        with pytest.raises(DatasetError, match="no usable frames"):
            open_dataset(seq, on_bad_frame="skip")


def test_depth_formats(tmp_path):
    p8 = tmp_path / "d8.png"
    Image.fromarray(np.zeros((4, 4), np.uint8)).save(p8)
    with pytest.raises(DatasetError, match=r"d8\.png: expected a single-channel 16-bit depth image"):
        imageio.read_depth_raw(p8)
    pf = tmp_path / "df.tiff"
    arr = np.array([[1.5, np.nan], [-1.0, np.inf]], np.float32)
    Image.fromarray(arr, mode="F").save(pf)
    raw = imageio.read_depth_raw(pf)
    assert raw.dtype == np.float32 and np.isnan(raw[0, 1])


def test_float_depth_nan_becomes_zero(seq):
    # a reader fed float depth (metres * scale) maps NaN, inf and negatives to 0
    ds = open_dataset(seq)
    depth = ds._depth_metres(np.array([[6553.5, np.nan], [-3.0, np.inf]], np.float32), seq)
    np.testing.assert_array_equal(depth, [[1.0, 0.0], [0.0, 0.0]])
    assert depth.dtype == np.float32


def test_label_and_colour_io(tmp_path):
    lab = np.array([[0, 3], [-1, 300]])
    imageio.write_labels_png(tmp_path / "l.png", lab)
    np.testing.assert_array_equal(imageio.read_labels(tmp_path / "l.png"), lab)
    imageio.write_labels_png(tmp_path / "s.png", np.array([[1, -1]]))
    assert Image.open(tmp_path / "s.png").mode == "L"
    np.testing.assert_array_equal(imageio.read_labels(tmp_path / "s.png"), [[1, -1]])
    np.save(tmp_path / "bad.npy", np.zeros((2, 2), np.float32))
    with pytest.raises(DatasetError, match=r"bad\.npy: expected an integer"):
        imageio.read_labels(tmp_path / "bad.npy")
    grey = tmp_path / "g.png"
    Image.fromarray(np.full((3, 5), 7, np.uint8)).save(grey)
    rgb = imageio.read_color(grey)
    assert rgb.shape == (3, 5, 3) and (rgb == 7).all()
    with pytest.raises(DatasetError, match="expected an 8-bit colour image"):
        imageio.read_color(tmp_path / "l.png")  # 16-bit label image is not colour
    with pytest.raises(DatasetError, match="file not found"):
        imageio.image_size(tmp_path / "nope.png")


def test_frames_are_not_cached(seq):
    ds = open_dataset(seq)
    frames = list(ds)
    a, b = ds[2], ds[2]
    assert a.rgb is not b.rgb and np.array_equal(a.rgb, b.rgb)  # decoded afresh on each access

    def array_bytes(obj, seen=None):
        seen = seen if seen is not None else set()
        if id(obj) in seen:
            return 0
        seen.add(id(obj))
        if isinstance(obj, np.ndarray):
            return obj.nbytes
        if isinstance(obj, dict):
            return sum(array_bytes(v, seen) for v in obj.values())
        if isinstance(obj, (list, tuple)):
            return sum(array_bytes(v, seen) for v in obj)
        if hasattr(obj, "__dict__"):
            return array_bytes(vars(obj), seen)
        return 0

    # after reading every frame the dataset holds poses and intrinsics only, not one image's worth of pixels
    assert array_bytes(ds) < frames[0].rgb.nbytes
