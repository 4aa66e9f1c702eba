"""slc2's own folder layout (``--kind folder``) and ``slc2 convert``: round trips from the other readers give
the same frames, and bad recordings fail in one line naming the file and key."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from _data_helpers import truncate, write_depth, write_rgb
from conftest import shared_path
from slc2.data import DatasetError, open_dataset
from slc2.data.folder import write_folder
from slc2.data.synth import SynthConfig, synthesize
from test_data_tum import make_tum



def _cli(*args):
    import slc2

    # The slc2 this process imports (the installed package in CI, with its native module; a source tree with
    # SLC2_NATIVE_DIR when developing), so the child prints no "native module unavailable" warning.
    pkg_parent = os.path.dirname(os.path.dirname(os.path.abspath(slc2.__file__)))
    env = {"PYTHONPATH": pkg_parent, "PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1"}
    env.update({k: v for k, v in os.environ.items() if k.startswith("SLC2_")})
    return subprocess.run([sys.executable, "-m", "slc2", *args], capture_output=True, text=True, env=env)


def _same(a, b) -> None:
    assert len(a) == len(b) and a.size == b.size
    assert np.array_equal(a.K, b.K)
    assert np.array_equal(a.timestamps(), b.timestamps())
    assert np.array_equal(a.poses(), b.poses(), equal_nan=True)
    for i in range(len(a)):
        fa, fb = a[i], b[i]
        assert np.array_equal(fa.rgb, fb.rgb), i
        assert np.array_equal(fa.depth, fb.depth), i  # bit for bit: the raw 16-bit values come back
        assert (fa.semantics is None) == (fb.semantics is None)
        if fa.semantics is not None:
            assert np.array_equal(fa.semantics, fb.semantics), i


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    return synthesize(tmp_path_factory.mktemp("folder") / "seq", SynthConfig(seed=3, frames=8, width=40, height=30))


def test_synthetic_round_trip(synth, tmp_path):
    r = _cli("convert", str(synth), "--out", str(tmp_path / "f"), "--quiet")
    assert r.returncode == 0, r.stderr
    src, got = open_dataset(synth), open_dataset(tmp_path / "f")
    assert type(got).__name__ == "FolderDataset"
    _same(src, got)
    assert got.info.class_names == src.info.class_names
    assert np.array_equal(got.info.bounds, src.info.bounds) and got.info.mesh_path.is_file()
    assert [p.name for p in tmp_path.iterdir()] == ["f"]  # no temp folder left
    # --frames and --stride pick the same frames as the reader's own options.
    r = _cli("convert", str(synth), "--out", str(tmp_path / "g"), "--frames", "1:7", "--stride", "2", "--quiet")
    assert r.returncode == 0, r.stderr
    _same(open_dataset(synth, start=1, stride=2, max_frames=3), open_dataset(tmp_path / "g"))


def test_tum_round_trip(tmp_path):
    root = tmp_path / "rgbd_dataset_freiburg1_xyz"
    make_tum(root)
    write_folder(open_dataset(root), tmp_path / "f")
    _same(open_dataset(root), open_dataset(tmp_path / "f", kind="folder"))


def test_sevenscenes_round_trip(tmp_path):
    root = shared_path("7scenes-redkitchen")
    src = open_dataset(root, max_frames=3)
    write_folder(src, tmp_path / "f")
    _same(src, open_dataset(tmp_path / "f"))


def _recording(root: Path, n: int = 3, h: int = 12, w: int = 16, intrinsics: dict | None = None, yaml_file=False):
    """A hand-made recording: jpg colour, millimetre depth, yaml or json intrinsics."""
    (root / "color").mkdir(parents=True)
    (root / "depth").mkdir()
    for i in range(n):
        write_rgb(root / "color" / f"{i:04d}.jpg", h, w, seed=i)
        write_depth(root / "depth" / f"{i:04d}.png", np.full((h, w), 1500 + i, np.uint16))
    meta = {"fx": 20.0, "fy": 20.0, "cx": 7.5, "cy": 5.5, "width": w, "height": h, "depth_scale": 1000}
    meta.update(intrinsics or {})
    meta = {k: v for k, v in meta.items() if v is not None}
    if yaml_file:
        import yaml

        (root / "intrinsics.yaml").write_text(yaml.safe_dump(meta))
    else:
        (root / "intrinsics.json").write_text(json.dumps(meta))
    return root


def test_hand_made_recording(tmp_path):
    root = _recording(tmp_path / "rec", yaml_file=True)
    (root / "timestamps.txt").write_text("# t\n10.0\n10.033\n10.066\n")
    ds = open_dataset(root)
    assert len(ds) == 3 and ds.size == (12, 16) and ds.info.depth_scale == 1000
    f = ds[1]
    assert f.depth.dtype == np.float32 and np.allclose(f.depth, 1.501) and f.pose is None
    assert f.timestamp == 10.033 and np.array_equal(f.rgb, np.asarray(Image.open(root / "color" / "0001.jpg")))
    assert ds.poses().shape == (3, 4, 4) and np.isnan(ds.poses()).all()
    half = open_dataset(root, scale=0.5)
    assert half.size == (6, 8) and half.K[0, 0] == 10.0
    # a gap in the numbering keeps the frame's place and names the missing file
    (root / "depth" / "0001.png").unlink()
    with pytest.raises(DatasetError, match="0001.png: file not found"):
        open_dataset(root)
    assert len(open_dataset(root, on_bad_frame="skip")) == 2


@pytest.mark.parametrize("case, needle", [
    ("missing_key", "intrinsics.json: missing key 'depth_scale'"),
    ("bad_value", "intrinsics.json: fx: must be > 0"),
    ("wrong_size", "width x height is 16x12 but 0000.png is 8x6"),
    ("corrupt_png", "0001.png: corrupt or truncated image"),
    ("garbage_png", "0002.png: not a readable image"),
    ("depth_8bit", "0001.png: expected a single-channel 16-bit depth image, got mode 'L'"),
    ("timestamps", "timestamps.txt: has 2 times but depth/ has 3 frames"),
])
def test_bad_recordings_fail_in_one_line(tmp_path, case, needle):
    root = tmp_path / "rec"
    over = {"missing_key": {"depth_scale": None}, "bad_value": {"fx": -1}}.get(case)
    _recording(root, intrinsics=over)
    if case == "wrong_size":
        for i in range(3):
            write_depth(root / "depth" / f"{i:04d}.png", np.ones((6, 8), np.uint16))
            write_rgb(root / "color" / f"{i:04d}.jpg", 6, 8)
    elif case == "corrupt_png":
        truncate(root / "depth" / "0001.png", 0.6)
    elif case == "garbage_png":
        (root / "depth" / "0002.png").write_bytes(b"not a png at all")
    elif case == "depth_8bit":
        Image.fromarray(np.full((12, 16), 9, np.uint8)).save(root / "depth" / "0001.png")
    elif case == "timestamps":
        (root / "timestamps.txt").write_text("1\n2\n")
    out = tmp_path / "out"
    runs = [("convert", str(root), "--out", str(out))]
    if case in ("missing_key", "depth_8bit"):  # the same reader behind `slc2 run` (at open, at the frame)
        budget = tmp_path / "budget.yaml"  # frame 0 is mapped before frame 1 is read: map it briefly
        budget.write_text("mapping: {first_iters: 5}\n")
        runs.append(("run", str(root), "--out", str(tmp_path / "run"), "--quiet", "--config", str(budget)))
    for args in runs:
        r = _cli(*args)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2, (args, r.stderr)
        assert len(lines) == 1 and needle in lines[0] and "Traceback" not in r.stderr, r.stderr
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]


def test_convert_is_atomic(synth, tmp_path):
    calls = []

    def interrupt(done, total):
        calls.append(done)
        if done == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_folder(open_dataset(synth), tmp_path / "f", progress=interrupt)
    assert calls == [1, 2, 3] and list(tmp_path.iterdir()) == []
    (tmp_path / "f").mkdir()
    r = _cli("convert", str(synth), "--out", str(tmp_path / "f"))
    assert r.returncode == 2 and "already exists" in r.stderr and len(r.stderr.strip().splitlines()) == 1
