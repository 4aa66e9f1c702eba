"""One self-contained HTML page per run folder (``slc2 report``; ``slc2 run`` writes ``report.html``).

Everything is inside the file: images are PNG data URIs, the style sheet is inline, there is no script, font
or network reference, so the page opens the same from a mail attachment or an archive years later.

What it shows, each part only where the run folder has what it needs: the command and resolved config,
metrics (``metrics.json``, ``run.json``), timings per phase and fps, the trajectory plot (``trajectory.png``:
estimate vs ground truth top-down, side, and the error over time), the loop table (``loops.json``: query and
place with thumbnails read back from the dataset, the result, overlap, descriptor distance and ICP correction;
every other field of the hypotheses behind a ``<details>`` toggle), rendered-versus-input colour, depth and
semantics at a few keyframes (``views.npz``; a depth scale bar per keyframe and a legend of the classes shown)
and off-screen mesh previews (``mesh.ply``, ``mesh_semantic.ply``). The plots of a run with fewer than two
poses (``trajectory.png``, ``loops.png``: empty axes) are left out.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import warnings
from pathlib import Path

import numpy as np

from .._atomic import atomic_write

__all__ = ["ReportError", "build_report", "render_html", "mesh_preview", "png_data_uri"]


class ReportError(ValueError):
    """A run folder the report cannot be built from (message names the file)."""


# ----------------------------------------------------------------------------------------- small helpers
def png_data_uri(img: np.ndarray) -> str:
    """``uint8 [H, W, 3]`` or ``[H, W]`` as a ``data:image/png;base64,...`` URI."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img, dtype=np.uint8)).save(buf, format="PNG", optimize=False)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _file_uri(path: Path) -> str | None:
    """A PNG file as a data URI (None if absent or not a PNG)."""
    if not path.is_file():
        return None
    raw = path.read_bytes()
    if not raw.startswith(b"\x89PNG\r\n\x1a\n"):
        return None
    return "data:image/png;base64," + base64.b64encode(raw).decode("ascii")


def _read_json(path: Path, required: bool = False) -> dict | None:
    if not path.is_file():
        if required:
            raise ReportError(f"{path}: file not found (is this a folder written by slc2 run?)")
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ReportError(f"{path}: not readable JSON ({exc})") from None


def colorize_depth(depth: np.ndarray, vmax: float) -> np.ndarray:
    """``float [H, W]`` metres to ``uint8 [H, W, 3]`` (turbo colour map over ``[0, vmax]``; invalid 0 black)."""
    from matplotlib import colormaps

    x = np.clip(np.asarray(depth, np.float64) / max(vmax, 1e-6), 0.0, 1.0)
    rgb = (colormaps["turbo"](x)[..., :3] * 255).astype(np.uint8)
    rgb[~(np.asarray(depth) > 0)] = 0
    return rgb


def colorize_labels(labels: np.ndarray) -> np.ndarray:
    """``int [H, W]`` class ids to ``uint8 [H, W, 3]`` with the semantic mesh's palette (-1 grey)."""
    from ..model.mesh import label_colors

    lab = np.asarray(labels).astype(np.int64)
    return label_colors(lab.ravel()).reshape(*lab.shape, 3)


def _upscale(img: np.ndarray, factor: int) -> np.ndarray:
    return img if factor <= 1 else np.repeat(np.repeat(img, factor, axis=0), factor, axis=1)


def _fmt(v) -> str:
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        return f"{v:.4g}" if abs(v) < 1e4 else f"{v:.0f}"
    return str(v)


def plural(n, word: str, plural: str | None = None) -> str:
    """``"1 frame"``, ``"2 frames"``, ``"1 loop hypothesis"`` (``plural`` where adding "s" is wrong); a count
    that is not a number (missing: None) is printed as it is, with the plural."""
    many = plural or word + "s"
    return f"{_fmt(n)} {word if isinstance(n, (int, float)) and not isinstance(n, bool) and n == 1 else many}"


def _flat(d: dict, prefix: str = "") -> list[tuple[str, object]]:
    out = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out += _flat(v, key + ".")
        elif not isinstance(v, list):
            out.append((key, v))
    return out


def _table(rows: list[tuple], head: tuple | None = None) -> str:
    h = "" if head is None else "<tr>" + "".join(f"<th>{html.escape(str(c))}</th>" for c in head) + "</tr>"
    body = "".join("<tr>" + "".join(f"<td>{c if isinstance(c, _Raw) else html.escape(_fmt(c))}</td>" for c in r)
                   + "</tr>" for r in rows)
    return f"<table>{h}{body}</table>"


class _Raw(str):
    """HTML already escaped (an image tag in a table cell)."""


def _img(uri: str, alt: str, width: int | None = None) -> _Raw:
    w = f' width="{width}"' if width else ""
    return _Raw(f'<img src="{uri}" alt="{html.escape(alt)}"{w}>')


# ----------------------------------------------------------------------------------------- mesh previews
def _up_vector(poses: np.ndarray | None) -> np.ndarray:
    """World "up" from the cameras: handheld and robot cameras stay roughly upright, so up is the mean of
    their -y axes (OpenCV: y points down in the image); -y of the world without poses."""
    if poses is None or not len(poses):
        return np.array([0.0, -1.0, 0.0])
    up = -poses[:, :3, 1].mean(0)
    n = np.linalg.norm(up)
    return up / n if n > 1e-6 else np.array([0.0, -1.0, 0.0])


def mesh_preview(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None, view_dir: np.ndarray,
                 up: np.ndarray, size: int = 360) -> np.ndarray:
    """An orthographic, Lambert-shaded picture of a mesh by z-buffered splats of face samples.

    Args:
        vertices: ``[V, 3]``. faces: ``[F, 3]``. colors: ``uint8 [V, 3]`` or None (grey).
        view_dir: ``[3]`` direction the camera looks along. up: ``[3]`` screen up (made orthogonal).
        size: the longer image side in pixels.

    Returns:
        ``uint8 [h, w, 3]`` on a white background.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    fwd = np.asarray(view_dir, np.float64) / np.linalg.norm(view_dir)
    right = np.cross(fwd, up)
    if np.linalg.norm(right) < 1e-6:
        right = np.cross(fwd, [1.0, 0.0, 0.0]) if abs(fwd[0]) < 0.9 else np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    sup = np.cross(right, fwd)
    tri = v[f]  # [F, 3, 3]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    light = -fwd + 0.5 * sup
    light /= np.linalg.norm(light)
    shade = 0.3 + 0.7 * np.abs(normal @ light)
    col = np.full((len(f), 3), 180.0) if colors is None else np.asarray(colors, np.float64)[f].mean(1)
    # Samples at the centroid and halfway to each corner: triangles larger than a pixel leave no holes.
    bary = np.array([[1 / 3, 1 / 3, 1 / 3], [2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3]])
    pts = np.einsum("sk,fkd->fsd", bary, tri).reshape(-1, 3)
    rgb = np.repeat(np.clip(col * shade[:, None], 0, 255), len(bary), axis=0)
    x, y, z = pts @ right, pts @ sup, pts @ fwd
    vx, vy = v[np.unique(f)] @ right, v[np.unique(f)] @ sup  # framed by the vertices, not the samples
    lo_x, lo_y, hi_y = vx.min(), vy.min(), vy.max()
    ext = max(vx.max() - lo_x, hi_y - lo_y, 1e-9)
    px = ext / size
    w = min(size, int((vx.max() - lo_x) / px) + 1)
    h = min(size, int((hi_y - lo_y) / px) + 1)
    cx = np.clip(((x - lo_x) / px).astype(np.int64), 0, w - 1)
    cy = np.clip(((hi_y - y) / px).astype(np.int64), 0, h - 1)
    # Splat radius from the typical edge length, so a coarse mesh is drawn closed.
    edge = np.median(np.linalg.norm(tri[:, 1] - tri[:, 0], axis=1)) if len(f) else px
    r = int(min(3, max(0, math.ceil(0.5 * edge / px) - 1)))
    img = np.full((h * w, 3), 255, np.uint8)
    zbuf = np.full(h * w, np.inf)
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            qx, qy = cx + dx, cy + dy
            ok = (qx >= 0) & (qx < w) & (qy >= 0) & (qy < h)
            idx = qy[ok] * w + qx[ok]
            zz = z[ok]
            order = np.lexsort((zz, idx))  # by pixel, nearest first
            idx_s, z_s = idx[order], zz[order]
            first = np.ones(len(idx_s), bool)
            first[1:] = idx_s[1:] != idx_s[:-1]
            sel_idx, sel_z, src = idx_s[first], z_s[first], np.flatnonzero(ok)[order[first]]
            nearer = sel_z < zbuf[sel_idx]
            zbuf[sel_idx[nearer]] = sel_z[nearer]
            img[sel_idx[nearer]] = rgb[src[nearer]].astype(np.uint8)
    return img.reshape(h, w, 3)


def _read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None] | None:
    import open3d as o3d

    from ..eval.mesh import native_output_silenced

    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error), native_output_silenced():
        m = o3d.io.read_triangle_mesh(str(path))
    v, f = np.asarray(m.vertices), np.asarray(m.triangles)
    if not len(v) or not len(f):
        return None
    c = (np.asarray(m.vertex_colors) * 255).round().astype(np.uint8) if m.has_vertex_colors() else None
    return v, f, c


def mesh_previews(run_dir: Path, poses: np.ndarray | None, size: int = 360) -> list[tuple[str, str]]:
    """``(caption, data URI)`` for a top-down and an oblique view of each mesh of the run."""
    up = _up_vector(poses)
    side = np.cross(up, [1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.cross(up, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    if poses is not None and len(poses):
        look = poses[:, :3, 2].mean(0)  # the cameras' mean viewing direction, made horizontal
        look = look - (look @ up) * up
        if np.linalg.norm(look) > 1e-3:
            side = look / np.linalg.norm(look)
    oblique = side - 0.8 * up
    out = []
    for name, label in (("mesh.ply", "colour mesh"), ("mesh_semantic.ply", "semantic mesh")):
        p = run_dir / name
        if not p.is_file():
            continue
        mesh = _read_mesh(p)
        if mesh is None:
            continue
        v, f, c = mesh
        for view, d in (("top-down", -up), ("oblique", oblique)):
            out.append((f"{label}, {view} ({plural(len(f), 'triangle')})",
                        png_data_uri(mesh_preview(v, f, c, d, up, size))))
    return out


# ----------------------------------------------------------------------------------------- keyframe views
def view_scores(views: dict[str, np.ndarray]) -> list[dict]:
    """Per view: colour PSNR (dB), mean absolute depth error (cm, valid input depth) and, with labels,
    pixel accuracy (%, known input labels)."""
    rows = []
    for i, frame in enumerate(views["frames"]):
        a = views["rgb_input"][i].astype(np.float64) / 255
        b = views["rgb_render"][i].astype(np.float64) / 255
        mse = float(np.mean((a - b) ** 2))
        d_in, d_out = views["depth_input"][i], views["depth_render"][i]
        valid = d_in > 0
        row = {"frame": int(frame), "psnr_db": 10 * math.log10(1 / max(mse, 1e-12)),
               "depth_l1_cm": float(np.abs(d_in[valid] - d_out[valid]).mean() * 100) if valid.any() else float("nan")}
        if "labels_input" in views:
            li, lo = views["labels_input"][i], views["labels_render"][i]
            known = li >= 0
            row["label_accuracy_pct"] = float((li[known] == lo[known]).mean() * 100) if known.any() else float("nan")
        rows.append(row)
    return rows


def semantic_miou(views: dict[str, np.ndarray]) -> float | None:
    """Mean IoU (%) over the classes in the input labels of all views, or None without labels."""
    if "labels_input" not in views:
        return None
    from ..eval.semantics import confusion_matrix, scores_from_confusion

    li, lo = views["labels_input"], views["labels_render"]
    n = int(max(li.max(initial=-1), lo.max(initial=-1))) + 1
    if n <= 0 or not (li >= 0).any():
        return None
    return 100 * scores_from_confusion(confusion_matrix(lo, li, n), []).miou


def _gradient(vmax_text: str, label: str, note: str = "") -> str:
    """A colour scale bar of :func:`colorize_depth` (turbo, 0 to ``vmax``) as a CSS gradient (no image)."""
    from matplotlib import colormaps

    stops = ", ".join("#%02x%02x%02x" % tuple(int(c * 255) for c in colormaps["turbo"](x)[:3])
                      for x in np.linspace(0, 1, 11))
    return (f'<span class="scale">{html.escape(label)} <span>0</span><span class="bar" style="background:'
            f'linear-gradient(to right, {stops})"></span><span>{html.escape(vmax_text)}</span>'
            + (f' <span class="note">{html.escape(note)}</span>' if note else "") + "</span>")


def _legend(views: dict[str, np.ndarray], class_names: list[str]) -> str:
    """Swatches of the classes the views' input and rendered labels show, named from the dataset where its
    names are known (``class N`` otherwise), with the palette of :func:`colorize_labels`."""
    from ..model.mesh import label_colors

    ids = np.unique(np.concatenate([np.asarray(views[k]).ravel() for k in ("labels_input", "labels_render")
                                    if k in views]))
    if not ids.size:
        return ""
    cols = label_colors(ids.astype(np.int64))
    items = []
    for c, rgb in zip(ids.tolist(), cols):
        name = "unknown" if c < 0 else (class_names[c] if c < len(class_names) else f"class {c}")
        items.append(f'<span class="item"><span class="sw" style="background:#{int(rgb[0]):02x}{int(rgb[1]):02x}'
                     f'{int(rgb[2]):02x}"></span>{html.escape(f"{c}: {name}" if c >= 0 else name)}</span>')
    return f'<p class="legend">Semantic classes shown: {"".join(items)}</p>'


def _views_html(views: dict[str, np.ndarray], class_names: list[str] | None = None) -> str:
    scores = {r["frame"]: r for r in view_scores(views)}
    parts = [_legend(views, list(class_names or []))] if "labels_input" in views else []
    width = views["rgb_input"].shape[2]
    up = max(1, 240 // max(width, 1))
    for i, frame in enumerate(views["frames"]):
        d_in, d_out = views["depth_input"][i], views["depth_render"][i]
        vmax = float(np.percentile(d_in[d_in > 0], 99)) if (d_in > 0).any() else float(d_out.max())
        err = np.where(d_in > 0, np.abs(d_out - d_in), 0.0)
        cells = [
            ("input colour", views["rgb_input"][i]), ("rendered colour", views["rgb_render"][i]),
            ("input depth", colorize_depth(d_in, vmax)), ("rendered depth", colorize_depth(d_out, vmax)),
            ("|depth error| (0-10 cm)", colorize_depth(np.where(d_in > 0, err + 1e-9, 0), 0.1)),
        ]
        if "labels_input" in views:
            cells += [("input semantics", colorize_labels(views["labels_input"][i])),
                      ("rendered semantics", colorize_labels(views["labels_render"][i]))]
        s = scores[int(frame)]
        cap = f"frame {int(frame)}: colour PSNR {s['psnr_db']:.2f} dB, depth L1 {s['depth_l1_cm']:.2f} cm"
        if "label_accuracy_pct" in s:
            cap += f", label accuracy {s['label_accuracy_pct']:.1f} %"
        figs = "".join(f"<figure>{_img(png_data_uri(_upscale(img, up)), f'{name}, frame {int(frame)}')}"
                       f"<figcaption>{html.escape(name)}</figcaption></figure>" for name, img in cells)
        scales = (_gradient(f"{vmax:.2f} m", "depth:", "black: no depth") + " "
                  + _gradient("10 cm", "|depth error|:"))
        parts.append(f'<h3>{html.escape(cap)}</h3><div class="row">{figs}</div><p>{scales}</p>')
    return "".join(parts)


# ----------------------------------------------------------------------------------------- loops
_LOOP_KEYS = ("query_frame", "place_frame")


def _run_dataset(run: dict):
    """The run's dataset (from the frame it started at), or None where it cannot be opened (moved, gone)."""
    from ..data import DatasetError, open_dataset

    path = run.get("dataset")
    if not path or not Path(path).is_dir():
        return None
    try:
        with warnings.catch_warnings():  # the run said them already (default intrinsics, skipped frames)
            warnings.simplefilter("ignore")
            return open_dataset(path, kind=run.get("kind"), start=int(run.get("start_frame") or 0), check="exists")
    except (DatasetError, OSError, ValueError):
        return None


def _thumbnail_source(ds):
    """A function frame index -> uint8 thumbnail, from the run's dataset ``ds``; None without one."""
    from ..data import DatasetError

    if ds is None:
        return None

    def thumb(i: int) -> np.ndarray | None:
        from PIL import Image

        try:
            rgb = ds[int(i)].rgb
        except (DatasetError, IndexError, OSError, ValueError):
            return None
        img = Image.fromarray(rgb)
        img.thumbnail((128, 128))
        return np.asarray(img)

    return thumb


def _correction(h: dict) -> str:
    """ICP's correction of a hypothesis as ``0.040 m / 0.90 deg`` (empty before ICP ran)."""
    m, d = h.get("icp_correction_m"), h.get("icp_correction_deg")
    if not isinstance(m, (int, float)) or not isinstance(d, (int, float)):
        return ""
    return f"{m:.3f} m / {d:.2f} deg"


#: The loop table's columns (the rest of loops.json's fields are behind a <details> toggle): header, value.
_LOOP_COLUMNS = (
    ("result", lambda h: "accepted" if h.get("accepted") is True else f"rejected: {h.get('rejected', '')}"),
    ("overlap", lambda h: h.get("overlap", "")),
    ("descriptor distance", lambda h: h.get("descriptor_distance", "")),
    ("ICP correction", _correction),
)


def _loops_html(loops: dict, run: dict, run_dir: Path, ds=None, plots: bool = True) -> str:
    items = loops.get("loops", []) if isinstance(loops, dict) else []
    accepted = sum(1 for h in items if h.get("accepted") is True)
    parts = [f"<p>{plural(len(items), 'loop hypothesis', 'loop hypotheses')}, {accepted} accepted.</p>"]
    png = _file_uri(run_dir / "loops.png") if plots else None
    if png:
        parts.append(_img(png, "trajectory with loop edges"))
    if not items:
        return "".join(parts)
    thumb = _thumbnail_source(ds)
    if thumb is None:
        parts.append("<p>No thumbnails: the run's dataset folder could not be opened.</p>")
    extra = []
    for h in items:
        for k, v in h.items():
            if k not in _LOOP_KEYS and k not in extra and not isinstance(v, (dict, list)):
                extra.append(k)
    rows = []
    cache: dict[int, str | None] = {}

    def cell(i) -> object:
        if thumb is None or i is None:
            return i
        if int(i) not in cache:
            t = thumb(int(i))
            cache[int(i)] = None if t is None else png_data_uri(t)
        uri = cache[int(i)]
        return i if uri is None else _Raw(f"{_img(uri, f'frame {int(i)}')}<br>{int(i)}")

    for h in items:
        rows.append((cell(h.get("query_frame")), cell(h.get("place_frame")), *[f(h) for _, f in _LOOP_COLUMNS]))
    parts.append(_table(rows, ("query", "place", *[name for name, _ in _LOOP_COLUMNS])))
    # every field, one row per hypothesis: wide, so folded away and scrolling sideways inside its box
    full = [(h.get("query_frame"), h.get("place_frame"), *[h.get(k, "") for k in extra]) for h in items]
    parts.append(f"<details><summary>all {len(extra) + 2} fields of each hypothesis (loops.json)</summary>"
                 f'<div class="wide">{_table(full, ("query_frame", "place_frame", *extra))}</div></details>')
    return "".join(parts)


# ----------------------------------------------------------------------------------------- the page
_CSS = """
body{font-family:sans-serif;margin:1.5em;color:#222;max-width:1400px}
h1{font-size:1.5em}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:1.6em}h3{font-size:1em}
table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ddd;padding:.25em .6em;text-align:left;
vertical-align:top;font-size:.9em}th{background:#f3f3f3}pre{background:#f7f7f7;padding:.6em;overflow:auto;
font-size:.85em;max-height:30em}.row{display:flex;flex-wrap:wrap;gap:.6em}figure{margin:0}
figcaption{font-size:.8em;color:#555}img{image-rendering:pixelated;max-width:100%}.note{color:#777}
.wide{overflow-x:auto;max-width:100%}.scale{font-size:.8em;color:#555;margin-right:1.5em;white-space:nowrap}
.scale .bar{display:inline-block;width:12em;height:.8em;margin:0 .3em;vertical-align:middle;border:1px solid #999}
.legend{font-size:.85em}.legend .item{white-space:nowrap;margin-right:1em}.sw{display:inline-block;width:.9em;
height:.9em;margin-right:.3em;vertical-align:middle;border:1px solid #999}
"""


def _read_poses(path: Path) -> np.ndarray | None:
    """c2w ``[N, 4, 4]`` from a TUM file, or None."""
    if not path.is_file():
        return None
    from ..data.trajectory import read_tum

    try:
        return read_tum(path).poses
    except (OSError, ValueError):
        return None


def render_html(run_dir: str | Path) -> str:
    """The report page of a run folder, as one HTML string.

    Raises:
        ReportError: the folder or its ``run.json`` is missing or unreadable.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ReportError(f"{run_dir}: run folder not found")
    if not (run_dir / "run.json").is_file() and (run_dir / "summary.json").is_file():
        return render_sweep_html(run_dir)
    run = _read_json(run_dir / "run.json", required=True)
    metrics = _read_json(run_dir / "metrics.json") or run.get("metrics") or {}
    loops = _read_json(run_dir / "loops.json")
    poses = _read_poses(run_dir / "trajectory.txt")
    sec: list[str] = []

    # command and config
    cmd = run.get("command")
    cmd_s = " ".join(cmd) if cmd else "(not recorded)"
    cfg = (run_dir / "config.yaml").read_text() if (run_dir / "config.yaml").is_file() else "(config.yaml missing)"
    sec.append("<h2>Command and configuration</h2>"
               + _table([("command", cmd_s), ("dataset", run.get("dataset", "")), ("preset", run.get("preset", "")),
                         ("device", run.get("device", "")), ("seed", run.get("seed", "")),
                         ("versions", ", ".join(f"{k} {v}" for k, v in (run.get("versions") or {}).items())),
                         ("backends", ", ".join(f"{k}: {v}" for k, v in (run.get("backends") or {}).items()))])
               + f"<details><summary>config.yaml</summary><pre>{html.escape(cfg)}</pre></details>")

    # metrics
    views = None
    if (run_dir / "views.npz").is_file():
        from ..slam.views import load_views

        try:
            views = load_views(run_dir / "views.npz")
        except (OSError, ValueError) as exc:
            raise ReportError(f"{run_dir / 'views.npz'}: not readable ({exc})") from None
    mrows = []
    if metrics:
        for k, v in _flat(metrics):
            if k == "frames":  # the poses the ATE compared: said once, with the run's frames below when equal
                if v == run.get("frames"):
                    continue
                k = "frames with ground truth (ATE)"
            mrows.append((k, v))
    else:
        mrows.append(("trajectory", "no ground truth: no ATE"))
    for k in ("loops_detected", "loops_accepted"):
        if k in run:
            mrows.append((k, run[k]))
    if views is not None:
        miou = semantic_miou(views)
        if miou is not None:
            mrows.append(("semantics: mIoU at the keyframes below (%)", miou))
    mrows += [("frames", run.get("frames")), ("frames skipped", run.get("frames_skipped")),
              ("keyframes", run.get("keyframes")), ("out-of-bounds depth share", run.get("out_of_bounds_fraction"))]
    sec.append("<h2>Metrics</h2>" + _table(mrows, ("metric", "value")))

    # timings
    trows = [(name, p.get("seconds"), p.get("ms_per_frame")) for name, p in (run.get("phases") or {}).items()]
    viewer = run.get("viewer")
    sec.append("<h2>Timings</h2>"
               + f"<p>{plural(run.get('frames'), 'frame')} in {_fmt(run.get('seconds'))} s: "
               + f"<b>{_fmt(run.get('fps'))} frames/s</b> (first frame read to last pose written); "
               + f"peak RSS {_fmt(run.get('peak_rss_mb'))} MB, {plural(run.get('threads'), 'thread')}.</p>"
               + _table(trows, ("phase", "seconds", "ms per frame"))
               + ("" if not viewer else "<p>Viewer stream: " + html.escape(
                   ", ".join(f"{k} {_fmt(v)}" for k, v in _flat(viewer))) + "</p>"))

    # trajectory: a run of fewer than two poses has nothing to draw (its plots are empty axes)
    n_poses = len(poses) if poses is not None else run.get("frames")
    plots = not (isinstance(n_poses, int) and n_poses < 2)
    traj = _file_uri(run_dir / "trajectory.png") if plots else None
    if not plots:
        sec.append(f'<h2>Trajectory</h2><p class="note">{plural(n_poses, "pose")}: no trajectory to plot.</p>')
    else:
        sec.append("<h2>Trajectory</h2>" + (_img(traj, "trajectory: estimate vs ground truth, error over time")
                                            if traj else '<p class="note">trajectory.png missing</p>'))

    # loops (thumbnails) and the views' legend (class names) read the run's dataset, where either needs it
    has_loops = isinstance(loops, dict) and bool(loops.get("loops"))
    ds = _run_dataset(run) if has_loops or (views is not None and "labels_input" in views) else None
    if loops is not None:
        sec.append("<h2>Loop closures</h2>" + _loops_html(loops, run, run_dir, ds, plots))
    else:
        sec.append('<h2>Loop closures</h2><p class="note">No loops.json in this run (loop closure off or not '
                   'part of this build).</p>')

    # views
    if views is not None and len(views.get("frames", [])):
        sec.append("<h2>Rendered vs input at keyframes</h2>"
                   "<p>The map rendered at each keyframe's estimated pose (depth-guided samples, as in training).</p>"
                   + _views_html(views, list(ds.info.class_names) if ds is not None else []))
    else:
        sec.append('<h2>Rendered vs input at keyframes</h2><p class="note">No views.npz in this run.</p>')

    # meshes
    previews = mesh_previews(run_dir, poses)
    if previews:
        figs = "".join(f"<figure>{_img(uri, cap)}<figcaption>{html.escape(cap)}</figcaption></figure>"
                       for cap, uri in previews)
        sec.append(f'<h2>Mesh</h2><div class="row">{figs}</div>')
    else:
        sec.append('<h2>Mesh</h2><p class="note">No mesh in this run.</p>')

    title = f"slc2 run: {Path(str(run.get('dataset', run_dir))).name}"
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>"
            f"<h1>{html.escape(title)}</h1><p class=\"note\">{html.escape(str(run_dir.resolve()))}</p>"
            + "".join(sec) + "</body></html>\n")


def render_sweep_html(sweep_dir: str | Path) -> str:
    """The page of an ``slc2 sweep`` output folder: its ``summary.json`` as the table of ``summary.md`` (mean
    +- sample std (n) per dataset and config, the average rows, the failed cells).

    Raises:
        ReportError: ``summary.json`` is missing, unreadable or not a sweep summary.
    """
    from .sweep.table import render_markdown

    sweep_dir = Path(sweep_dir)
    summary = _read_json(sweep_dir / "summary.json", required=True)
    if not isinstance(summary, dict) or not {"cells", "table", "average"} <= set(summary):
        raise ReportError(f"{sweep_dir / 'summary.json'}: not an slc2 sweep summary (needs cells, table, average)")
    parts, rows = [], []
    for line in render_markdown(summary).splitlines()[1:]:  # the "# Sweep summary" title becomes the h1
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            if not all(set(c) <= set("-") for c in cells):
                rows.append(cells)
            continue
        if rows:
            head, body = rows[0], rows[1:]
            parts.append("<table><tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in head) + "</tr>"
                         + "".join("<tr>" + "".join(f"<td>{html.escape(c.replace('**', ''))}</td>" for c in r)
                                   + "</tr>" for r in body) + "</table>")
            rows = []
        if line.strip():
            parts.append(f"<p>{html.escape(line.lstrip('- '))}</p>")
    if rows:
        parts.append(_table([tuple(r) for r in rows[1:]], tuple(rows[0])))
    title = f"slc2 sweep: {sweep_dir.resolve().name}"
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>"
            f"<h1>{html.escape(title)}</h1><p class=\"note\">{html.escape(str(sweep_dir.resolve()))}</p>"
            + "".join(parts) + "</body></html>\n")


def build_report(run_dir: str | Path, out: str | Path | None = None) -> Path:
    """Write the report of ``run_dir`` to ``out`` (default ``run_dir/report.html``) atomically; returns it."""
    run_dir = Path(run_dir)
    page = render_html(run_dir)
    path = Path(out) if out is not None else run_dir / "report.html"
    atomic_write(path, page)
    return path
