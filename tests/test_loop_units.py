"""Loop closure's pure parts: stratified allocation, VLAD against numpy, overlap on analytic cameras, ICP on
a known transform, the pose graph and pose propagation through anchors, the keyframe hierarchy."""

import numpy as np
import pytest
import torch

from slc2.geometry.overlap import frame_overlap, make_view
from slc2.loop.closer import IcpResult, close_loop, icp_edge, propagate
from slc2.loop.config import LoopConfig
from slc2.loop.detector import retrieve, semantic_agreement
from slc2.loop.sampling import allocate, geometric_labels, stratified_sample
from slc2.loop.vlad import codebook, vlad, vlad_batch
from slc2.slam.keyframes import KeyframeHierarchy


# ---------------------------------------------------------------------------------------------- sampling
def test_allocation_is_proportional_with_a_minimum():
    counts = np.array([9000, 900, 90, 10])
    n = allocate(counts, 1000, 16)
    assert n.sum() == 1000
    assert n[3] == 10  # a region smaller than the minimum gives all it has
    assert n[2] >= 16 and n[1] >= 16
    # The rest in proportion to area: the big region gets about 90 % of what the minimums leave.
    assert abs(n[0] / (n[0] + n[1]) - 9000 / 9900) < 0.02
    assert (n <= counts).all()


def test_allocation_edge_cases():
    assert allocate(np.array([5, 3]), 100, 16).tolist() == [5, 3]  # fewer pixels than samples: all of them
    n = allocate(np.array([100] * 50), 64, 16)  # 50 regions cannot all get 16: the floor shrinks to 1
    assert n.sum() == 64 and n.min() >= 1
    assert allocate(np.zeros(3, np.int64), 10, 2).tolist() == [0, 0, 0]
    n = allocate(np.array([1000, 1000, 1000]), 100, 0)
    assert n.sum() == 100 and n.max() - n.min() <= 1


def test_stratified_sample_counts_validity_and_determinism():
    rng = np.random.default_rng(0)
    labels = np.zeros((60, 80), np.int64)
    labels[:, 60:] = 1
    labels[:5, :5] = 2  # a 25-pixel object
    valid = rng.random((60, 80)) > 0.1
    px = stratified_sample(labels, valid, 200, 16, seed=3)
    assert px.shape == (200, 2) and len({tuple(p) for p in px}) == 200  # without replacement
    u, v = px[:, 0], px[:, 1]
    assert valid[v, u].all()
    lab = labels[v, u]
    assert (lab == 2).sum() == min(16, int((valid & (labels == 2)).sum()))
    assert np.array_equal(px, stratified_sample(labels, valid, 200, 16, seed=3))
    assert not np.array_equal(px, stratified_sample(labels, valid, 200, 16, seed=4))
    # uniform inside a region: the two halves of region 0 get about equal shares
    left = ((lab == 0) & (u < 30)).sum()
    right = ((lab == 0) & (u >= 30)).sum()
    assert abs(left - right) < 0.35 * (left + right)


def test_geometric_labels_separate_floor_and_walls():
    # A camera looking horizontally along +z (OpenCV), world = camera: floor plane y = 1 (below), a wall z = 3.
    K = np.array([[40.0, 0, 39.5], [0, 40.0, 29.5], [0, 0, 1]])
    h, w = 60, 80
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    ry = (v - 29.5) / 40.0
    with np.errstate(divide="ignore"):
        z_floor = np.where(ry > 0, 1.0 / ry, np.inf)
    depth = np.minimum(z_floor, 3.0).astype(np.float32)
    rgb = np.full((h, w, 3), 0.9)
    lab = geometric_labels(depth, rgb, K, np.eye(4), up=np.array([0.0, -1.0, 0.0]))
    assert (lab >= 0).all()
    floor = lab[55, 40]
    wall = lab[22, 40]  # the wall at heights 0-1 m (rows 17-29); above 1 m it is another height band
    assert floor != wall and lab[5, 40] != wall
    assert (lab[50:58, 10:70] == floor).mean() > 0.9 and (lab[18:29, 10:70] == wall).mean() > 0.9


# ---------------------------------------------------------------------------------------------- VLAD
def _numpy_vlad(x, c):
    k, d = c.shape
    a = np.argmin(((x[:, None] - c[None]) ** 2).sum(-1), 1)
    v = np.zeros((k, d))
    for i in range(len(x)):
        v[a[i]] += x[i] - c[a[i]]
    n = np.linalg.norm(v, axis=1, keepdims=True)
    v = np.where(n > 0, v / np.maximum(n, 1e-12), 0)
    v = np.sign(v) * np.sqrt(np.abs(v))
    v = v.reshape(-1)
    return v / np.linalg.norm(v)


def test_vlad_matches_numpy():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(500, 8)).astype(np.float32)
    c = rng.normal(size=(6, 8)).astype(np.float32)
    got = vlad(torch.from_numpy(x), torch.from_numpy(c)).numpy()
    assert np.allclose(got, _numpy_vlad(x.astype(np.float64), c.astype(np.float64)), atol=1e-5)
    assert abs(np.linalg.norm(got) - 1) < 1e-5
    # batched: two frames at once equal their separate vectors
    g = torch.from_numpy((np.arange(500) >= 200).astype(np.int64))
    both = vlad_batch(torch.from_numpy(x), g, torch.from_numpy(c), 2).numpy()
    assert np.allclose(both[0], _numpy_vlad(x[:200].astype(np.float64), c), atol=1e-5)
    assert np.allclose(both[1], _numpy_vlad(x[200:].astype(np.float64), c), atol=1e-5)


def test_codebook_converges_on_separated_clusters_and_warm_starts():
    rng = np.random.default_rng(2)
    centres = rng.normal(scale=10, size=(4, 3))
    x = np.concatenate([c + rng.normal(scale=0.1, size=(100, 3)) for c in centres]).astype(np.float32)
    c, it = codebook(torch.from_numpy(x), 4, iters=50, seed=0)
    assert it < 50  # converged before the cap
    d = np.linalg.norm(c.numpy()[:, None] - centres[None], axis=-1).min(0)
    assert (d < 0.1).sum() >= 3  # Lloyd from a random draw may merge two; most centres are found
    c2, it2 = codebook(torch.from_numpy(x), 4, iters=50, init=c)
    assert it2 == 1 and torch.allclose(c, c2)  # warm start at a fixed point: one pass, nothing moves
    c3, it3 = codebook(torch.from_numpy(x), 4, iters=1, seed=5)
    assert it3 == 1  # the cap holds


def test_retrieval_excludes_recent_frames():
    cfg = LoopConfig(top_k=2, exclude_recent=30)
    q = torch.tensor([1.0, 0.0])
    places = torch.tensor([[1.0, 0.0], [0.9, 0.1], [0.0, 1.0]])
    assert [i for i, _ in retrieve(q, places, [100, 10, 20], 110, cfg)] == [1, 2]
    assert retrieve(q, places, [100, 90, 95], 110, cfg) == []
    # Places the camera has not left (``allowed`` False: too little path since) are never retrieved.
    allowed = torch.tensor([True, False, True])
    assert [i for i, _ in retrieve(q, places, [0, 10, 20], 110, cfg, allowed=allowed)] == [0, 2]


def test_travelled_is_the_estimated_path_length():
    from slc2.slam.loops import travelled

    poses = torch.eye(4).repeat(4, 1, 1)
    poses[:, 0, 3] = torch.tensor([0.0, 1.0, 1.0, 0.0])  # out 1 m, stay, back: 2 m of path, 0 m apart
    poses[:, 1, 3] = torch.tensor([0.0, 0.0, 0.5, 0.5])
    np.testing.assert_allclose(travelled(poses), [0.0, 1.0, 1.5, 2.5])


def test_semantic_agreement_is_per_point():
    q = torch.tensor([[0.0, 0, 0], [1.0, 0, 0], [5.0, 0, 0]])
    p = torch.tensor([[0.01, 0, 0], [1.02, 0, 0]])
    share, n = semantic_agreement(q, torch.tensor([1, 2, 3]), p, torch.tensor([1, 7]), 0.05)
    assert n == 2 and share == 0.5  # the far point has no neighbour; one of two agrees


# ---------------------------------------------------------------------------------------------- overlap
def _box_depth(K, c2w, h=60, w=80):
    """Depth of a camera inside the box [-2, 2]^3 (rendered analytically: nearest wall along each ray)."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    dw = d @ c2w[:3, :3].T
    o = c2w[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(dw > 0, (2 - o) / dw, (-2 - o) / dw)
    return np.nanmin(np.where(t > 0, t, np.inf), -1).astype(np.float32)


def _rot_y(deg):
    a = np.radians(deg)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    return T


def test_overlap_on_analytic_cameras():
    K = np.array([[40.0, 0, 39.5], [0, 40.0, 29.5], [0, 0, 1]])
    a = np.eye(4)
    va = make_view(_box_depth(K, a), K, a)
    assert frame_overlap(va, va) == pytest.approx(1.0)
    b = _rot_y(180)  # looking the other way: nothing in common
    assert frame_overlap(va, make_view(_box_depth(K, b), K, b)) == 0.0
    c = _rot_y(30)
    ov = frame_overlap(va, make_view(_box_depth(K, c), K, c))
    assert 0.3 < ov < 0.9
    # a wrong pose for the same image: the overlap drops (depths disagree)
    wrong = make_view(_box_depth(K, c), K, _rot_y(45))
    assert frame_overlap(va, wrong) < ov


def test_hierarchy_marks_covisible_and_place_frames():
    K = np.array([[40.0, 0, 39.5], [0, 40.0, 29.5], [0, 0, 1]])
    poses = [_rot_y(a) for a in (0, 5, 60, 120, 10)]  # a 90-degree field of view
    views = [make_view(_box_depth(K, p), K, p) for p in poses]
    h = KeyframeHierarchy(0.45, 0.3, 0.05, 1)
    flags = []
    for k, v in enumerate(views):
        cov, place, _ = h.classify(k, v, lambda j: views[j])
        h.add(k, cov, place)
        flags.append((cov, place))
    assert flags[0] == (True, True)
    assert flags[1] == (False, False)  # 5 degrees from frame 0: neither
    assert flags[2] == (True, False)  # 60 degrees: a new view, still overlapping place 0 by a third
    assert flags[3] == (True, True)  # 120 degrees: nothing in common with place 0
    # back near frame 0 (a revisit): new relative to the last covisible frame, but no new place
    assert flags[4] == (True, False)
    assert h.anchors == [0, 0, 2, 3, 4] and h.covisible == [0, 2, 3, 4] and h.places == [0, 3]
    assert set(h.places) <= set(h.covisible)


# ---------------------------------------------------------------------------------------------- closing
def _se3(rx, ry, rz, t):
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [rx, ry, rz], degrees=True).as_matrix()
    T[:3, 3] = t
    return T


def test_icp_recovers_a_known_transform():
    K = np.array([[40.0, 0, 39.5], [0, 40.0, 29.5], [0, 0, 1]])
    cam = _se3(10, 20, 0, [0.3, -0.2, 0.1])
    tgt = make_view(_box_depth(K, cam, 120, 160), K, np.eye(4)).points  # place frame's camera points
    true = _se3(2, -3, 1.5, [0.05, -0.04, 0.03])  # query camera in the place camera frame
    src = make_view(_box_depth(K, cam @ true, 120, 160), K, np.eye(4)).points
    cfg = LoopConfig()
    r = icp_edge(src, tgt, np.eye(4), cfg)
    assert r.rejected is None, r.rejected
    assert np.abs(r.transform[:3, 3] - true[:3, 3]).max() < 0.01
    from slc2.geometry.se3 import rotation_angle_deg

    assert rotation_angle_deg(r.transform[:3, :3].T @ true[:3, :3]) < 0.5
    assert r.fitness > 0.8 and r.correspondences > 100
    assert np.allclose(r.information, r.information.T) and np.linalg.eigvalsh(r.information).min() > 0
    # the same alignment, but a pair farther apart than a revisit (max_loop_m): rejected
    far = icp_edge(src, tgt, np.eye(4), LoopConfig(max_loop_m=0.05))
    assert far.rejected and "not a revisit" in far.rejected
    # a far-off cloud: no correspondences, rejected
    bad = icp_edge(src + 10.0, tgt, np.eye(4), cfg)
    assert bad.rejected is not None


def test_fused_surface_of_the_box_is_on_it_and_averages_noise():
    from slc2.geometry.camera import project_points
    from slc2.loop.fusion import fuse_window, fused_surface

    # The window: within 2 keyframes of the place (position 3), at least 30 frames before the query (frame 40).
    assert fuse_window([0, 5, 10, 15, 20, 25, 30], 3, 40, 2, 30) == [1, 2, 3]
    assert fuse_window([0, 5, 10, 15, 20, 25, 30], 3, 100, 2, 30) == [1, 2, 3, 4, 5]
    assert fuse_window([0, 5, 10], 0, 10, 6, 30) == [0]  # the place itself always

    K = np.array([[40.0, 0, 39.5], [0, 40.0, 29.5], [0, 0, 1]])
    poses = np.stack([_se3(5 * k, 10 * k - 20, 0, [0.1 * k - 0.2, 0.05 * k, 0.0]) for k in range(5)])
    view = _se3(3, -7, 2, [0.05, 0.08, 0.02])  # seen by none of the fused cameras

    def off_box(cam_points, c2w):
        """Distance (m) of points in a camera frame from the box's walls (|x|, |y| or |z| = 2)."""
        world = cam_points @ c2w[:3, :3].T + c2w[:3, 3]
        return np.abs(2.0 - np.abs(world)).min(1)

    def fuse(depths):
        pts = fused_surface(depths, poses, K, view, voxel=0.01, depth_max=5.0)
        assert len(pts) > 5000
        uv, z = project_points(pts, K)
        assert (z > 0).all() and (uv > -0.5).all() and (uv[:, 0] < 79.5).all() and (uv[:, 1] < 59.5).all()
        return pts, off_box(pts, view)

    # Exact depth: the surface is where the walls are (a half-pixel convention error put it ~1 cm off).
    _, err = fuse([_box_depth(K, p) for p in poses])
    assert np.median(err) < 0.003 and np.percentile(err, 95) < 0.01
    # 1 cm noise (Kinect's at 2 m) in each of five frames: the fused surface is closer to the walls than a
    # raw frame's points.
    rng = np.random.default_rng(0)
    noisy = [_box_depth(K, p) + rng.normal(0, 0.01, (60, 80)).astype(np.float32) for p in poses]
    pts, err = fuse(noisy)
    raw = off_box(make_view(noisy[0], K, np.eye(4)).points, poses[0])
    assert np.median(err) < 0.7 * np.median(raw), (np.median(err), np.median(raw))
    assert np.array_equal(pts, fuse(noisy)[0])  # deterministic
    with pytest.raises(ValueError, match="poses of shape"):
        fused_surface(noisy, poses[:2], K, view)
    # One image is not a fused surface: nothing (the loop edge then rejects "too few points").
    assert fused_surface(noisy[:1], poses[:1], K, view, voxel=0.01, depth_max=5.0).shape == (0, 3)


def test_pose_graph_closes_the_loop_and_spreads_the_drift():
    # A square walk of 8 nodes; the estimate drifted 0.2 m in x by the end; the loop edge says the last
    # node sits exactly where the truth has it relative to the first.
    true = [_se3(0, 0, 0, [np.cos(a), np.sin(a), 0]) for a in np.linspace(0, 1.5 * np.pi, 8)]
    est = [t.copy() for t in true]
    for i, e in enumerate(est):
        e[0, 3] += 0.2 * i / 7
    loop = IcpResult(np.linalg.inv(true[0]) @ true[-1], 1.0, 0.005, 1000, np.eye(6) * 1000, None)
    s = close_loop(np.stack(est), loop, LoopConfig())
    assert s.cost_after < 0.1 * s.cost_before  # odometry and loop disagree by the drift: not zero
    assert np.allclose(s.poses[0], est[0])  # the place frame is fixed
    err_before = max(np.linalg.norm(e[:3, 3] - t[:3, 3]) for e, t in zip(est, true))
    err_after = max(np.linalg.norm(e[:3, 3] - t[:3, 3]) for e, t in zip(s.poses, true))
    assert err_after < 0.1 * err_before


def test_propagation_through_anchors():
    poses = np.stack([_se3(0, 0, 10 * k, [k, 0, 0]) for k in range(6)])
    anchors = np.array([0, 0, 2, 2, 2, 5])  # covisible frames 0, 2, 5
    new2 = _se3(0, 5, 20, [2.1, 0.3, 0])
    new5 = _se3(0, 0, 50, [5.0, -0.2, 0])
    out = propagate(poses, anchors, {2: new2, 5: new5})
    assert np.allclose(out[:2], poses[:2])  # anchored to an unmoved frame
    assert np.allclose(out[2], new2) and np.allclose(out[5], new5)
    for k in (3, 4):  # rigidly with their anchor: the relative pose is kept
        assert np.allclose(np.linalg.inv(out[2]) @ out[k], np.linalg.inv(poses[2]) @ poses[k])


def test_correction_chi2_weighs_the_correction_by_the_edge_information():
    from slc2.loop.closer import IcpResult, correction_chi2

    cfg = LoopConfig(loop_sigma=0.01)
    corr = np.eye(4)
    corr[0, 3] = 0.05  # 5 cm along x
    info = np.diag([100.0, 100.0, 100.0, 1.0, 1.0, 1.0])  # 100 correspondences of unit information
    icp = IcpResult(np.eye(4), 1.0, 0.01, 100, info, None, 0.05, 0.0, corr)
    assert correction_chi2(icp, cfg) == pytest.approx((0.05 / 0.01) ** 2, rel=1e-4)
    # A direction the clouds do not constrain (a corridor along x): the same correction weighs nothing.
    weak = IcpResult(np.eye(4), 1.0, 0.01, 100, np.diag([0.0, 100, 100, 1, 1, 1]), None, 0.05, 0.0, corr)
    assert correction_chi2(weak, cfg) < 1e-3
    rot = np.eye(4)
    rot[:3, :3] = np.array([[np.cos(0.1), -np.sin(0.1), 0], [np.sin(0.1), np.cos(0.1), 0], [0, 0, 1]])
    spin = IcpResult(np.eye(4), 1.0, 0.01, 100, info, None, 0.0, 5.7, rot)
    assert correction_chi2(spin, cfg) == pytest.approx((2 * np.sin(0.05)) ** 2 / 0.01 ** 2 / 100, rel=1e-3)


def test_correction_chi2_is_the_loop_edges_residual_in_the_pose_graph():
    from slc2.geometry.se3 import pose_from_tq
    from slc2.loop.closer import IcpResult, correction_chi2, loop_information
    from slc2.ops.posegraph import PoseGraph

    cfg = LoopConfig(loop_sigma=0.01)
    rng = np.random.default_rng(3)
    a = rng.normal(size=(6, 6))
    info = a @ a.T * 50 + np.eye(6)  # anisotropic: the translation's frame matters
    init = pose_from_tq([0.4, -0.2, 0.9], [0.1, 0.2, 0.05, 0.97])
    corr = pose_from_tq([0.03, 0.05, -0.02], [0.02, -0.03, 0.04, 0.998])
    icp = IcpResult(init @ corr, 1.0, 0.01, 100, info, None, 0.0, 0.0, corr)
    nodes = np.stack([np.eye(4), init])  # place (fixed), query at the current estimate
    g = PoseGraph.from_edges(nodes, [(0, 1)], (init @ corr)[None], loop_information(icp, cfg)[None], ["loop"],
                             fixed=(0,))
    assert correction_chi2(icp, cfg) == pytest.approx(float((g.residuals() ** 2).sum()), rel=1e-6)


def test_trajectory_pose_graph_moves_the_world_not_the_map():
    from slc2.loop.closer import LoopEdge, close_trajectory

    # 12 keyframes on a 1.5-turn walk; the map frame drifted 0.3 m in x and 3 degrees in yaw by the end; two
    # loops (0 -> 11, 2 -> 9) say where the truth has them. The world estimate starts at the map poses.
    true = np.stack([_se3(0, 0, np.degrees(a), [np.cos(a), np.sin(a), 0]) for a in np.linspace(0, 3 * np.pi, 12)])
    drift = [_se3(0, 0, 3.0 * i / 11, [0.3 * i / 11, 0, 0]) for i in range(12)]
    mp = np.stack([d @ t for d, t in zip(drift, true)])
    edges = [LoopEdge(p, q, np.linalg.inv(true[p]) @ true[q], np.eye(6) * 1e4) for p, q in [(0, 11), (2, 9)]]
    s = close_trajectory(mp, mp, edges, LoopConfig())
    assert np.allclose(s.poses[0], mp[0], atol=1e-9)  # keyframe 0 defines the world
    err = lambda P: max(np.linalg.norm(P[i][:3, 3] - true[i][:3, 3]) for i in range(12))
    assert err(s.poses) < 0.25 * err(mp)
    for p, q in [(0, 11), (2, 9)]:  # the loops hold (they are far stiffer than the odometry)
        rel = np.linalg.inv(s.poses[p]) @ s.poses[q]
        assert np.linalg.norm(rel[:3, 3] - (np.linalg.inv(true[p]) @ true[q])[:3, 3]) < 0.01
    # Loops that agree with the map frame (a sequence without drift): the poses do not move.
    calm = [LoopEdge(p, q, np.linalg.inv(true[p]) @ true[q], np.eye(6) * 1e4) for p, q in [(0, 11), (2, 9)]]
    s2 = close_trajectory(true, true, calm, LoopConfig())
    assert max(np.linalg.norm(a[:3, 3] - b[:3, 3]) for a, b in zip(s2.poses, true)) < 1e-3
    with pytest.raises(ValueError, match="loop edge"):
        close_trajectory(mp, mp, [], LoopConfig())


def test_plane_information_is_the_point_to_plane_gauss_newton_hessian():
    from slc2.geometry.lie import se3_exp_matrix
    from slc2.loop.closer import plane_information

    rng = np.random.default_rng(0)
    tgt = rng.uniform(-1, 1, size=(400, 3)) + [0, 0, 3]
    normals = rng.normal(size=(400, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    T = _se3(3, -2, 5, [0.1, -0.05, 0.2])
    src = (tgt - T[:3, 3]) @ T[:3, :3]  # T @ src lands on tgt exactly: every point corresponds
    H, m = plane_information(src, tgt, normals, T, 0.01)
    assert m == 400
    # J by finite differences of r_i(d) = n_i . (T Exp(d) p_i - q_i), d = [v, w] (translation first).
    J = np.zeros((400, 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = 1e-6
        Tp = T @ se3_exp_matrix(torch.tensor(d[None])).numpy()[0]
        J[:, k] = (np.einsum("ij,ij->i", normals, src @ Tp[:3, :3].T + Tp[:3, 3] - tgt)) / 1e-6
    np.testing.assert_allclose(H, J.T @ J, rtol=1e-4, atol=1e-6)


def test_icp_on_a_single_plane_is_rejected_as_unconstrained():
    K = np.array([[40.0, 0, 39.5], [0, 40.0, 29.5], [0, 0, 1]])
    depth = np.full((60, 80), 2.0)  # a wall facing the camera: nothing holds the alignment along the wall
    pts = make_view(depth, K, np.eye(4)).points
    r = icp_edge(pts, pts, np.eye(4), LoopConfig(min_constraint=0.05, min_correction_m=0.0, min_correction_deg=0.0))
    assert r.constraint < 1e-6 and r.rejected and "slide" in r.rejected
    # the box of the known-transform test constrains every direction
    cam = _se3(10, 20, 0, [0.3, -0.2, 0.1])
    box = make_view(_box_depth(K, cam, 120, 160), K, np.eye(4)).points
    ok = icp_edge(box, box, np.eye(4), LoopConfig(min_constraint=0.05, min_correction_m=0.0, min_correction_deg=0.0))
    assert ok.rejected is None and ok.constraint > 0.05


def test_consistency_gate_closes_only_corrections_larger_than_the_edge_uncertainty():
    from slc2.loop.closer import correction_chi2

    K = np.array([[40.0, 0, 39.5], [0, 40.0, 29.5], [0, 0, 1]])
    cam = _se3(10, 20, 0, [0.3, -0.2, 0.1])
    tgt = make_view(_box_depth(K, cam, 120, 160), K, np.eye(4)).points
    true = _se3(2, -3, 1.5, [0.05, -0.04, 0.03])
    src = make_view(_box_depth(K, cam @ true, 120, 160), K, np.eye(4)).points
    off = true.copy()
    off[:3, 3] += [0.004, -0.003, 0.002]  # the estimate is 5 mm off the truth: drift-free, nothing to close
    base = dict(min_correction_m=0.0, min_correction_deg=0.0, loop_sigma=0.01)
    small = icp_edge(src, tgt, off, LoopConfig(**base))
    chi2 = correction_chi2(small, LoopConfig(**base))
    assert small.rejected is None and 0 < chi2 < 16.8
    gated = icp_edge(src, tgt, off, LoopConfig(**base, min_correction_chi2=16.8))
    assert gated.rejected and "chi2" in gated.rejected
    far = true.copy()
    far[:3, 3] += [0.08, 0.0, -0.05]  # 9 cm of drift: significant against the same edge
    big = icp_edge(src, tgt, far, LoopConfig(**base, min_correction_chi2=16.8))
    assert big.rejected is None and correction_chi2(big, LoopConfig(**base)) > 16.8
