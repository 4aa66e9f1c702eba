"""``slc2 report``: the page is self-contained, shows what the run folder has (loops, views, meshes), fails in
one line on a bad folder, and loads in a real browser (headless Chromium) with every image decoded."""

from __future__ import annotations

import base64
import io
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image

from _slam_helpers import FAST, RULES

from slc2.data.synth import SynthConfig, synthesize
from slc2.app.report import build_report, mesh_preview, render_html
from slc2.app.pipeline import RunOptions, run_slam
from slc2.slam.views import load_views

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    base = tmp_path_factory.mktemp("report")
    seq = synthesize(base / "seq", SynthConfig(seed=2, frames=30, width=80, height=60))
    cfg = base / "fast.yaml"
    cfg.write_text(yaml.safe_dump(FAST))
    out = base / "run"
    # Without loop closure: the page's loop section is tested on its own below (with a loops.json written).
    run_slam(RunOptions(dataset=str(seq), out=str(out), config=str(cfg), quiet=True, align_first_gt=True,
                        loop=False, command=["slc2", "run", str(seq), "--out", str(out), "--no-loop"]))
    return out


class _Images(HTMLParser):
    def __init__(self):
        super().__init__()
        self.srcs: list[str] = []
        self.tags: set[str] = set()

    def handle_starttag(self, tag, attrs):
        self.tags.add(tag)
        if tag == "img":
            self.srcs.append(dict(attrs).get("src", ""))


def _images(page: str) -> list[Image.Image]:
    p = _Images()
    p.feed(page)
    assert not p.tags & {"script", "link", "iframe", "object", "embed"}, p.tags
    out = []
    for src in p.srcs:
        assert src.startswith("data:image/png;base64,"), src[:60]
        im = Image.open(io.BytesIO(base64.b64decode(src.split(",", 1)[1])))
        im.load()  # raises on a broken image
        out.append(im)
    return out


@pytest.mark.slow
def test_views_compare_the_render_with_the_input(run_dir):
    v = load_views(run_dir / "views.npz")
    n = len(v["frames"])
    assert 2 <= n <= 4 and v["frames"][0] == 0
    assert v["rgb_input"].shape == v["rgb_render"].shape and v["rgb_input"].dtype == np.uint8
    assert v["labels_input"].shape == v["depth_render"].shape == v["depth_input"].shape
    # A fitted map renders its keyframes: colour close (PSNR), depth within centimetres.
    mse = np.mean((v["rgb_input"].astype(float) - v["rgb_render"]) ** 2) / 255**2
    assert 10 * np.log10(1 / mse) > 15
    # The median and share, not the mean: these short runs leave parts of the later keyframes barely mapped
    # (errors of ~1 m there, on 10-40 % of the pixels: the mean was 0.22 m on one VM, under 0.15 m on others).
    err = np.abs(v["depth_input"] - v["depth_render"])[v["depth_input"] > 0]
    assert np.median(err) < 0.08 and (err < 0.1).mean() > 0.6
    assert (v["labels_input"] == v["labels_render"])[v["labels_input"] >= 0].mean() > 0.5


@pytest.mark.slow
def test_report_is_self_contained_and_complete(run_dir):
    page = render_html(run_dir)
    for needle in ("slc2 run", "ate_rmse_cm", "mesh.accuracy_cm", "frames/s", "Timings", "track",
                   "Rendered vs input", "semantic mesh", "No loops.json", "mIoU"):
        assert needle in page, needle
    assert not re.search(r"https?://|@import|url\(", page)
    imgs = _images(page)
    n_views = len(load_views(run_dir / "views.npz")["frames"])
    # trajectory + 7 per keyframe view + 2 previews x 2 meshes
    assert len(imgs) == 1 + 7 * n_views + 4
    for im in imgs:
        a = np.asarray(im.convert("RGB"))
        assert a.shape[0] > 8 and a.shape[1] > 8 and a.std() > 1.0  # not blank


@pytest.mark.slow
def test_loop_table_with_thumbnails(run_dir, tmp_path):
    d = tmp_path / "run"
    shutil.copytree(run_dir, d)
    loops = {"loops": [
        {"query_frame": 25, "place_frame": 2, "descriptor_distance": 0.31, "icp_fitness": 0.8, "accepted": True},
        {"query_frame": 28, "place_frame": 5, "descriptor_distance": 0.52, "accepted": False,
         "rejected": "icp fitness 0.12 < 0.3"},
    ]}
    (d / "loops.json").write_text(json.dumps(loops))
    page = render_html(d)
    assert "2 loop hypotheses, 1 accepted" in page and "rejected: icp fitness 0.12" in page
    assert "descriptor_distance" in page and "No thumbnails" not in page
    base = len(_images(render_html(run_dir)))
    assert len(_images(page)) == base + 4  # query and place thumbnails of both rows
    # The dataset gone: the table stays, without thumbnails.
    run = json.loads((d / "run.json").read_text())
    run["dataset"] = str(tmp_path / "moved")
    (d / "run.json").write_text(json.dumps(run))
    page = render_html(d)
    assert "No thumbnails" in page and len(_images(page)) == base


def _plane(n: int, z: float) -> tuple[np.ndarray, np.ndarray]:
    """A unit square at depth ``z`` as ``n x n`` cells of two triangles (marching-cubes sized triangles)."""
    g = np.linspace(0, 1, n + 1)
    xx, yy = np.meshgrid(g, g, indexing="ij")
    v = np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, z)], 1)
    i = (np.arange(n)[:, None] * (n + 1) + np.arange(n)[None, :]).ravel()
    f = np.concatenate([np.stack([i, i + n + 1, i + n + 2], 1), np.stack([i, i + n + 2, i + 1], 1)])
    return v, f


def test_mesh_preview_draws_the_near_side():
    # Two parallel squares, red near and blue far from a camera looking along +z: only red is seen, no holes.
    (v0, f0), (v1, f1) = _plane(40, 0.0), _plane(40, 1.0)
    v, f = np.vstack([v0, v1]), np.vstack([f0, f1 + len(v0)])
    c = np.array([[255, 0, 0]] * len(v0) + [[0, 0, 255]] * len(v1), np.uint8)
    img = mesh_preview(v, f, c, np.array([0, 0, 1.0]), np.array([0, -1.0, 0]), size=64)
    assert img.shape == (64, 64, 3)
    inner = img[2:-2, 2:-2].reshape(-1, 3).astype(int)
    assert (inner[:, 0] > 60).all() and (inner[:, 1] < 10).all() and (inner[:, 2] < 10).all()


def _cli(*args):
    env = {"PYTHONPATH": str(ROOT / "python"), "PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1"}
    env.update({k: v for k, v in os.environ.items() if k.startswith("SLC2_")})
    return subprocess.run([sys.executable, "-m", "slc2", *args], capture_output=True, text=True, env=env)


@pytest.mark.slow
def test_cli_report_and_its_errors(run_dir, tmp_path):
    out = tmp_path / "r.html"
    r = _cli("report", str(run_dir), "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert out.read_text().startswith("<!DOCTYPE html>")
    (tmp_path / "empty").mkdir()
    (tmp_path / "garbled").mkdir()
    (tmp_path / "garbled" / "run.json").write_text("{not json")
    cases = [((str(tmp_path / "nope"),), "nope"), ((str(tmp_path / "empty"),), "run.json"),
             ((str(tmp_path / "garbled"),), "run.json"),
             ((str(run_dir), "--out", str(tmp_path / "no" / "r.html")), "--out")]
    for args, needle in cases:
        r = _cli("report", *args)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and needle in lines[0] and "Traceback" not in r.stderr, r.stderr
    assert not any((tmp_path / "empty").iterdir())


@pytest.mark.slow
def test_run_writes_the_report_unless_no_report(run_dir, tmp_path):
    # The README's path for one's own data: a recording in the folder layout (here converted), run, report.
    src = json.loads((run_dir / "run.json").read_text())["dataset"]
    seq = str(tmp_path / "own")
    r = _cli("convert", src, "--out", seq, "--frames", "0:6", "--quiet")
    assert r.returncode == 0, r.stderr
    cfg = tmp_path / "rules.yaml"  # which files a run writes does not depend on its budget
    cfg.write_text(yaml.safe_dump(RULES))
    for flag, want in (([], True), (["--no-report"], False)):
        out = tmp_path / ("a" if want else "b")
        r = _cli("run", seq, "--out", str(out), "--config", str(cfg), "--no-mesh", "--quiet", *flag)
        assert r.returncode == 0, r.stderr
        assert (out / "report.html").is_file() == want and (out / "views.npz").is_file() == want
        run = json.loads((out / "run.json").read_text())
        assert run["command"][:2] == ["slc2", "run"] and run["frames"] == 6
    page = (tmp_path / "a" / "report.html").read_text()
    assert "slc2 run: own" in page and "ate_rmse_cm" in page and "Rendered vs input" in page


# ------------------------------------------------------------------------------------ a real browser
_CHECK = """<script>
window.addEventListener('load', function () {
  var r = Array.prototype.map.call(document.images, function (i) {
    return [i.complete, i.naturalWidth, i.naturalHeight]; });
  var p = document.createElement('pre'); p.id = 'imgcheck'; p.textContent = JSON.stringify(r);
  document.body.appendChild(p);
});
</script></body>"""


def _chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    msg = "no chromium on PATH (Debian: apt-get install chromium)"
    if os.environ.get("SLC2_REQUIRE_BROWSER") == "1":
        pytest.fail(msg + " and SLC2_REQUIRE_BROWSER=1")
    pytest.skip(msg)


def _browser(exe: str, *args: str) -> subprocess.CompletedProcess:
    with tempfile.TemporaryDirectory() as profile:
        cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
               "--disable-background-networking", "--disable-component-update", "--disable-sync",
               f"--user-data-dir={profile}", *args]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=180)


@pytest.mark.slow
def test_report_in_a_real_browser(run_dir, tmp_path):
    exe = _chromium()
    report = build_report(run_dir, tmp_path / "report.html")
    page = report.read_text()
    n_img = len(_images(page))
    check = tmp_path / "check.html"
    check.write_text(page.replace("</body>", _CHECK, 1))
    r = _browser(exe, "--virtual-time-budget=20000", "--dump-dom", check.as_uri())
    m = re.search(r'<pre id="imgcheck">(.*?)</pre>', r.stdout, re.S)
    assert m, (r.returncode, r.stderr[-2000:])
    seen = json.loads(m.group(1))
    assert len(seen) == n_img
    assert all(c and w > 0 and h > 0 for c, w, h in seen), seen
    shot = tmp_path / "shot.png"
    r = _browser(exe, "--window-size=1280,2400", f"--screenshot={shot}", report.as_uri())
    assert shot.is_file(), r.stderr[-2000:]
    a = np.asarray(Image.open(shot).convert("RGB")).astype(float)
    assert a.std() > 10  # not a blank page
    assert len(np.unique(a.reshape(-1, 3)[:: 7], axis=0)) > 200  # images drawn, not only text
