"""``slc2 demo``: the main job on the built-in synthetic scene.

Until the SLAM lands (later issues), the demo runs what the toolkit has: it generates the default synthetic
sequence, measures loop detection with the classic baselines on it, and closes a simulated pose graph
(noisy odometry plus revisit edges) with the pose-graph optimiser, reporting ATE before and after.
The simulated measurements are made from ground truth *for the demo only*; they stand in for the SLAM's
tracking and loop edges and are labelled as such in the output.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="run the main job on the built-in synthetic scene",
        description=__doc__.split("\n\n")[1].replace("\n", " "),
    )
    p.add_argument("--out", default="out/demo", help="output folder (default out/demo); the scene is reused "
                   "when out/demo/scene already holds one made with the same settings")
    p.add_argument("--frames", type=int, default=300, help="frames of the synthetic sequence (default 300)")
    p.add_argument("--seed", type=int, default=0, help="seed of the scene and the simulated noise (default 0)")
    p.add_argument("--vocab", type=int, default=500, help="ORB-BoW vocabulary size (default 500)")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.set_defaults(func=run)


def _log(msg: str) -> None:
    print(f"[slc2 demo] {msg}", file=sys.stderr, flush=True)


@dataclass(frozen=True)
class SimulatedNoise:
    """Noise of the simulated odometry and loop edges (per keyframe step)."""

    trans_m: float = 0.01
    rot_deg: float = 0.5


def _perturb(rng, noise: SimulatedNoise):
    import numpy as np
    from scipy.spatial.transform import Rotation

    d = np.eye(4)
    d[:3, :3] = Rotation.from_rotvec(rng.normal(0.0, np.radians(noise.rot_deg), 3)).as_matrix()
    d[:3, 3] = rng.normal(0.0, noise.trans_m, 3)
    return d


def simulated_pose_graph(gt, keyframe_every: int, seed: int, noise: SimulatedNoise = SimulatedNoise(),
                         revisit_m: float = 1.0, revisit_deg: float = 35.0, min_gap: int = 30):
    """A pose graph over keyframes: odometry edges are ground-truth steps times noise, chained into the initial
    poses (so they drift); loop edges join keyframes that revisit a place (< ``revisit_m``, < ``revisit_deg``,
    > ``min_gap`` frames apart) with equally noisy measurements.

    Args:
        gt: ``[N, 4, 4]`` ground-truth c2w poses of every frame.
    Returns:
        ``(graph, keyframe_indices)``.
    """
    import numpy as np

    from ..geometry import invert_pose, rotation_angle_deg
    from ..ops.posegraph import PoseGraph

    rng = np.random.default_rng(seed)
    kf = np.arange(0, len(gt), keyframe_every)
    poses = gt[kf]
    info = np.diag([1.0 / noise.trans_m**2] * 3 + [1.0 / np.radians(noise.rot_deg) ** 2] * 3)
    edges, meas, kinds = [], [], []
    init = [poses[0]]
    for a in range(len(kf) - 1):
        z = invert_pose(poses[a]) @ poses[a + 1] @ _perturb(rng, noise)
        edges.append((a, a + 1))
        meas.append(z)
        kinds.append("odometry")
        init.append(init[-1] @ z)
    for a in range(len(kf)):
        for b in range(a + 1, len(kf)):
            if kf[b] - kf[a] <= min_gap:
                continue
            rel = invert_pose(poses[a]) @ poses[b]
            if np.linalg.norm(rel[:3, 3]) < revisit_m and rotation_angle_deg(rel[:3, :3]) < revisit_deg:
                edges.append((a, b))
                meas.append(rel @ _perturb(rng, noise))
                kinds.append("loop")
    graph = PoseGraph.from_edges(np.stack(init), np.array(edges), np.stack(meas), info, kinds)
    return graph, kf


def run(args) -> int:
    import numpy as np

    from ..cli import CLIError
    from ..data import open_dataset
    from ..data.synth import SynthConfig, synthesize
    from ..eval import LoopProtocol, Trajectory, evaluate_trajectory, run_loop_benchmark
    from ..ops.posegraph import optimize
    from .checks import check_out_dir

    if args.frames < 60:
        raise CLIError(f"--frames must be at least 60 for a sequence with a revisit (got {args.frames})")
    check_out_dir(args.out, "--out", reuse=True)
    out = Path(args.out)
    scene = out / "scene"
    # The second pass flies the lap back, so queries revisit places from both directions.
    cfg = SynthConfig(seed=args.seed, frames=args.frames, second_pass=True)
    stamp = out / "scene-config.json"
    stamp_text = json.dumps({"seed": args.seed, "frames": args.frames, "second_pass": True}, sort_keys=True)
    t0 = time.perf_counter()
    if scene.exists() and stamp.exists() and stamp.read_text() == stamp_text:
        _log(f"reusing the synthetic scene in {scene}")
    else:
        _log(f"1/3 generating the synthetic scene ({args.frames} frames) into {scene}")
        synthesize(scene, cfg, overwrite=True, quiet=False)
        stamp.write_text(stamp_text)
    report: dict = {"scene": str(scene)}

    _log("2/3 loop detection with the classic baselines (random, hsv, orb-bow)")
    loops = run_loop_benchmark(str(scene), ["random", "hsv", "orb-bow"], LoopProtocol(), vocab_size=args.vocab,
                               seed=args.seed, progress=_log)
    report["loops"] = loops

    _log("3/3 pose-graph closure of simulated odometry + revisit edges")
    ds = open_dataset(scene)
    gt = ds.poses()
    graph, kf = simulated_pose_graph(gt, LoopProtocol().keyframe_every, args.seed)
    res = optimize(graph)
    stamps = kf.astype(np.float64)
    gt_traj = Trajectory(stamps, gt[kf], source="ground truth")
    before = evaluate_trajectory(Trajectory(stamps, graph.c2w(), "odometry"), gt_traj, assoc="index").result
    after = evaluate_trajectory(Trajectory(stamps, res.c2w(), "optimised"), gt_traj, assoc="index").result
    n_loops = int((graph.kinds == 1).sum())
    report["posegraph"] = {
        "simulated": True,
        "backend": res.backend,
        "nodes": len(kf),
        "loop_edges": n_loops,
        "iterations": res.iterations,
        "seconds": res.seconds,
        "ate_rmse_before_m": before.ate_rmse_m,
        "ate_rmse_after_m": after.ate_rmse_m,
    }
    report["seconds"] = time.perf_counter() - t0
    tmp = out / "demo.json.tmp"
    tmp.write_text(json.dumps(report, indent=2))
    tmp.replace(out / "demo.json")
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"scene: {scene} ({len(ds)} frames)")
    print(f"loop detection: {loops['places']} places, {loops['queries']} queries, {loops['positives']} with a true place")
    for name, m in loops["methods"].items():
        print(f"  {name:8s} recall@1 {m['recall_at'][0]:.3f}  best F1 {m['f1']:.3f}  {m['ms_per_query']:.1f} ms/query")
    pg = report["posegraph"]
    print(f"pose graph (simulated odometry, {pg['nodes']} keyframes, {pg['loop_edges']} revisit edges, "
          f"{pg['backend']}): ATE {pg['ate_rmse_before_m'] * 100:.1f} cm -> {pg['ate_rmse_after_m'] * 100:.1f} cm "
          f"in {pg['iterations']} iterations, {pg['seconds']:.2f} s")
    print(f"report: {out / 'demo.json'} ({report['seconds']:.0f} s in all)")
    return 0
