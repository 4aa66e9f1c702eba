"""Dataset files a user gets wrong, through the Python API (the CLI turns these DatasetErrors into its one
line, see test_bad_inputs.py): intrinsics that cannot be a camera name the file and the key, a YAML slip
names the line and column, an empty folder says it is empty, a missing colour file is named with the
extension the folder uses."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import yaml
from _data_helpers import write_depth, write_rgb

from slc2.data import DatasetError, open_dataset


def _frames(folder: Path, color: str, depth: str, n: int = 3, h: int = 12, w: int = 16) -> None:
    for i in range(n):
        write_rgb(folder / color.format(i=i), h, w, seed=i)
        write_depth(folder / depth.format(i=i), np.full((h, w), 1500, np.uint16))


def _seven_scenes(root: Path, K: str) -> Path:
    root.mkdir(parents=True)
    _frames(root, "frame-{i:06d}.color.jpg", "frame-{i:06d}.depth.png")
    for i in range(3):
        np.savetxt(root / f"frame-{i:06d}.pose.txt", np.eye(4))
    (root / "camera-intrinsics.txt").write_text(K)
    return root


def _scannet(root: Path, fx: float) -> Path:
    for d in ("color", "depth", "pose", "intrinsic"):
        (root / d).mkdir(parents=True)
    _frames(root, "color/{i}.jpg", "depth/{i}.png")
    for i in range(3):
        np.savetxt(root / "pose" / f"{i}.txt", np.eye(4))
    K = np.eye(4)
    K[0, 0], K[1, 1], K[0, 2], K[1, 2] = fx, 20.0, 7.5, 5.5
    np.savetxt(root / "intrinsic" / "intrinsic_depth.txt", K)
    return root


def _replica(root: Path, camera: dict | None = None, scene: dict | None = None) -> Path:
    (root / "results").mkdir(parents=True)
    _frames(root / "results", "frame{i:06d}.jpg", "depth{i:06d}.png")
    (root / "traj.txt").write_text(((" ".join(str(v) for v in np.eye(4).ravel())) + "\n") * 3)
    if camera is not None:
        (root / "cam_params.json").write_text(json.dumps({"camera": camera}))
    if scene is not None:
        (root / "scene.json").write_text(json.dumps({"intrinsics": scene}))
    return root


def _folder(root: Path, name: str = "intrinsics.json", ext: str = ".jpg", **over) -> Path:
    (root / "color").mkdir(parents=True)
    (root / "depth").mkdir()
    _frames(root, "color/{i:06d}" + ext, "depth/{i:06d}.png")
    meta = {"fx": 20.0, "fy": 20.0, "cx": 7.5, "cy": 5.5, "width": 16, "height": 12, "depth_scale": 1000, **over}
    (root / name).write_text(json.dumps(meta) if name.endswith(".json") else yaml.safe_dump(meta))
    return root


CAM = {"fx": 20.0, "fy": 20.0, "cx": 7.5, "cy": 5.5}


@pytest.mark.parametrize("make, culprit", [
    (lambda r: _seven_scenes(r, "0 0 8\n0 20 6\n0 0 1\n"),
     "camera-intrinsics.txt: fx (row 1, column 1): must be > 0, got 0"),
    (lambda r: _seven_scenes(r, "20 0 8\n0 nan 6\n0 0 1\n"),
     "camera-intrinsics.txt: fy (row 2, column 2): must be a finite number, got nan"),
    (lambda r: _seven_scenes(r, "20 0 -8\n0 20 6\n0 0 1\n"),
     "camera-intrinsics.txt: cx (row 1, column 3): must be >= 0"),
    (lambda r: _seven_scenes(r, "20 0 0\n0 20 0\n8 6 1\n"),  # transposed: cx, cy in the last row
     "camera-intrinsics.txt: row 3 must be 0 0 1, got 8 6 1 (is the matrix transposed?)"),
    (lambda r: _scannet(r, fx=0.0), "intrinsic_depth.txt: fx (row 1, column 1): must be > 0, got 0"),
    (lambda r: _replica(r, camera={**CAM, "fx": 0}), "cam_params.json: camera.fx: must be > 0, got 0"),
    (lambda r: _replica(r, camera={**CAM, "cy": "5"}), "cam_params.json: camera.cy: expected a number, got '5'"),
    (lambda r: _replica(r, camera={k: v for k, v in CAM.items() if k != "cx"}),
     "cam_params.json: camera.cx: missing"),
    (lambda r: _replica(r, scene={**CAM, "fy": -3}), "scene.json: intrinsics.fy: must be > 0, got -3"),
    (lambda r: _folder(r, fx=0), "intrinsics.json: fx: must be > 0, got 0"),
    (lambda r: _folder(r, cy=-2.0), "intrinsics.json: cy: must be >= 0"),
])
def test_intrinsics_that_cannot_be_a_camera_name_the_file_and_key(tmp_path, make, culprit):
    root = make(tmp_path / "seq")
    with pytest.raises(DatasetError) as err:
        open_dataset(root)
    msg = str(err.value)
    assert culprit in msg and msg.startswith(str(root)), msg
    assert "\n" not in msg


def test_intrinsics_given_in_the_python_api_are_checked_too(tmp_path):
    root = _seven_scenes(tmp_path / "seq", "20 0 8\n0 20 6\n0 0 1\n")
    with pytest.raises(DatasetError, match=r"seq: invalid intrinsics: fx: must be > 0, got 0$"):
        open_dataset(root, K=np.array([[0.0, 0, 8], [0, 20, 6], [0, 0, 1]]))
    assert open_dataset(root).K[0, 0] == 20.0  # the file itself is fine


def test_intrinsics_yaml_syntax_error_names_line_and_column(tmp_path):
    root = _folder(tmp_path / "rec", name="intrinsics.yaml")
    (root / "intrinsics.yaml").write_text("fx: 20\nfy: 20\ncx: [7.5\ncy: 5.5\n")
    with pytest.raises(DatasetError) as err:
        open_dataset(root)
    assert re.fullmatch(rf"{re.escape(str(root / 'intrinsics.yaml'))}: line \d+, column \d+: not valid YAML \(.+\)",
                        str(err.value)), str(err.value)


def test_config_yaml_syntax_error_names_line_and_column(tmp_path):
    from slc2.slam.config import ConfigError, load_config

    cfg = tmp_path / "my.yaml"
    cfg.write_text("tracking:\n  iters: 3\n mapping: 4\n")  # line 3 indented by one space
    with pytest.raises(ConfigError) as err:
        load_config("cpu", cfg)
    assert str(err.value).startswith(f"{cfg}: line 3, column 2: not valid YAML ("), str(err.value)
    cfg.write_text("a: b: c\n")
    with pytest.raises(ConfigError, match=r"my\.yaml: line 1, column 5: not valid YAML \(mapping values are not "
                       r"allowed here\)$"):
        load_config("cpu", cfg)


def test_empty_dataset_folder_says_so(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    for kind in (None, "7scenes", "folder"):
        with pytest.raises(DatasetError, match=r"empty: dataset folder is empty \(no files in it\)$"):
            open_dataset(empty, kind=kind)


@pytest.mark.parametrize("ext", [".jpg", ".png", ".JPG"])
def test_missing_colour_is_named_with_the_folders_extension(tmp_path, ext):
    root = _folder(tmp_path / "rec", ext=ext)
    (root / "color" / f"000001{ext}").unlink()
    with pytest.raises(DatasetError, match=re.escape(f"{root / 'color' / f'000001{ext}'}: file not found")):
        open_dataset(root)
    (root / "color" / f"000000{ext}").unlink()
    (root / "color" / f"000002{ext}").unlink()  # no colour left at all: the layout's default, .png
    with pytest.raises(DatasetError, match=re.escape(f"{root / 'color' / '000000.png'}: file not found")):
        open_dataset(root)
