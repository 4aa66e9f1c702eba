"""Trajectory metrics: known answers, the evo cross-check, TUM I/O errors, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from slc2.cli import main as cli_main
from slc2.data.trajectory import Trajectory, associate, read_tum, write_tum
from slc2.eval.trajectory import evaluate_trajectory, plot_trajectory
from slc2.geometry.align import umeyama
from slc2.geometry.se3 import pose_from_tq


def _random_walk(n: int, seed: int) -> Trajectory:
    """A smooth-ish random camera path: positions a random walk, orientations small random increments."""
    rng = np.random.default_rng(seed)
    pos = np.cumsum(rng.normal(0, 0.05, (n, 3)), axis=0)
    rotvec = np.cumsum(rng.normal(0, 0.05, (n, 3)), axis=0)
    ang = np.linalg.norm(rotvec, axis=1, keepdims=True)
    axis = rotvec / np.maximum(ang, 1e-12)
    q = np.concatenate([axis * np.sin(ang / 2), np.cos(ang / 2)], axis=1)
    return Trajectory(np.arange(n) / 30.0 + 100.0, pose_from_tq(pos, q))


def _rigid(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    return pose_from_tq(rng.normal(0, 2, 3), q / np.linalg.norm(q))


def _perturb(traj: Trajectory, sigma: float, seed: int) -> Trajectory:
    rng = np.random.default_rng(seed)
    poses = traj.poses.copy()
    poses[:, :3, 3] += rng.normal(0, sigma, (len(traj), 3))
    small = rng.normal(0, sigma, (len(traj), 3))
    q = np.concatenate([small / 2, np.ones((len(traj), 1))], axis=1)
    poses[:, :3, :3] = poses[:, :3, :3] @ pose_from_tq(np.zeros((len(traj), 3)), q)[:, :3, :3]
    return Trajectory(traj.timestamps, poses)


def test_rigidly_moved_trajectory_has_zero_ate_after_alignment():
    gt = _random_walk(200, 0)
    T = _rigid(1)
    est = Trajectory(gt.timestamps, T @ gt.poses)
    r = evaluate_trajectory(est, gt).result
    assert r.ate_rmse_m < 1e-9 and r.ate_max_m < 1e-9
    assert r.rpe_trans_m < 1e-9 and r.rpe_rot_deg < 1e-5
    assert r.pairs == 200 and r.excluded == 0
    # Without alignment the error of each pose is |T c - c|: check against that directly.
    r0 = evaluate_trajectory(est, gt, align="none").result
    d = np.linalg.norm(est.positions - gt.positions, axis=1)
    assert r0.ate_rmse_m == pytest.approx(np.sqrt(np.mean(d**2)), rel=1e-12)
    assert r0.ate_max_m == pytest.approx(d.max(), rel=1e-12)
    assert r0.ate_rmse_m > 0.1
    # RPE is invariant to a fixed rigid motion of the whole estimate.
    assert r0.rpe_trans_m < 1e-9


def test_pure_translation_offset_known_ate():
    gt = _random_walk(50, 2)
    est = Trajectory(gt.timestamps, gt.poses.copy())
    est.poses[:, :3, 3] += [0.3, 0.0, -0.4]
    r = evaluate_trajectory(est, gt, align="none").result
    assert r.ate_rmse_m == pytest.approx(0.5, abs=1e-12)
    assert r.ate_mean_m == pytest.approx(0.5, abs=1e-12)
    assert r.ate_median_m == pytest.approx(0.5, abs=1e-12)


def test_scale_drift_recovered_by_sim3():
    gt = _random_walk(150, 3)
    est_poses = _rigid(4) @ gt.poses
    est_poses[:, :3, 3] *= 0.37  # a monocular-style global scale error
    est = Trajectory(gt.timestamps, est_poses)
    se3 = evaluate_trajectory(est, gt, align="se3")
    sim3 = evaluate_trajectory(est, gt, align="sim3")
    assert se3.result.ate_rmse_m > 0.05
    assert sim3.result.ate_rmse_m < 1e-9
    assert sim3.scale == pytest.approx(1 / 0.37, rel=1e-9)
    assert sim3.result.rpe_trans_m < 1e-9


def test_umeyama_recovers_similarity():
    rng = np.random.default_rng(5)
    src = rng.normal(size=(40, 3))
    T = _rigid(6)
    dst = 2.5 * src @ T[:3, :3].T + T[:3, 3]
    rot, t, s = umeyama(src, dst, with_scale=True)
    np.testing.assert_allclose(rot, T[:3, :3], atol=1e-10)
    np.testing.assert_allclose(t, T[:3, 3], atol=1e-10)
    assert s == pytest.approx(2.5)
    # A reflection is never returned.
    mirrored = dst * np.array([1, 1, -1])
    rot, _, _ = umeyama(src, mirrored)
    assert np.linalg.det(rot) == pytest.approx(1.0)


def _evo_stats(gt_file, est_file, correct_scale: bool, align: bool, delta: int):
    from evo.core import metrics, sync
    from evo.tools import file_interface

    ref = file_interface.read_tum_trajectory_file(str(gt_file))
    est = file_interface.read_tum_trajectory_file(str(est_file))
    ref, est = sync.associate_trajectories(ref, est, max_diff=0.02)
    if align:
        est.align(ref, correct_scale=correct_scale)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    out = {k: ape.get_statistic(getattr(metrics.StatisticsType, k)) for k in ("rmse", "mean", "median", "max")}
    rpe_t = metrics.RPE(metrics.PoseRelation.translation_part, delta, metrics.Unit.frames, all_pairs=True)
    rpe_t.process_data((ref, est))
    rpe_r = metrics.RPE(metrics.PoseRelation.rotation_angle_deg, delta, metrics.Unit.frames, all_pairs=True)
    rpe_r.process_data((ref, est))
    out["rpe_t"] = rpe_t.get_statistic(metrics.StatisticsType.rmse)
    out["rpe_r"] = rpe_r.get_statistic(metrics.StatisticsType.rmse)
    return out


@pytest.mark.parametrize("align,delta", [("se3", 1), ("sim3", 1), ("none", 1), ("se3", 5)])
def test_matches_evo_on_the_same_files(tmp_path, align, delta):
    gt = _random_walk(300, 7)
    noisy = _perturb(gt, 0.02, 8)
    moved = _rigid(9) @ noisy.poses
    if align == "sim3":
        moved[:, :3, 3] *= 1.7
    # Estimate stamps jittered by a few ms so the timestamp association does real work.
    jitter = np.random.default_rng(10).uniform(-0.004, 0.004, len(gt))
    est = Trajectory(gt.timestamps + jitter, moved)
    gt_file, est_file = tmp_path / "gt.txt", tmp_path / "est.txt"
    write_tum(gt_file, gt)
    write_tum(est_file, est)
    ours = evaluate_trajectory(read_tum(est_file), read_tum(gt_file), align=align, delta=delta).result
    ref = _evo_stats(gt_file, est_file, correct_scale=(align == "sim3"), align=(align != "none"), delta=delta)
    assert ours.pairs == 300
    assert ours.ate_rmse_m == pytest.approx(ref["rmse"], abs=1e-6)
    assert ours.ate_mean_m == pytest.approx(ref["mean"], abs=1e-6)
    assert ours.ate_median_m == pytest.approx(ref["median"], abs=1e-6)
    assert ours.ate_max_m == pytest.approx(ref["max"], abs=1e-6)
    assert ours.rpe_trans_m == pytest.approx(ref["rpe_t"], abs=1e-6)
    assert ours.rpe_rot_deg == pytest.approx(ref["rpe_r"], abs=1e-6)


def test_tum_roundtrip(tmp_path):
    gt = _random_walk(20, 11)
    f = tmp_path / "t.txt"
    write_tum(f, gt)
    back = read_tum(f)
    np.testing.assert_allclose(back.timestamps, gt.timestamps, atol=1e-9)
    np.testing.assert_allclose(back.poses, gt.poses, atol=1e-8)
    assert not list(tmp_path.glob("*.tmp"))


def test_tum_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.txt"):
        read_tum(tmp_path / "missing.txt")
    bad = tmp_path / "bad.txt"
    bad.write_text("# header\n0 0 0 0 0 0 0 1\n1 0 0 0 0 0 1\n")
    with pytest.raises(ValueError, match=r"bad.txt:3: expected 8 numbers"):
        read_tum(bad)
    bad.write_text("0 0 0 0 0 0 0 1\n1 0 0 x 0 0 0 1\n")
    with pytest.raises(ValueError, match=r"bad.txt:2: not a number"):
        read_tum(bad)
    bad.write_text("1 0 0 0 0 0 0 1\n0.5 0 0 0 0 0 0 1\n")
    with pytest.raises(ValueError, match=r"bad.txt:2: timestamps must increase"):
        read_tum(bad)
    bad.write_text("")
    with pytest.raises(ValueError, match="no poses"):
        read_tum(bad)
    binary = tmp_path / "bin.txt"
    binary.write_bytes(bytes(range(256)))
    with pytest.raises(ValueError, match="bin.txt"):
        read_tum(binary)


def test_nan_poses_error_in_estimate_and_are_excluded_in_gt(tmp_path):
    gt = _random_walk(40, 12)
    est = Trajectory(gt.timestamps, _rigid(13) @ gt.poses)
    lines = [f"{t:.6f} " + " ".join(["nan"] * 7) if i in (5, 17) else None for i, t in enumerate(gt.timestamps)]
    write_tum(tmp_path / "gt.txt", gt)
    rows = (tmp_path / "gt.txt").read_text().splitlines()
    for i, ln in enumerate(lines):
        if ln is not None:
            rows[i + 1] = ln
    (tmp_path / "gt.txt").write_text("\n".join(rows) + "\n")
    with pytest.raises(ValueError, match=r"gt.txt:7: invalid pose"):
        read_tum(tmp_path / "gt.txt")
    g = read_tum(tmp_path / "gt.txt", allow_invalid=True)
    assert (~g.valid).sum() == 2
    r = evaluate_trajectory(est, g).result
    assert r.excluded == 2 and r.pairs == 38
    assert r.ate_rmse_m < 1e-9 and r.rpe_trans_m < 1e-9
    est.poses[3, 0, 3] = np.nan
    with pytest.raises(ValueError, match="estimated pose 3 is not finite"):
        evaluate_trajectory(est, g)


def test_association():
    gt = Trajectory(np.arange(10) * 0.1, np.tile(np.eye(4), (10, 1, 1)))
    est = Trajectory(np.array([0.005, 0.31, 0.5, 0.55, 2.0]), np.tile(np.eye(4), (5, 1, 1)))
    ei, gi = associate(est, gt, "timestamp", max_diff=0.02)
    assert ei.tolist() == [0, 1, 2] and gi.tolist() == [0, 3, 5]
    with pytest.raises(ValueError, match="equal lengths"):
        associate(est, gt, "index")
    with pytest.raises(ValueError, match="no timestamps"):
        associate(Trajectory([50.0], np.eye(4)[None]), gt, "timestamp")
    with pytest.raises(ValueError, match="unknown association"):
        associate(est, gt, "nearest")
    # Unsorted stamps (a Trajectory built in memory) would pair the wrong poses: one clear error instead.
    shuffled = Trajectory(gt.timestamps[[0, 2, 1, 3, 4, 5, 6, 7, 8, 9]], gt.poses, source="shuffled-gt")
    with pytest.raises(ValueError, match=r"shuffled-gt: timestamps must not decrease \(pose 2"):
        associate(est, shuffled, "timestamp")
    with pytest.raises(ValueError, match="shuffled-gt"):
        evaluate_trajectory(Trajectory(gt.timestamps, gt.poses), shuffled)


def test_plot_writes_png(tmp_path):
    gt = _random_walk(60, 14)
    est = _perturb(gt, 0.01, 15)
    ev = evaluate_trajectory(est, gt)
    png = tmp_path / "traj.png"
    plot_trajectory(ev, png, title="test")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert png.stat().st_size > 10_000


def test_cli_traj_json_and_errors(tmp_path, capsys):
    gt = _random_walk(80, 16)
    est = Trajectory(gt.timestamps, _rigid(17) @ _perturb(gt, 0.01, 18).poses)
    write_tum(tmp_path / "gt.txt", gt)
    write_tum(tmp_path / "est.txt", est)
    png = tmp_path / "p.png"
    rc = cli_main(["eval", "traj", str(tmp_path / "est.txt"), str(tmp_path / "gt.txt"), "--json", "--plot", str(png)])
    assert rc == 0
    cap = capsys.readouterr()
    out = json.loads(cap.out)
    assert set(out) == {
        "ate_rmse_m", "ate_mean_m", "ate_median_m", "ate_max_m", "rpe_trans_m", "rpe_rot_deg", "pairs", "excluded",
        "unmatched", "alignment", "scale",
    }
    assert out["alignment"] == "se3" and out["scale"] == 1.0 and out["unmatched"] == 0
    assert f"plot written to {png}" in cap.err
    direct = evaluate_trajectory(read_tum(tmp_path / "est.txt"), read_tum(tmp_path / "gt.txt")).result
    assert out["ate_rmse_m"] == pytest.approx(direct.ate_rmse_m)
    assert out["pairs"] == 80 and png.exists()
    # Short estimate with index association: one clear error line, exit 2.
    write_tum(tmp_path / "short.txt", Trajectory(gt.timestamps[:50], gt.poses[:50]))
    rc = cli_main(["eval", "traj", str(tmp_path / "short.txt"), str(tmp_path / "gt.txt"), "--assoc", "index"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "equal lengths" in err and err.count("\n") == 1
    rc = cli_main(["eval", "traj", str(tmp_path / "nope.txt"), str(tmp_path / "gt.txt")])
    assert rc == 2 and "nope.txt" in capsys.readouterr().err


def test_cli_sim3_and_no_align(tmp_path, capsys):
    gt = _random_walk(60, 21)
    moved = _rigid(22) @ gt.poses
    moved[:, :3, 3] *= 0.5
    write_tum(tmp_path / "gt.txt", gt)
    write_tum(tmp_path / "est.txt", Trajectory(gt.timestamps, moved))
    args = ["eval", "traj", str(tmp_path / "est.txt"), str(tmp_path / "gt.txt"), "--json"]
    res = {}
    for flag in ("", "--sim3", "--no-align"):
        assert cli_main(args + ([flag] if flag else [])) == 0
        res[flag] = json.loads(capsys.readouterr().out)
    assert res["--sim3"]["ate_rmse_m"] < 1e-6 < res[""]["ate_rmse_m"] < res["--no-align"]["ate_rmse_m"]
    d = np.linalg.norm(moved[:, :3, 3] - gt.positions, axis=1)
    assert res["--no-align"]["ate_rmse_m"] == pytest.approx(np.sqrt(np.mean(d**2)), rel=1e-6)
    with pytest.raises(SystemExit) as exc:  # mutually exclusive (argparse)
        cli_main(args + ["--sim3", "--no-align"])
    assert exc.value.code == 2 and "not allowed with" in capsys.readouterr().err


def test_delta_longer_than_the_trajectory_is_an_error(tmp_path, capsys):
    gt = _random_walk(10, 19)
    write_tum(tmp_path / "gt.txt", gt)
    write_tum(tmp_path / "est.txt", gt)
    args = ["eval", "traj", str(tmp_path / "est.txt"), str(tmp_path / "gt.txt"), "--delta", "20", "--json"]
    assert cli_main(args) == 2
    cap = capsys.readouterr()
    assert cap.out == "" and "--delta 20 must be smaller than the 10 associated poses" in cap.err


def test_rpe_without_valid_pairs_is_null_in_json(tmp_path, capsys):
    # every other ground-truth pose invalid: no delta-1 pair has two valid ends, so RPE is undefined
    gt = _random_walk(10, 19)
    (tmp_path / "gt.txt").write_text("".join(
        f"{t} " + ("nan 0 0 0 0 0 1" if k % 2 else " ".join(f"{v:.9f}" for v in np.r_[p[:3, 3], 0, 0, 0, 1]))
        + "\n" for k, (t, p) in enumerate(zip(gt.timestamps, gt.poses))))
    flat = gt.poses.copy()
    flat[:, :3, :3] = np.eye(3)
    write_tum(tmp_path / "est.txt", Trajectory(gt.timestamps, flat))
    assert cli_main(["eval", "traj", str(tmp_path / "est.txt"), str(tmp_path / "gt.txt"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["rpe_trans_m"] is None and out["ate_rmse_m"] < 1e-6 and out["excluded"] == 5


def test_sparse_timestamp_association_warns_then_fails(tmp_path, capsys):
    gt = _random_walk(100, 23)
    write_tum(tmp_path / "gt.txt", gt)
    args = ["eval", "traj", str(tmp_path / "est.txt"), str(tmp_path / "gt.txt"), "--json"]
    # 80 of 100 estimate stamps have a partner: a warning on stderr, counts in the JSON
    stamps = gt.timestamps.copy()
    stamps[80:] += 1000.0
    write_tum(tmp_path / "est.txt", Trajectory(stamps, gt.poses))
    assert cli_main(args) == 0
    cap = capsys.readouterr()
    out = json.loads(cap.out)
    assert out["pairs"] == 80 and out["unmatched"] == 20
    assert "warning: only 80 of 100 estimate poses (80.0 %) matched" in cap.err
    # 40 of 100: refused, naming the options that fix it
    stamps[40:] += 1000.0
    write_tum(tmp_path / "est.txt", Trajectory(stamps, gt.poses))
    assert cli_main(args) == 2
    cap = capsys.readouterr()
    assert cap.out == "" and "--assoc index" in cap.err and "--max-diff" in cap.err and cap.err.count("\n") == 1


def test_non_orthonormal_ground_truth_is_projected():
    # Rotations scaled by 0.9995 (as 7-Scenes' KinectFusion poses are off) must not read as rotation error.
    gt = _random_walk(30, 20)
    bent = gt.poses.copy()
    bent[:, :3, :3] *= 0.9995
    r = evaluate_trajectory(gt, Trajectory(gt.timestamps, bent)).result
    assert r.rpe_rot_deg < 1e-4 and r.ate_rmse_m < 1e-9
