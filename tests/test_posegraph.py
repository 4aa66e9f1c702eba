"""Pose-graph optimisation: residual/cost definition, backend agreement, gauge, validation, real graphs, CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from slc2 import _backend
from slc2.geometry import lie
from slc2.geometry.se3 import invert_pose, pose_from_tq, quat_to_rotmat, rotmat_to_quat
from slc2.ops.posegraph import PoseGraph, SolverOptions, optimize, pypose_memory_mb
from slc2.ops.posegraph_torch import edge_residuals, retract

HAS_CERES = "ceres" in _backend.available("posegraph")
HAS_PYPOSE = "pypose" in _backend.available("posegraph")
needs_ceres = pytest.mark.skipif(not HAS_CERES, reason="native module built without Ceres (posegraph part)")
needs_pypose = pytest.mark.skipif(not HAS_PYPOSE, reason="pypose not installed")
TIGHT = SolverOptions(function_tolerance=1e-12, gradient_tolerance=1e-12, parameter_tolerance=1e-12)


# ---- synthetic graphs ------------------------------------------------------------------------------
def _rand_rot(rng, n, scale=np.pi):
    phi = rng.normal(size=(n, 3))
    phi *= (scale * rng.uniform(size=(n, 1))) / np.linalg.norm(phi, axis=1, keepdims=True)
    return lie.so3_exp(torch.as_tensor(phi)).numpy()


def _rand_spd(rng, m, diag=False):
    a = rng.normal(size=(m, 6, 6)) * (0.0 if diag else 0.5)
    w = np.exp(rng.uniform(np.log(20.0), np.log(500.0), size=(m, 6)))
    return np.einsum("mij,mkj->mik", a, a) + np.einsum("mi,ij->mij", w, np.eye(6))


def _noise_pose(rng, m, sigma_t, sigma_r):
    xi = np.concatenate([rng.normal(size=(m, 3)) * sigma_t, rng.normal(size=(m, 3)) * sigma_r], 1)
    p = lie.se3_exp(torch.as_tensor(xi)).numpy()
    return pose_from_tq(p[:, :3], p[:, 3:])


def _graph_from_gt(rng, gt, pairs, kinds, sigma=(0.01, 0.005), diag=False):
    """Edges measured from ground-truth c2w ``gt [N,4,4]`` with noise; the initial guess is ground truth
    perturbed far beyond the measurement noise (0.3 m, 0.15 rad), node 0 exact."""
    pairs = np.asarray(pairs)
    rel = np.einsum("mij,mjk->mik", invert_pose(gt[pairs[:, 0]]), gt[pairs[:, 1]])
    meas = np.einsum("mij,mjk->mik", rel, _noise_pose(rng, len(pairs), *sigma))
    init = np.einsum("nij,njk->nik", gt, _noise_pose(rng, len(gt), 0.3, 0.15))
    init[0] = gt[0]
    return PoseGraph.from_edges(init, pairs, meas, _rand_spd(rng, len(pairs), diag), kinds)


def noisy_loop(seed=0, n=12, diag=False):
    rng = np.random.default_rng(seed)
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    gt = np.zeros((n, 4, 4))
    for k, a in enumerate(ang):
        gt[k] = pose_from_tq([3 * np.cos(a), 3 * np.sin(a), 0.2 * np.sin(3 * a)], rotmat_to_quat(
            quat_to_rotmat([0, 0, np.sin(a / 2), np.cos(a / 2)]) @ _rand_rot(rng, 1, 0.2)[0]))
    pairs = [(k, k + 1) for k in range(n - 1)] + [(n - 1, 0), (n // 2, 0)]
    kinds = ["odometry"] * (n - 1) + ["loop", "loop"]
    return _graph_from_gt(rng, gt, pairs, kinds, diag=diag), gt


def grid_with_loops(seed=1, nx=3, ny=3, nz=2):
    rng = np.random.default_rng(seed)
    cells = [(x, y if x % 2 == 0 else ny - 1 - y, z) for z in range(nz) for x in range(nx) for y in range(ny)]
    gt = np.stack([pose_from_tq(np.array(c, float), rotmat_to_quat(_rand_rot(rng, 1, 0.5)[0])) for c in cells])
    index = {c: k for k, c in enumerate(cells)}
    pairs = [(k, k + 1) for k in range(len(cells) - 1)]
    kinds = ["odometry"] * len(pairs)
    for c, k in index.items():
        for d in ((1, 0, 0), (0, 1, 0), (0, 0, 1)):
            nb = (c[0] + d[0], c[1] + d[1], c[2] + d[2])
            if nb in index and abs(index[nb] - k) != 1:
                pairs.append((k, index[nb]))
                kinds.append("loop")
    return _graph_from_gt(rng, gt, pairs, kinds), gt


def _backends():
    return [b for b in ("torch", "ceres", "pypose") if b in _backend.available("posegraph")]


def _pose_err(poses7, gt):
    est = pose_from_tq(poses7[:, :3], poses7[:, 3:])
    return np.abs(est[:, :3, 3] - gt[:, :3, 3]).max()


# ---- SO(3) / SE(3) helpers ----------------------------------------------------------------------------
def test_quaternion_conversions_match_scipy_and_are_small_angle_safe():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    # near 180 degrees (w ~ 0) each of Shepperd's four branches is taken
    q = np.concatenate([q, np.eye(4)[:3] + 1e-9, [[0.0, 0.0, 0.0, 1.0]]])
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    ref_r = Rotation.from_quat(q).as_matrix()  # scipy stores quaternions (x, y, z, w) too
    np.testing.assert_allclose(quat_to_rotmat(q), ref_r, atol=1e-12)
    np.testing.assert_allclose(lie.quat_to_rotmat(torch.as_tensor(q)).numpy(), ref_r, atol=1e-12)
    ref_q = Rotation.from_matrix(ref_r).as_quat()
    ref_q *= np.where(ref_q[:, 3:] < 0, -1.0, 1.0)  # slc2's convention: w >= 0
    np.testing.assert_allclose(rotmat_to_quat(ref_r), ref_q, atol=1e-9)
    np.testing.assert_allclose(lie.rotmat_to_quat(torch.as_tensor(ref_r)).numpy(), ref_q, atol=1e-9)
    with pytest.raises(ValueError):
        quat_to_rotmat(np.zeros(4))
    for scale in (0.0, 1e-12, 1e-6, 1e-3, 1.0, np.pi - 1e-6):
        phi = rng.normal(size=(20, 3))
        phi = phi / np.linalg.norm(phi, axis=1, keepdims=True) * scale
        t = torch.as_tensor(phi)
        back = lie.quat_log(lie.quat_exp(t))
        np.testing.assert_allclose(back.numpy(), phi, atol=1e-9)
        r = lie.so3_exp(t).numpy()
        assert np.all(np.isfinite(r))
        np.testing.assert_allclose(np.einsum("kji,kjl->kil", r, r), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)
    xi = torch.as_tensor(rng.normal(size=(30, 6)) * 0.7)
    np.testing.assert_allclose(lie.se3_log(lie.se3_exp(xi)).numpy(), xi.numpy(), atol=1e-10)
    # se3_exp against a 4x4 matrix exponential.
    xi0 = xi[0].numpy()
    hat = np.zeros((4, 4))
    hat[:3, :3] = lie.skew(torch.as_tensor(xi0[3:])).numpy()
    hat[:3, 3] = xi0[:3]
    from scipy.linalg import expm

    p = lie.se3_exp(xi[:1]).numpy()[0]
    np.testing.assert_allclose(pose_from_tq(p[:3], p[3:]), expm(hat), atol=1e-10)
    # Gradients stay finite at zero rotation.
    z = torch.zeros(2, 3, dtype=torch.float64, requires_grad=True)
    lie.quat_exp(z).sum().backward()
    assert torch.isfinite(z.grad).all()


def test_log_to_quat_error_matches_the_quaternion_form():
    rng = np.random.default_rng(4)
    xi = torch.as_tensor(rng.normal(size=(40, 6)))
    pose = lie.se3_exp(xi)
    q = pose[:, 3:]
    want = torch.cat([pose[:, :3], 2 * torch.where(q[:, 3:] < 0, -q, q)[:, :3]], 1)
    np.testing.assert_allclose(lie.log_to_quat_error(xi).numpy(), want.numpy(), atol=1e-12)


# ---- residual, cost and Jacobians -------------------------------------------------------------------------
def _reference_cost(g: PoseGraph, poses7) -> tuple[float, np.ndarray]:
    """0.5 sum e^T Omega e with e from 4x4 matrices (independent of the torch/C++ code)."""
    t = pose_from_tq(poses7[:, :3], poses7[:, 3:])
    z = pose_from_tq(g.measurements[:, :3], g.measurements[:, 3:])
    err = np.einsum("mij,mjk->mik", invert_pose(z), np.einsum("mij,mjk->mik", invert_pose(t[g.edge_i]), t[g.edge_j]))
    e = np.concatenate([err[:, :3, 3], 2 * rotmat_to_quat(err[:, :3, :3])[:, :3]], 1)
    return 0.5 * float(np.einsum("mi,mij,mj->", e, g.information, e)), e


def test_cost_is_half_e_omega_e_with_non_diagonal_information():
    g, _ = noisy_loop(seed=5)
    rng = np.random.default_rng(5)
    a = rng.normal(size=(g.num_edges, 6, 6)) * 3.0
    g.information = np.einsum("mij,mkj->mik", a, a) + 0.5 * np.eye(6)  # strongly correlated
    # Random poses far from the optimum, with arbitrary quaternion signs.
    poses = g.poses.copy()
    poses[:, :3] += rng.normal(size=(g.num_nodes, 3))
    poses[:, 3:] *= np.where(rng.uniform(size=(g.num_nodes, 1)) < 0.5, -1.0, 1.0)
    want, e = _reference_cost(g, poses)
    assert abs(g.cost(poses) - want) <= 1e-10 * want
    # The information really is non-diagonal, and whitening with L instead of L^T would give another cost.
    assert np.abs(g.information - np.einsum("mii->mi", g.information)[:, :, None] * np.eye(6)).max() > 1.0
    low = np.linalg.cholesky(g.information)
    per_edge = 0.5 * np.einsum("mi,mij,mj->m", e, g.information, e)
    wrong = 0.5 * (np.einsum("mij,mj->mi", low, e) ** 2).sum(1)
    assert np.max(np.abs(wrong - per_edge) / per_edge) > 0.05
    np.testing.assert_allclose(0.5 * (g.residuals(poses) ** 2).sum(1), per_edge, rtol=1e-10)


@needs_ceres
def test_ceres_residuals_and_cost_match_torch_on_random_graphs():
    nat = _backend.native_module()
    for seed in range(3):
        g, _ = noisy_loop(seed=10 + seed)
        rng = np.random.default_rng(seed)
        poses = g.poses + np.concatenate([rng.normal(size=(g.num_nodes, 3)), np.zeros((g.num_nodes, 4))], 1)
        poses[:, 3:] *= np.where(rng.uniform(size=(g.num_nodes, 1)) < 0.5, -1.0, 1.0)  # q and -q: one rotation
        cost, res = nat.posegraph_evaluate(poses, g.edge_i, g.edge_j, g.measurements, g.information, g.kinds)
        np.testing.assert_allclose(res, g.residuals(poses), rtol=1e-10, atol=1e-10)
        want, _ = _reference_cost(g, poses)
        assert abs(cost - want) <= 1e-10 * want
        for robust in ("huber", "cauchy"):
            c, _ = nat.posegraph_evaluate(poses, g.edge_i, g.edge_j, g.measurements, g.information, g.kinds,
                                          robust=robust, robust_scale=0.5)
            assert abs(c - g.cost(poses, robust, 0.5)) <= 1e-10 * c
            assert c < cost  # the loss does act on the loop edges


@needs_ceres
def test_ceres_analytic_jacobians_match_autodiff_on_random_poses():
    nat = _backend.native_module()
    rng = np.random.default_rng(21)
    for seed in range(3):
        g, _ = grid_with_loops(seed=seed)
        q = rng.normal(size=(g.num_nodes, 4))  # arbitrary rotations and signs, far from the optimum
        poses = np.concatenate([rng.normal(size=(g.num_nodes, 3)) * 3, q / np.linalg.norm(q, axis=1, keepdims=True)], 1)
        worst, scale = nat.posegraph_jacobian_check(poses, g.edge_i, g.edge_j, g.measurements, g.information, g.kinds)
        assert scale > 1.0 and worst <= 1e-10 * scale


def test_torch_jacobians_match_finite_differences():
    g, _ = noisy_loop(seed=6, n=6)
    x = torch.as_tensor(g.poses)
    x = torch.cat([x[:, :3], x[:, 3:] / x[:, 3:].norm(dim=-1, keepdim=True)], 1)
    args = (torch.as_tensor(g.edge_i), torch.as_tensor(g.edge_j), torch.as_tensor(g.measurements),
            torch.as_tensor(g.sqrt_information()))
    r, ji, jj = edge_residuals(x, *args, jacobians=True)
    eps = 1e-6
    for node_side, jac in (("i", ji), ("j", jj)):
        for k in range(6):
            num = torch.zeros_like(r)
            for sgn in (1, -1):
                dx = torch.zeros(g.num_nodes, 6, dtype=torch.float64)
                idx = torch.as_tensor(g.edge_i if node_side == "i" else g.edge_j)
                # Perturb each edge's node separately (edges of the loop share nodes).
                for m in range(g.num_edges):
                    dx.zero_()
                    dx[idx[m], k] = sgn * eps
                    rm, _, _ = edge_residuals(retract(x, torch.arange(g.num_nodes), dx), *args)
                    num[m] += sgn * rm[m] / (2 * eps)
            np.testing.assert_allclose(jac[:, :, k].numpy(), num.numpy(), atol=1e-6, rtol=1e-6)


# ---- backends reach one optimum ---------------------------------------------------------------------------
@pytest.mark.parametrize("make", [noisy_loop, grid_with_loops, lambda: noisy_loop(seed=7, diag=True)],
                         ids=["noisy_loop", "grid_loops", "diag_info"])
def test_backends_agree_and_recover_ground_truth(make):
    g, gt = make()
    results = {}
    for b in _backends():
        if b == "pypose" and g.num_nodes > 12:
            continue  # dense Jacobian: kept to the small graphs
        results[b] = optimize(g, backend=b, options=TIGHT)
    costs = {b: r.final_cost for b, r in results.items()}
    ref = results["torch"]
    assert ref.converged and ref.final_cost < 0.1 * ref.initial_cost
    for b, r in results.items():
        assert abs(r.final_cost - ref.final_cost) <= 1e-6 * ref.final_cost, costs
        assert abs(g.cost(r.poses) - r.final_cost) <= 1e-9 * r.final_cost
        np.testing.assert_allclose(pose_from_tq(r.poses[:, :3], r.poses[:, 3:]),
                                   pose_from_tq(ref.poses[:, :3], ref.poses[:, 3:]), atol=1e-5)
    # Ground truth within the noise (0.01 m per edge), far better than the drifting initial guess.
    assert _pose_err(ref.poses, gt) < 0.08
    assert _pose_err(ref.poses, gt) < 0.25 * _pose_err(g.poses, gt)


@needs_ceres
def test_ceres_analytic_and_autodiff_jacobians_agree():
    g, _ = grid_with_loops()
    a = optimize(g, backend="ceres", options=TIGHT)
    b = optimize(g, backend="ceres", options=SolverOptions(**{**TIGHT.__dict__, "jacobian": "autodiff"}))
    assert abs(a.final_cost - b.final_cost) <= 1e-9 * a.final_cost
    np.testing.assert_allclose(a.poses[:, :3], b.poses[:, :3], atol=1e-7)


@pytest.mark.parametrize("robust", ["huber", "cauchy"])
def test_robust_loss_on_loop_edges_backends_agree(robust):
    g, gt = noisy_loop(seed=8, n=10)
    # Corrupt one loop closure badly: the robust loss must keep the trajectory near ground truth.
    k = int(np.flatnonzero(g.kinds == 1)[-1])
    g.measurements[k, :3] += np.array([2.0, -1.5, 1.0])
    plain = optimize(g, backend="torch", options=TIGHT)
    res = {b: optimize(g, backend=b, robust=robust, robust_scale=1.0, options=TIGHT) for b in _backends()}
    ref = res["torch"]
    assert _pose_err(ref.poses, gt) < {"huber": 0.7, "cauchy": 0.5}[robust] * _pose_err(plain.poses, gt)
    for b, r in res.items():
        assert abs(r.final_cost - ref.final_cost) <= 1e-6 * ref.final_cost, (b, r.final_cost, ref.final_cost)
        assert abs(g.cost(r.poses, robust, 1.0) - r.final_cost) <= 1e-9 * r.final_cost


# ---- gauge, tiny graphs, validation -----------------------------------------------------------------------
@pytest.mark.parametrize("backend", _backends())
def test_gauge_fixing(backend):
    g, _ = noisy_loop(seed=9, n=8)
    a = optimize(g, backend=backend, options=TIGHT)
    np.testing.assert_array_equal(a.poses[0], g.poses[0] / np.r_[1, 1, 1, [np.linalg.norm(g.poses[0, 3:])] * 4])
    b = optimize(g, backend=backend, fixed=[3], options=TIGHT)
    assert np.allclose(b.poses[3, :3], g.poses[3, :3], atol=0)
    # Another gauge: the same cost, and the solutions differ by one rigid motion.
    assert abs(a.final_cost - b.final_cost) <= 1e-6 * a.final_cost
    ta, tb = a.c2w(), b.c2w()
    motion = tb[0] @ invert_pose(ta[0])
    np.testing.assert_allclose(np.einsum("ij,njk->nik", motion, ta), tb, atol=1e-6)
    c = optimize(g, backend=backend, fixed=[0, 4], options=TIGHT)
    np.testing.assert_allclose(c.poses[[0, 4], :3], g.poses[[0, 4], :3], atol=0)
    assert c.final_cost >= a.final_cost * (1 - 1e-9)


@pytest.mark.parametrize("backend", _backends())
def test_single_edge_graph(backend):
    rng = np.random.default_rng(11)
    z = _noise_pose(rng, 1, 0.5, 0.5)[0]
    g = PoseGraph.from_edges(np.stack([np.eye(4), np.eye(4)]), [[0, 1]], z[None], _rand_spd(rng, 1))
    r = optimize(g, backend=backend, options=TIGHT)
    assert r.initial_cost > 1.0 and r.final_cost < 1e-12
    np.testing.assert_allclose(r.c2w()[1], z, atol=1e-7)


def test_graph_without_edges_and_fixed_everything():
    g = PoseGraph(np.array([[0, 0, 0, 0, 0, 0, 1.0]]))
    g2, _ = noisy_loop(n=5)
    for b in _backends():
        r = optimize(g, backend=b)
        assert r.final_cost == 0.0 and r.converged and r.iterations == 0
        r2 = optimize(g2, backend=b, fixed=range(5))
        assert r2.iterations == 0, (b, r2.iterations)
        np.testing.assert_allclose(r2.poses[:, :3], g2.poses[:, :3])
        assert abs(r2.final_cost - g2.cost()) <= 1e-10 * g2.cost()


def test_disconnected_graph_is_a_clear_error():
    g, _ = noisy_loop(seed=12, n=6)
    keep = (g.edge_i < 3) == (g.edge_j < 3)  # cut every edge between {0,1,2} and {3,4,5}
    cut = PoseGraph(g.poses, g.edge_i[keep], g.edge_j[keep], g.measurements[keep], g.information[keep],
                    g.kinds[keep])
    for b in _backends():
        with pytest.raises(ValueError, match="disconnected.*2 connected components"):
            optimize(cut, backend=b)
    # Fixing a node in each component makes it well posed.
    r = optimize(cut, backend="torch", fixed=[0, 3])
    assert r.converged


def test_validation_errors_name_the_problem():
    g, _ = noisy_loop(seed=13, n=5)

    def variant(**kw):
        f = dict(poses=g.poses.copy(), edge_i=g.edge_i.copy(), edge_j=g.edge_j.copy(),
                 measurements=g.measurements.copy(), information=g.information.copy(), kinds=g.kinds.copy())
        f.update(kw)
        return PoseGraph(**f)

    bad_i = g.edge_i.copy()
    bad_i[2] = 7
    with pytest.raises(ValueError, match="edge 2 has node index i=7 outside"):
        optimize(variant(edge_i=bad_i), backend="torch")
    info = g.information.copy()
    info[1] = -np.eye(6)
    with pytest.raises(ValueError, match="edge 1 .*not positive definite"):
        optimize(variant(information=info), backend="torch")
    info = g.information.copy()
    info[3, 0, 1] += 5.0
    with pytest.raises(ValueError, match="edge 3 has a non-symmetric"):
        optimize(variant(information=info), backend="torch")
    poses = g.poses.copy()
    poses[4, 1] = np.nan
    with pytest.raises(ValueError, match="node 4 has a NaN"):
        optimize(variant(poses=poses), backend="torch")
    meas = g.measurements.copy()
    meas[0, 0] = np.inf
    with pytest.raises(ValueError, match="edge 0 has a NaN/inf measurement"):
        optimize(variant(measurements=meas), backend="torch")
    loop_i = g.edge_i.copy()
    loop_i[0] = g.edge_j[0]
    with pytest.raises(ValueError, match="edge 0 connects node 1 to itself"):
        optimize(variant(edge_i=loop_i), backend="torch")
    with pytest.raises(ValueError, match="fixed node"):
        optimize(g, backend="torch", fixed=[9])
    with pytest.raises(ValueError, match="at least one node must be fixed"):
        optimize(g, backend="torch", fixed=[])
    with pytest.raises(ValueError, match="unknown edge kind 'closure'"):
        PoseGraph.from_edges(g.poses, [[0, 1]], g.measurements[:1], kinds=["closure"])
    with pytest.raises(ValueError, match="poses: expected shape"):
        PoseGraph(np.zeros((3, 6)))
    with pytest.raises(ValueError, match="robust: unknown loss 'tukey'"):
        optimize(g, backend="torch", robust="tukey")
    with pytest.raises(ValueError, match="backend 'nope' is not available"):
        optimize(g, backend="nope")


def test_from_matrices_and_torch_inputs():
    g, gt = noisy_loop(seed=14, n=6)
    h = PoseGraph.from_edges(torch.as_tensor(g.c2w()), np.stack([g.edge_i, g.edge_j], 1),
                             pose_from_tq(g.measurements[:, :3], g.measurements[:, 3:]), g.information,
                             ["loop" if k else "odometry" for k in g.kinds])
    assert abs(h.cost() - g.cost()) <= 1e-10 * g.cost()
    with pytest.raises(ValueError, match="not orthonormal"):
        PoseGraph(np.tile(np.diag([2.0, 1, 1, 1]), (2, 1, 1)))


@needs_pypose
def test_pypose_refuses_big_graphs():
    g, _ = grid_with_loops()
    with pytest.raises(ValueError, match="dense Jacobian.*pypose_max_memory_mb"):
        optimize(g, backend="pypose", options=SolverOptions(pypose_max_memory_mb=0.1))
    assert pypose_memory_mb(1661, 6275) > 20000  # parking-garage: far beyond this machine


# ---- real benchmark graphs ---------------------------------------------------------------------------------
@needs_ceres
@pytest.mark.parametrize("name", ["tinyGrid3D", "smallGrid3D"])
def test_ceres_and_torch_agree_on_benchmark_graphs(posegraph_dir, name):
    g = PoseGraph.from_g2o(posegraph_dir / f"{name}.g2o")
    c = optimize(g, backend="ceres", options=TIGHT)
    t = optimize(g, backend="torch", options=TIGHT)
    assert c.converged and t.converged
    assert c.final_cost < 0.1 * c.initial_cost
    assert abs(c.initial_cost - t.initial_cost) <= 1e-10 * c.initial_cost
    assert abs(c.final_cost - t.final_cost) <= 1e-6 * c.final_cost
    np.testing.assert_allclose(c.poses[:, :3], t.poses[:, :3], atol=1e-5)


def test_torch_solves_small_grid(posegraph_dir):
    # Runs without the native module too (the fallback on its own); 512.70 is the README's reference.
    g = PoseGraph.from_g2o(posegraph_dir / "smallGrid3D.g2o")
    r = optimize(g, backend="torch")
    assert r.converged and abs(r.final_cost - 512.70) < 0.01


# ---- CLI ----------------------------------------------------------------------------------------------
def test_cli_pgo_json(tmp_path, capsys):
    from slc2.cli import main
    from slc2.data.g2o import read_g2o

    g, _ = grid_with_loops()
    src = tmp_path / "grid.g2o"
    g.to_g2o(src)
    out = tmp_path / "opt.g2o"
    assert main(["pgo", str(src), "--backend", "torch", "--json", "--out", str(out), "--max-iters", "50"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert {"backend", "nodes", "edges", "initial_cost", "final_cost", "iterations", "seconds"} <= set(rep)
    assert rep["backend"] == "torch" and rep["nodes"] == g.num_nodes and rep["edges"] == g.num_edges
    assert rep["final_cost"] < rep["initial_cost"]
    back = PoseGraph.from_g2o(out)
    assert abs(back.cost() - rep["final_cost"]) <= 1e-9 * rep["final_cost"]
    assert read_g2o(out).num_edges == g.num_edges
    # User errors: one line, exit status 2, nothing written.
    bad = tmp_path / "bad.g2o"
    bad.write_text("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nEDGE_SE3:QUAT 0 1 oops\n")
    assert main(["pgo", str(bad), "--out", str(tmp_path / "never.g2o")]) == 2
    assert "bad.g2o:2" in capsys.readouterr().err
    assert not (tmp_path / "never.g2o").exists()
    # An --out folder that does not exist is refused before solving, with the folder named.
    assert main(["pgo", str(src), "--backend", "torch", "--out", str(tmp_path / "missing" / "o.g2o")]) == 2
    assert "missing" in capsys.readouterr().err
    assert not (tmp_path / "missing").exists()


# ---- SE(2) graphs --------------------------------------------------------------------------------------------
def _se2_compose(a, b):
    """``a (+) b`` of ``[K, 3]`` planar poses."""
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    return np.stack([a[:, 0] + c * b[:, 0] - s * b[:, 1], a[:, 1] + s * b[:, 0] + c * b[:, 1], a[:, 2] + b[:, 2]], 1)


def _se2_between(a, b):
    """``a^-1 (+) b`` of ``[K, 3]`` planar poses."""
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    d = b[:, :2] - a[:, :2]
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], b[:, 2] - a[:, 2]], 1)


def planar_loop(seed=0, n=14, noise=(0.02, 0.01)):
    """A planar loop with cross links: noisy measurements from ground truth ``gt [N, 3]``; the initial guess
    drifts (0.3 m, 0.2 rad per node, node 0 exact); angles past +-pi exercise the wrap."""
    rng = np.random.default_rng(seed)
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    gt = np.stack([4 * np.cos(ang), 3 * np.sin(ang), ang + np.pi / 2 + rng.normal(size=n) * 0.1], 1)
    pairs = np.array([(k, k + 1) for k in range(n - 1)] + [(n - 1, 0), (n // 2, 0), (1, n - 2)])
    meas = _se2_between(gt[pairs[:, 0]], gt[pairs[:, 1]])
    meas += np.concatenate([rng.normal(size=(len(pairs), 2)) * noise[0], rng.normal(size=(len(pairs), 1)) * noise[1]], 1)
    a = rng.normal(size=(len(pairs), 3, 3)) * 0.5
    info = np.einsum("mij,mkj->mik", a, a) + np.diag([50.0, 80.0, 400.0])
    init = gt + np.concatenate([rng.normal(size=(n, 2)) * 0.3, rng.normal(size=(n, 1)) * 0.2], 1)
    init[0] = gt[0]
    kinds = np.where(np.abs(pairs[:, 0] - pairs[:, 1]) == 1, 0, 1)
    return PoseGraph(init, pairs[:, 0], pairs[:, 1], meas, info, kinds), gt


def test_se2_residual_known_answer():
    # Node i at (1, 2) facing +y; node j one metre ahead of it, turned by 0.3 rad.
    poses = np.array([[1.0, 2.0, np.pi / 2], [1.0, 3.0, np.pi / 2 + 0.3]])
    info = np.diag([1.0, 2.0, 3.0])
    exact = PoseGraph(poses, [0], [1], [[1.0, 0.0, 0.3]], info[None])
    assert exact.planar and exact.dof == 3
    np.testing.assert_allclose(exact.residuals(), 0.0, atol=1e-12)
    zero = PoseGraph(poses, [0], [1], [[0.0, 0.0, 0.0]], info[None])
    np.testing.assert_allclose(zero.residuals()[0], np.linalg.cholesky(info).T @ [1.0, 0.0, 0.3], atol=1e-12)
    assert abs(zero.cost() - 0.5 * (1.0 + 3 * 0.09)) < 1e-12
    # The angle error wraps: 2 pi + 0.1 is 0.1.
    wrapped = PoseGraph(poses, [0], [1], [[1.0, 0.0, 0.3 - 2 * np.pi - 0.1]], info[None])
    assert abs(wrapped.cost() - 0.5 * 3 * 0.01) < 1e-12


@needs_ceres
def test_se2_ceres_residuals_and_jacobians_match_torch():
    nat = _backend.native_module()
    rng = np.random.default_rng(3)
    for seed in range(3):
        g, _ = planar_loop(seed=seed)
        poses = g.poses + rng.normal(size=g.poses.shape) * [2.0, 2.0, 4.0]  # angles far past +-pi
        cost, res = nat.posegraph_evaluate(poses, g.edge_i, g.edge_j, g.measurements, g.information, g.kinds)
        np.testing.assert_allclose(res, g.residuals(poses), rtol=1e-10, atol=1e-10)
        assert abs(cost - g.cost(poses)) <= 1e-10 * cost
        worst, scale = nat.posegraph_jacobian_check(poses, g.edge_i, g.edge_j, g.measurements, g.information, g.kinds)
        assert scale > 1.0 and worst <= 1e-10 * scale


def test_se2_torch_jacobians_match_finite_differences():
    from slc2.ops.posegraph_torch import edge_residuals2d

    g, _ = planar_loop(seed=4, n=6)
    x = torch.as_tensor(g.poses)
    args = (torch.as_tensor(g.edge_i), torch.as_tensor(g.edge_j), torch.as_tensor(g.measurements),
            torch.as_tensor(g.sqrt_information()))
    r, ji, jj = edge_residuals2d(x, *args, jacobians=True)
    eps = 1e-6
    for side, jac in (("i", ji), ("j", jj)):
        idx = g.edge_i if side == "i" else g.edge_j
        for k in range(3):
            num = torch.zeros_like(r)
            for m in range(g.num_edges):
                for sgn in (1, -1):
                    xp = x.clone()
                    xp[idx[m], k] += sgn * eps
                    num[m] += sgn * edge_residuals2d(xp, *args)[0][m] / (2 * eps)
            np.testing.assert_allclose(jac[:, :, k].numpy(), num.numpy(), atol=1e-6, rtol=1e-6)


def test_se2_backends_agree_and_recover_ground_truth():
    g, gt = planar_loop(seed=5)
    res = {b: optimize(g, backend=b, options=TIGHT) for b in _backends()}
    ref = res["torch"]
    assert ref.converged and ref.final_cost < 0.01 * ref.initial_cost
    for b, r in res.items():
        assert abs(r.final_cost - ref.final_cost) <= 1e-6 * ref.final_cost, (b, r.final_cost, ref.final_cost)
        assert abs(g.cost(r.poses) - r.final_cost) <= 1e-9 * r.final_cost
        d = r.poses - ref.poses
        d[:, 2] = (d[:, 2] + np.pi) % (2 * np.pi) - np.pi
        assert np.abs(d).max() < 1e-5, b
    err = np.abs(ref.poses[:, :2] - gt[:, :2]).max()
    assert err < 0.2 and err < 0.5 * np.abs(g.poses[:, :2] - gt[:, :2]).max()


@pytest.mark.parametrize("backend", _backends())
def test_se2_noise_free_graph_is_solved_exactly(backend):
    g, gt = planar_loop(seed=6, n=8, noise=(0.0, 0.0))
    r = optimize(g, backend=backend, options=TIGHT)
    assert r.final_cost < 1e-12
    d = r.poses - gt
    d[:, 2] = (d[:, 2] + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(d).max() < 1e-6
    np.testing.assert_array_equal(r.poses[0], g.poses[0])  # the gauge


@needs_ceres
def test_se2_ceres_and_torch_agree_on_csail(posegraph_dir):
    g = PoseGraph.from_g2o(posegraph_dir / "CSAIL.g2o")  # edges only: chained odometry start
    assert g.planar and (g.num_nodes, g.num_edges) == (1045, 1172)
    c = optimize(g, backend="ceres", options=TIGHT)
    t = optimize(g, backend="torch", options=TIGHT)
    assert c.converged and t.converged and c.final_cost < 1e-3 * c.initial_cost
    assert abs(c.initial_cost - t.initial_cost) <= 1e-10 * c.initial_cost
    assert abs(c.final_cost - t.final_cost) <= 1e-6 * c.final_cost


# ---- rough edges: magnitudes, overflow, indefinite information, small graphs without scipy ----------------------
def test_magnitudes_that_cannot_be_squared_are_rejected():
    g, _ = noisy_loop(seed=15, n=5)
    poses = g.poses.copy()
    poses[2, 0] = 1e200
    with pytest.raises(ValueError, match="node 2 has a pose entry of magnitude 1.000e\\+200, above 1e\\+150"):
        optimize(g.with_poses(poses), backend="torch")
    meas = g.measurements.copy()
    meas[1, 2] = 1e308
    bad = PoseGraph(g.poses, g.edge_i, g.edge_j, meas, g.information, g.kinds)
    with pytest.raises(ValueError, match="edge 1 has a measurement entry of magnitude"):
        optimize(bad, backend="torch")
    info = g.information.copy()
    info[0] *= 1e160
    with pytest.raises(ValueError, match="edge 0 has an information entry of magnitude"):
        optimize(PoseGraph(g.poses, g.edge_i, g.edge_j, g.measurements, info, g.kinds), backend="torch")


def _overflowing_graph():
    """Accepted by validation, but its cost overflows: errors of 1e100 m weighted by 1e140."""
    g, _ = noisy_loop(seed=16, n=5)
    poses = g.poses.copy()
    poses[3, :3] = 1e100
    return PoseGraph(poses, g.edge_i, g.edge_j, g.measurements, g.information * 1e138, g.kinds)


@pytest.mark.parametrize("backend", _backends())
def test_non_finite_cost_is_a_failure(backend):
    g = _overflowing_graph()
    g.validate()
    with pytest.raises(RuntimeError, match="solve failed"):
        optimize(g, backend=backend)


def test_repaired_information_is_the_nearest_positive_definite():
    g, _ = noisy_loop(seed=17, n=6)
    info = g.information.copy()
    lam, vec = np.linalg.eigh(info[2])
    lam[0] = -abs(lam[0])  # indefinite, as in some public files
    info[2] = vec @ np.diag(lam) @ vec.T
    bad = PoseGraph(g.poses, g.edge_i, g.edge_j, g.measurements, info, g.kinds)
    with pytest.raises(ValueError, match="edge 2 .*not positive definite.*1 such edges.*--repair-information"):
        bad.validate()
    fixed, count = bad.repaired()
    assert count == 1
    fixed.validate()
    np.testing.assert_array_equal(np.delete(fixed.information, 2, 0), np.delete(info, 2, 0))
    new_lam = np.linalg.eigvalsh(fixed.information[2])
    np.testing.assert_allclose(new_lam[1:], np.sort(lam)[1:], rtol=1e-10)  # only the negative one moves
    assert 0 < new_lam[0] < 1e-6 * new_lam[-1]
    assert bad.repaired()[0].repaired()[1] == 0 and g.repaired()[1] == 0


def test_small_graphs_are_solved_without_importing_scipy(posegraph_dir):
    # scipy's first import costs more than a whole small solve; the SLAM solves small graphs at every loop.
    import subprocess
    import sys

    code = (
        "import sys, torch\n"
        "from slc2.ops.posegraph import PoseGraph, optimize\n"
        f"g = PoseGraph.from_g2o({str(posegraph_dir / 'tinyGrid3D.g2o')!r})\n"
        "r = optimize(g, backend='torch')\n"
        "assert r.converged and r.final_cost < 0.1 * r.initial_cost, r\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] == 'scipy'))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_dense_and_sparse_normal_equations_agree(monkeypatch):
    from slc2.ops import posegraph_torch

    g, _ = grid_with_loops(seed=2)
    dense = optimize(g, backend="torch", options=TIGHT)
    monkeypatch.setattr(posegraph_torch, "DENSE_MAX_UNKNOWNS", 0)
    sparse = optimize(g, backend="torch", options=TIGHT)
    assert dense.iterations == sparse.iterations
    assert abs(dense.final_cost - sparse.final_cost) <= 1e-9 * dense.final_cost
    np.testing.assert_allclose(dense.poses, sparse.poses, atol=1e-8)


def _one_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    return lines[0]


def test_cli_pgo_se2_and_edges_only(tmp_path, capsys):
    from slc2.cli import main

    g, _ = planar_loop(seed=7)
    src = tmp_path / "planar.g2o"
    g.to_g2o(src)
    out = tmp_path / "planar_opt.g2o"
    assert main(["pgo", str(src), "--json", "--out", str(out)]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["dimension"] == 2 and rep["final_cost"] < 0.01 * rep["initial_cost"]
    assert rep["initial_from_odometry"] is False and rep["repaired_information"] == 0
    back = PoseGraph.from_g2o(out)
    assert back.planar and abs(back.cost() - rep["final_cost"]) <= 1e-9 * rep["final_cost"]
    # An edges-only file: the chained start is announced on stderr, stdout stays one JSON object.
    edges = tmp_path / "edges.g2o"
    edges.write_text("\n".join(ln for ln in src.read_text().splitlines() if ln.startswith("EDGE_SE2")) + "\n")
    assert main(["pgo", str(edges), "--json", "--backend", "torch"]) == 0
    cap = capsys.readouterr()
    assert json.loads(cap.out)["initial_from_odometry"] is True
    assert "no vertex lines: initial poses chained" in _one_line(cap.err)


@pytest.mark.parametrize("backend", _backends())
def test_cli_pgo_overflow_and_huge_values_fail_cleanly(tmp_path, capfd, backend):
    from slc2.cli import main

    out = tmp_path / "never.g2o"
    over = tmp_path / "overflow.g2o"
    _overflowing_graph().to_g2o(over)
    # capfd: Ceres' glog would write to the file descriptor itself, past sys.stderr.
    assert main(["pgo", str(over), "--backend", backend, "--out", str(out), "--json"]) == 2
    cap = capfd.readouterr()
    assert "solve failed" in _one_line(cap.err) and cap.out == ""
    huge = tmp_path / "huge.g2o"
    g, _ = noisy_loop(seed=18, n=5)
    poses = g.poses.copy()
    poses[1, 0] = 1e200
    g.with_poses(poses).to_g2o(huge)
    assert main(["pgo", str(huge), "--backend", backend, "--out", str(out)]) == 2
    assert "above 1e+150" in _one_line(capfd.readouterr().err)
    assert not out.exists()


def test_cli_pgo_repair_information(tmp_path, capsys):
    from slc2.cli import main

    g, _ = noisy_loop(seed=19, n=6)
    info = g.information.copy()
    info[1] = np.diag([5.0, 5, 5, 5, 5, -1])
    info[3] = np.diag([5.0, 5, 5, 5, 0, 5])
    src = tmp_path / "indefinite.g2o"
    PoseGraph(g.poses, g.edge_i, g.edge_j, g.measurements, info, g.kinds).to_g2o(src)
    out = tmp_path / "fixed.g2o"
    assert main(["pgo", str(src), "--backend", "torch", "--out", str(out)]) == 2
    assert "--repair-information" in _one_line(capsys.readouterr().err) and not out.exists()
    assert main(["pgo", str(src), "--backend", "torch", "--json", "--repair-information", "--out", str(out)]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["repaired_information"] == 2 and rep["termination"] == "CONVERGENCE"
    PoseGraph.from_g2o(out).validate()  # the repaired information is what is written


def _grid_file(tmp_path):
    g, _ = grid_with_loops()
    src = tmp_path / "grid.g2o"
    g.to_g2o(src)
    return src


@needs_ceres
def test_cli_pgo_verbose_keeps_stdout_json(tmp_path, capfd):
    from slc2.cli import main

    src = _grid_file(tmp_path)
    assert main(["pgo", str(src), "--json", "--verbose", "--initial-radius", "1e4"]) == 0
    cap = capfd.readouterr()
    assert json.loads(cap.out)["iterations"] > 0 and "iter" in cap.err
    assert main(["pgo", str(src), "--initial-radius", "-1"]) == 2
    assert "--initial-radius must be finite and > 0" in _one_line(capfd.readouterr().err)


@needs_pypose
def test_cli_pgo_pypose_refusal_names_the_flag(tmp_path, capsys):
    from slc2.cli import main

    src = _grid_file(tmp_path)
    assert main(["pgo", str(src), "--backend", "pypose", "--pypose-max-memory-mb", "0.5"]) == 2
    assert "--pypose-max-memory-mb" in _one_line(capsys.readouterr().err)


@needs_ceres
def test_ceres_extrapolated_stop_keeps_the_minimum(posegraph_dir):
    # The extrapolated stop only skips Ceres' confirming solve: the same minimum, to the function tolerance.
    for name in ("smallGrid3D", "CSAIL"):
        g = PoseGraph.from_g2o(posegraph_dir / f"{name}.g2o")
        on = optimize(g, backend="ceres")
        off = optimize(g, backend="ceres", options=SolverOptions(extrapolated_stop=False))
        assert on.converged and off.converged
        assert "extrapolation" in on.message and "extrapolation" not in off.message
        assert on.iterations <= off.iterations
        assert abs(on.final_cost - off.final_cost) <= 2 * SolverOptions().function_tolerance * off.final_cost
