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


# ------------------------------------------------------------------------------------ a hand-made run folder
# The page's rules on a run folder written by hand (no SLAM run): fast, and every value known.
_HYPOTHESIS = {  # the fields the loop layer records for one hypothesis (slam/loops.py), ICP run, rejected
    "query_frame": 2, "place_frame": 0, "query_keyframe": 2, "place_keyframe": 0, "descriptor_distance": 1.141,
    "overlap": 0.5702, "semantic_agreement": 0.96, "semantic_points": 824, "semantics_source": "rendered",
    "detect_ms": 14.2, "detected": True, "accepted": False, "icp_fitness": 0.86, "icp_rmse": 0.0134,
    "icp_correspondences": 11450, "icp_correction_m": 0.0402, "icp_correction_deg": 0.897, "icp_ms": 225.9,
    "rejected": "ICP correction 0.040 m / 0.90 deg below 0.05 m / 2.5 deg: already consistent",
    "query_source_index": 2, "place_source_index": 0,
}
_ACCEPTED = {**{k: v for k, v in _HYPOTHESIS.items() if k != "rejected"}, "query_frame": 1, "accepted": True,
             "icp_correction_m": 0.081, "icp_correction_deg": 3.2, "pgo_nodes": 3, "pgo_cost_before": 1.5,
             "pgo_cost_after": 0.1, "pgo_iterations": 4, "pgo_update_ms": 3.0, "ba_ms": 12.0,
             "max_keyframe_shift_m": 0.05}


def _hand_run(root: Path, frames: int = 3, threads: int = 1, loops: list | None = None, labels: bool = True) -> Path:
    from slc2.slam.views import save_views

    seq = root / "seq"  # slc2's folder layout, with class names
    (seq / "color").mkdir(parents=True)
    (seq / "depth").mkdir()
    for i in range(3):
        Image.fromarray(np.full((12, 16, 3), 40 * i + 20, np.uint8)).save(seq / "color" / f"{i:06d}.png")
        Image.fromarray(np.full((12, 16), 1500, np.uint16)).save(seq / "depth" / f"{i:06d}.png")
    (seq / "intrinsics.json").write_text(json.dumps({"fx": 20.0, "fy": 20.0, "cx": 7.5, "cy": 5.5, "width": 16,
                                                     "height": 12, "depth_scale": 1000,
                                                     "class_names": ["wall", "floor", "chair"]}))
    run = root / "run"
    run.mkdir()
    (run / "run.json").write_text(json.dumps({
        "dataset": str(seq.resolve()), "kind": None, "start_frame": 0, "frames": frames, "frames_skipped": 0,
        "keyframes": 1, "seconds": 2.0, "fps": frames / 2.0, "threads": threads, "peak_rss_mb": 700.0,
        "phases": {"track": {"seconds": 1.0, "ms_per_frame": 333.0}}, "command": ["slc2", "run", str(seq)],
        "preset": "cpu", "device": "cpu", "seed": 0}))
    (run / "metrics.json").write_text(json.dumps({"ate_rmse_cm": 1.5, "frames": frames}))
    rows = [f"{k / 30:.6f} {0.01 * k:.6f} 0 0 0 0 0 1" for k in range(frames)]
    (run / "trajectory.txt").write_text("\n".join(rows) + "\n")
    plot = np.zeros((40, 60, 3), np.uint8)
    plot[::3] = 200  # any picture: the page embeds the files it finds
    for name in ("trajectory.png", "loops.png"):
        Image.fromarray(plot).save(run / name)
    (run / "loops.json").write_text(json.dumps({"summary": {}, "loops": loops or []}))
    d = np.full((1, 12, 16), 1.5, np.float32)
    d[0, 0, :4] = 0.0  # no depth there
    views = {"frames": np.array([0]), "rgb_input": np.full((1, 12, 16, 3), 90, np.uint8),
             "rgb_render": np.full((1, 12, 16, 3), 80, np.uint8), "depth_input": d, "depth_render": d + 0.01}
    if labels:
        lab = np.zeros((1, 12, 16), np.int16)
        lab[0, 6:] = 2
        lab[0, 0, 0] = -1
        views.update(labels_input=lab, labels_render=np.where(lab == 2, 1, lab).astype(np.int16))
    save_views(run / "views.npz", views)
    return run


class _Tables(HTMLParser):
    """Every <table> as its rows of cell texts, and whether it sat inside a <details>."""

    def __init__(self):
        super().__init__()
        self.tables: list[tuple[bool, list[list[str]]]] = []
        self._details = 0
        self._cell: list[str] | None = None

    def handle_starttag(self, tag, attrs):
        if tag == "details":
            self._details += 1
        elif tag == "table":
            self.tables.append((self._details > 0, []))
        elif tag == "tr":
            self.tables[-1][1].append([])
        elif tag in ("td", "th"):
            self._cell = []

    def handle_endtag(self, tag):
        if tag == "details":
            self._details -= 1
        elif tag in ("td", "th") and self._cell is not None:
            self.tables[-1][1][-1].append("".join(self._cell).strip())
            self._cell = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)


def _tables(page: str) -> list[tuple[bool, list[list[str]]]]:
    p = _Tables()
    p.feed(page)
    return p.tables


def test_loop_table_shows_the_columns_that_matter_and_folds_the_rest(tmp_path):
    run = _hand_run(tmp_path, loops=[_ACCEPTED, _HYPOTHESIS])
    page = render_html(run)
    loop_tables = [(folded, rows) for folded, rows in _tables(page) if rows and rows[0][:2] in (
        ["query", "place"], ["query_frame", "place_frame"])]
    (shown, main), (folded, full) = loop_tables
    assert not shown and folded
    assert main[0] == ["query", "place", "result", "overlap", "descriptor distance", "ICP correction"]
    assert main[1][2] == "accepted" and main[1][5] == "0.081 m / 3.20 deg"
    assert main[2][2].startswith("rejected: ICP correction 0.040 m") and main[2][3:] == ["0.5702", "1.141",
                                                                                        "0.040 m / 0.90 deg"]
    assert main[1][0] == "1" and main[2][0] == "2"  # under the thumbnails, the frame numbers
    # behind the toggle: every field of loops.json, once per hypothesis
    assert set(full[0]) == set(_HYPOTHESIS) | set(_ACCEPTED) and len(full) == 3
    assert "2 loop hypotheses, 1 accepted" in page
    assert "1 loop hypothesis, 1 accepted" in render_html(_hand_run(tmp_path / "one", loops=[_ACCEPTED]))


def test_metrics_say_frames_once_and_counts_read_as_english(tmp_path):
    run = _hand_run(tmp_path, frames=3, threads=1)
    page = render_html(run)
    metrics = next(rows for _, rows in _tables(page) if rows and rows[0] == ["metric", "value"])
    assert [r[0] for r in metrics].count("frames") == 1 and ["frames", "3"] in metrics
    assert "3 frames in 2 s" in page and "1 thread." in page and "1 threads" not in page
    # the ATE over fewer frames than the run (poses without ground truth): both, told apart
    (run / "metrics.json").write_text(json.dumps({"ate_rmse_cm": 1.5, "frames": 2}))
    metrics = next(rows for _, rows in _tables(render_html(run)) if rows and rows[0] == ["metric", "value"])
    assert ["frames", "3"] in metrics and ["frames with ground truth (ATE)", "2"] in metrics
    page = render_html(_hand_run(tmp_path / "b", frames=2, threads=4))
    assert "2 frames in 2 s" in page and "4 threads." in page


def test_views_have_a_depth_scale_and_a_class_legend(tmp_path):
    from slc2.model.mesh import label_colors

    page = render_html(_hand_run(tmp_path))
    # a scale bar per keyframe, from 0 to the colour map's top (the 99th percentile of the input depth)
    assert re.search(r'depth: <span>0</span><span class="bar" style="background:linear-gradient\(to right, '
                     r'#[0-9a-f]{6}(, #[0-9a-f]{6}){10}\)"></span><span>1\.50 m</span>', page)
    assert "|depth error|: <span>0</span>" in page and "<span>10 cm</span>" in page and "black: no depth" in page
    # the legend: the classes the input and rendered labels show, named from the dataset, in their colours
    legend = re.search(r'<p class="legend">(.*?)</p>', page).group(1)
    names = re.findall(r'background:#([0-9a-f]{6})"></span>([^<]+)</span>', legend)
    assert [n for _, n in names] == ["unknown", "0: wall", "1: floor", "2: chair"]
    want = label_colors(np.array([-1, 0, 1, 2]))
    assert [c for c, _ in names] == ["%02x%02x%02x" % tuple(int(v) for v in rgb) for rgb in want]
    # without masks: no legend; without the dataset: ids only
    assert 'class="legend"' not in render_html(_hand_run(tmp_path / "b", labels=False))
    run = _hand_run(tmp_path / "c")
    shutil.rmtree(tmp_path / "c" / "seq")
    assert "2: class 2</span>" in render_html(run)
    assert not re.search(r"https?://|@import|url\(", page)  # still self-contained


def test_one_frame_run_leaves_out_the_empty_plots(tmp_path):
    many = render_html(_hand_run(tmp_path / "a", frames=3, loops=[_ACCEPTED]))
    assert 'alt="trajectory: estimate vs ground truth' in many and 'alt="trajectory with loop edges"' in many
    one = render_html(_hand_run(tmp_path / "b", frames=1, loops=[]))
    assert 'alt="trajectory: estimate vs ground truth' not in one and 'alt="trajectory with loop edges"' not in one
    assert "1 pose: no trajectory to plot." in one and "1 frame in 2 s" in one
    assert len(_images(one)) == 7  # the keyframe's views only (colour, depth, error, semantics)
