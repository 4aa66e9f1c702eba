"""Helpers shared by the tests/test_data_*.py files (not a test module)."""

from __future__ import annotations

import numpy as np
from PIL import Image


def reprojection_residuals(depth_a, depth_b, K, pose_a, pose_b, step: int = 2) -> np.ndarray:
    """|z_b(projected point of a) - depth_b(bilinear)| in metres for the valid pixels of ``depth_a``.

    Pixels whose four depth_b neighbours disagree by more than 5 cm (depth edges) are left out, so the
    residual measures the pose and depth convention, not the interpolation across edges.
    """
    h, w = depth_a.shape
    v, u = np.mgrid[0:h:step, 0:w:step]
    z = depth_a[v, u]
    m = z > 0
    u, v, z = u[m], v[m], z[m]
    x = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=-1)
    rel = np.linalg.inv(pose_b) @ pose_a
    xb = x @ rel[:3, :3].T + rel[:3, 3]
    zb = xb[:, 2]
    ub = K[0, 0] * xb[:, 0] / zb + K[0, 2]
    vb = K[1, 1] * xb[:, 1] / zb + K[1, 2]
    ok = (zb > 0.05) & (ub >= 0) & (vb >= 0) & (ub < w - 1) & (vb < h - 1)
    ub, vb, zb = ub[ok], vb[ok], zb[ok]
    u0, v0 = np.floor(ub).astype(int), np.floor(vb).astype(int)
    fu, fv = ub - u0, vb - v0
    c = np.stack([depth_b[v0, u0], depth_b[v0, u0 + 1], depth_b[v0 + 1, u0], depth_b[v0 + 1, u0 + 1]], -1)
    good = (c > 0).all(-1) & (c.max(-1) - c.min(-1) < 0.05)
    c, fu, fv, zb = c[good], fu[good], fv[good], zb[good]
    interp = (c[:, 0] * (1 - fu) * (1 - fv) + c[:, 1] * fu * (1 - fv) + c[:, 2] * (1 - fu) * fv
              + c[:, 3] * fu * fv)
    return np.abs(interp - zb)


def write_rgb(path, h, w, seed=0, fmt=None):
    rng = np.random.default_rng(seed)
    Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)).save(path, format=fmt)


def write_depth(path, depth_raw: np.ndarray):
    Image.fromarray(np.asarray(depth_raw, dtype=np.uint16)).save(path, format="PNG")


def write_pose(path, pose):
    np.savetxt(path, np.asarray(pose))


def truncate(path, keep: float = 0.5):
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def assert_frame_gap(root, missing: str, gap: int, n: int, fps: float = 30.0):
    """A sequence of ``n`` frames whose frame ``gap`` lacks the file ``missing``: the default policy names the
    file; ``on_bad_frame="skip"`` drops only that frame, counts it, and keeps every other frame's source index
    and timestamp (nothing renumbered). Returns the skipping dataset for reader-specific checks."""
    import re

    import pytest

    from slc2.data import DatasetError, open_dataset

    with pytest.raises(DatasetError, match=re.escape(missing) + ": file not found"):
        open_dataset(root)
    with pytest.warns(UserWarning, match=f"skipping frame {gap}"):
        ds = open_dataset(root, on_bad_frame="skip")
    kept = [i for i in range(n) if i != gap]
    assert [ds.source_index(i) for i in range(len(ds))] == kept
    np.testing.assert_allclose(ds.timestamps(), np.array(kept) / fps)
    assert [i for i, _ in ds.info.skipped] == [gap]
    return ds
