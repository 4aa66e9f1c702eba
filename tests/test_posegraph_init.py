"""Chordal initialisation of pose graphs (slc2.ops.posegraph_init and its native twin)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_posegraph import _backends, grid_with_loops, noisy_loop, planar_loop

from slc2 import _backend
from slc2.ops.posegraph import PoseGraph, SolverOptions, optimize, resolve_initialization
from slc2.ops.posegraph_init import chordal_initialization

HAS_CERES = "ceres" in _backend.available("posegraph")
needs_ceres = pytest.mark.skipif(not HAS_CERES, reason="native module built without Ceres")


def _init_ref(g: PoseGraph, fixed) -> np.ndarray:
    return chordal_initialization(g.poses, g.edge_i, g.edge_j, g.measurements, g.information,
                                  np.asarray(fixed, np.int64))


def _init_native(g: PoseGraph, fixed) -> np.ndarray:
    nat = _backend.native_module()
    return nat.posegraph_chordal_init(g.poses, g.edge_i, g.edge_j, g.measurements, g.information, g.kinds,
                                      np.asarray(fixed, np.int64))


def _exact(g: PoseGraph, gt: np.ndarray) -> PoseGraph:
    """``g`` with noise-free measurements of ``gt`` (c2w ``[N, 4, 4]``, or ``[N, 3]`` planar)."""
    if g.planar:
        a, b = gt[g.edge_i], gt[g.edge_j]
        c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
        d = b[:, :2] - a[:, :2]
        meas = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], b[:, 2] - a[:, 2]], 1)
    else:
        meas = np.einsum("mji,mjk->mik", gt[g.edge_i][:, :3, :3], gt[g.edge_j][:, :3, :3])
        t = np.einsum("mji,mj->mi", gt[g.edge_i][:, :3, :3], gt[g.edge_j][:, :3, 3] - gt[g.edge_i][:, :3, 3])
        m4 = np.tile(np.eye(4), (g.num_edges, 1, 1))
        m4[:, :3, :3], m4[:, :3, 3] = meas, t
        meas = m4
    return PoseGraph.from_edges(g.poses if g.planar else g.c2w(), np.stack([g.edge_i, g.edge_j], 1), meas,
                                g.information, g.kinds)


@pytest.mark.parametrize("make", [noisy_loop, grid_with_loops, planar_loop])
def test_noise_free_graph_is_recovered_exactly_from_a_bad_start(make):
    g, gt = make()
    g = _exact(g, gt)
    # fixed node 0 is exact in these graphs; everything else starts far off
    got = _init_ref(g, [0])
    if g.planar:
        np.testing.assert_allclose(got[:, :2], gt[:, :2], atol=1e-9)
        wrapped = np.angle(np.exp(1j * (got[:, 2] - gt[:, 2])))
        np.testing.assert_allclose(wrapped, 0.0, atol=1e-9)
    else:
        c2w = PoseGraph(got).c2w()
        np.testing.assert_allclose(c2w[:, :3, :4], gt[:, :3, :4], atol=1e-9)
    assert g.cost(got) < 1e-15 < g.cost()


@needs_ceres
@pytest.mark.parametrize("seed", range(4))
def test_native_matches_reference_on_random_graphs(seed):
    rng = np.random.default_rng(seed)
    for make in (noisy_loop, grid_with_loops, planar_loop):
        g, _ = make(seed=seed)
        fixed = sorted({0, int(rng.integers(1, g.num_nodes))})  # one or two fixed nodes
        ref, nat = _init_ref(g, fixed), _init_native(g, fixed)
        np.testing.assert_allclose(nat, ref, atol=1e-9, err_msg=make.__name__)
        np.testing.assert_array_equal(nat[fixed], g.poses[fixed])  # fixed nodes untouched
        assert g.cost(nat) < g.cost()


def test_every_backend_reaches_the_same_minimum_from_the_chordal_start():
    g, gt = grid_with_loops(seed=3)
    res = {b: optimize(g, backend=b, options=SolverOptions(initialization="chordal"))
           for b in _backends() if b != "pypose"}
    plain = optimize(g, backend="torch", options=SolverOptions(initialization="none"))
    for b, r in res.items():
        assert r.initialization == "chordal" and r.converged, b
        # initial_cost is the cost of the poses given, not of the chordal start
        assert abs(r.initial_cost - g.cost()) <= 1e-9 * g.cost(), b
        assert abs(r.final_cost - plain.final_cost) <= 1e-6 * plain.final_cost, b
        assert r.iterations <= plain.iterations, b


def test_auto_keeps_the_estimate_when_a_robust_loss_guards_loop_edges():
    g, _ = noisy_loop()
    assert resolve_initialization("auto", g, None) == "chordal"
    assert resolve_initialization("auto", g, "huber") == "none"  # noisy_loop has loop edges
    odo_only = PoseGraph(g.poses, g.edge_i, g.edge_j, g.measurements, g.information)
    assert resolve_initialization("auto", odo_only, "huber") == "chordal"
    assert resolve_initialization("none", g, None) == "none"
    with pytest.raises(ValueError, match="initialization"):
        optimize(g, options=SolverOptions(initialization="spectral"))
    r = optimize(g, robust="huber")
    assert r.initialization == "none"


def test_cli_init_option(tmp_path, capsys):
    from slc2.cli import main

    g, _ = noisy_loop()
    path = tmp_path / "g.g2o"
    g.to_g2o(path)
    assert main(["pgo", str(path), "--backend", "torch", "--json", "--init", "none"]) == 0
    assert json.loads(capsys.readouterr().out)["initialization"] == "none"
    assert main(["pgo", str(path), "--backend", "torch", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["initialization"] == "chordal"
    with pytest.raises(SystemExit) as exc:  # argparse: one usage line naming --init, status 2
        main(["pgo", str(path), "--init", "svd"])
    assert exc.value.code == 2 and "--init" in capsys.readouterr().err
