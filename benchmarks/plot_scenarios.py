"""Top-down pictures of the benchmark scenarios' worlds and camera paths (README, "Benchmark scenarios").

Each panel: the rooms' walls, the furniture's footprint (grey), the camera path coloured by frame index with
an arrow every 150 frames, and the GT revisits (``revisits.json`` pairs, as lines between the two cameras)
where a generated scene folder is given.

    PYTHONPATH=python python benchmarks/plot_scenarios.py [--scene NAME=DIR ...] [--out docs/scenarios.png]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def _panel(ax, name: str, scene_dir: Path | None) -> None:
    from slc2.data.synth.scenarios import scenario_config
    from slc2.data.synth.writer import scene_and_path

    cfg = scenario_config(name)
    scene, poses = scene_and_path(cfg)
    poses = poses[: cfg.frames]
    lay = scene.layout
    v = scene.vertices[scene.triangles]
    cls = scene.tri_class
    from slc2.data.synth.scene import CLASS_ID

    from matplotlib.collections import PolyCollection

    furn = ~np.isin(cls, [CLASS_ID[c] for c in ("floor", "ceiling", "rug", "picture")])
    # everything standing, seen from above, cut at 2 m (so the doorways show under their lintels)
    keep = furn & (v[:, :, 2].max(axis=1) > 0.05) & (v[:, :, 2].min(axis=1) < 2.0)
    tris = v[keep][:, :, :2]
    walls = cls[keep] == CLASS_ID["wall"]
    ax.add_collection(PolyCollection(tris[~walls], facecolors="0.8", edgecolors="none", rasterized=True))
    ax.add_collection(PolyCollection(tris[walls], facecolors="0.2", edgecolors="0.2", linewidths=0.3,
                                     rasterized=True))
    xy = poses[:, :2, 3]
    sc = ax.scatter(xy[:, 0], xy[:, 1], c=np.arange(len(xy)), s=1.5, cmap="viridis")
    for i in range(0, len(xy), 150):
        f = poses[i, :2, 2]
        ax.arrow(xy[i, 0], xy[i, 1], 0.35 * f[0], 0.35 * f[1], width=0.02, color="C3", length_includes_head=True)
        ax.annotate(str(i), xy[i], fontsize=6, xytext=(2, 2), textcoords="offset points")
    if scene_dir is not None and (scene_dir / "revisits.json").is_file():
        pairs = json.loads((scene_dir / "revisits.json").read_text())["pairs"]
        for i, j, _ in pairs[::7]:
            ax.plot([xy[i, 0], xy[j, 0]], [xy[i, 1], xy[j, 1]], c="C1", lw=0.3, alpha=0.5)
        ax.set_title(f"{name}: {len(xy)} frames, {len(pairs)} revisit pairs (every 7th drawn, orange)", fontsize=8)
    else:
        ax.set_title(f"{name}: {len(xy)} frames", fontsize=8)
    ax.set_aspect("equal")
    ax.set_xlim(-0.3, lay.rooms * lay.length + 0.3)
    ax.set_ylim(-0.3, lay.width + 0.3)
    ax.tick_params(labelsize=6)
    return sc


def main(argv=None) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", action="append", default=[], metavar="NAME=DIR",
                    help="a generated scene folder of a scenario, for its revisits")
    ap.add_argument("--out", default="docs/scenarios.png")
    args = ap.parse_args(argv)
    dirs = dict(s.split("=", 1) for s in args.scene)
    names = ["default", "multiroom", "multiroom-twin"]
    fig, axes = plt.subplots(3, 1, figsize=(9, 7.5), gridspec_kw={"height_ratios": [1, 1, 1]})
    for ax, name in zip(axes, names):
        sc = _panel(ax, name, Path(dirs[name]) if name in dirs else None)
        fig.colorbar(sc, ax=ax, label="frame", shrink=0.8)
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=130)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
