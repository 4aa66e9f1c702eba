"""SE(3) and SE(2) pose-graph optimisation: the graph, its validation and one ``optimize`` over three backends.

Backends (chosen with :func:`slc2._backend.resolve`):

* ``ceres``: the native Ceres core (``csrc/posegraph``), sparse normal Cholesky; the default where built.
* ``torch``: a sparse Levenberg-Marquardt in torch + scipy, dense torch Cholesky for small graphs
  (:mod:`slc2.ops.posegraph_torch`).
* ``pypose``: PyPose's ``LevenbergMarquardt`` (Wang et al., "PyPose: A Library for Robot Learning with
  Physics-based Optimization", CVPR 2023), the optimiser of SLC2-SLAM (Ming et al., RA-L 2025). It builds a
  dense Jacobian, so it is refused beyond a memory estimate (``SolverOptions.pypose_max_memory_mb``).

All three minimise the same cost. For an edge ``i -> j`` with measured relative pose ``Z_ij`` and information
``Omega = U^T U`` (``U = L^T``, ``L`` the lower Cholesky factor)::

    T_err = Z_ij^-1 T_i^-1 T_j,   e = [ t(T_err) ; 2 sin(theta/2) a ]   (theta a = Log(R(T_err)), theta <= pi)
    cost  = 0.5 * sum_edges rho(|U e|^2) = 0.5 * sum e^T Omega e   without a robust loss

``e`` is the quaternion form of ``Log(T_err)`` (equal to first order); ``rho`` is Ceres' Huber or Cauchy loss
on loop edges when ``robust`` is set, the identity otherwise.

Planar graphs (g2o ``VERTEX_SE2`` / ``EDGE_SE2``; poses ``[N, 3]`` = x, y, theta) use g2o's SE(2) error
``e = [R_z^T (R_i^T (p_j - p_i) - p_z) ; wrap(theta_j - theta_i - theta_z)]`` with ``[M, 3, 3]`` information,
solved in 3 parameters per pose by every backend (see :func:`slc2.ops.posegraph_torch.edge_residuals2d`). Embedding them in
SE(3) was not chosen: its rotation error ``2 sin(theta/2)`` is not ``theta``, so it would move the optimum.
"""

from __future__ import annotations

import os
import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from .. import _backend

KINDS = ("odometry", "loop")
ROBUST = ("huber", "cauchy")
# Largest accepted |entry| of a pose or measurement: its square (and sums of a few) stays finite in float64.
MAX_MAGNITUDE = 1e150


def _as_numpy(a, name: str) -> np.ndarray:
    if hasattr(a, "detach"):  # torch tensor
        a = a.detach().cpu().numpy()
    try:
        return np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: not a numeric array ({exc})") from None


def _poses7(a, name: str) -> np.ndarray:
    """``[K, 4, 4]`` (or ``[K, 3, 4]``) matrices or ``[K, 7]`` vectors to ``[K, 7]`` float64; planar
    ``[K, 3]`` (x, y, theta) are passed through."""
    from ..geometry.se3 import rotmat_to_quat

    a = _as_numpy(a, name)
    if a.ndim == 2 and a.shape[1] in (7, 3):  # SE(3) (t, quat xyzw) or SE(2) (x, y, theta)
        return a.copy()
    if a.ndim == 3 and a.shape[1:] in ((4, 4), (3, 4)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: contains NaN or inf")
        rot = a[:, :3, :3]
        err = np.abs(np.einsum("kji,kjl->kil", rot, rot) - np.eye(3)).max(initial=0.0)
        if err > 1e-6:
            raise ValueError(f"{name}: rotation blocks are not orthonormal (max |R^T R - I| = {err:.2e})")
        return np.concatenate([a[:, :3, 3], rotmat_to_quat(rot)], axis=1)
    raise ValueError(f"{name}: expected shape [K, 4, 4], [K, 7] or (SE(2)) [K, 3], got {list(a.shape)}")


@dataclass
class PoseGraph:
    """An SE(3) pose graph, or a planar SE(2) one (``poses [N, 3]``; then ``D = 3`` below, else ``D = 6``).

    Attributes:
        poses: ``[N, 7]`` node poses (c2w: t, quat xyzw), or ``[N, 3]`` (x, y, theta), float64.
        edge_i, edge_j: ``[M]`` int64 node indices of each edge ``i -> j``.
        measurements: ``[M, 7]`` (``[M, 3]``) measured relative poses ``Z_ij = T_i^-1 T_j``.
        information: ``[M, D, D]`` symmetric positive-definite information (translation block first).
        kinds: ``[M]`` int8, 0 ``odometry`` / 1 ``loop`` (the robust loss applies to loops); default all 0.
        fixed: node indices held constant by default (e.g. a g2o file's ``FIX``); empty means "the first".
        node_ids: ``[N]`` external ids (g2o vertex ids), ``arange(N)`` by default.
    """

    poses: np.ndarray
    edge_i: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    edge_j: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    measurements: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    information: np.ndarray = field(default_factory=lambda: np.zeros((0, 6, 6)))
    kinds: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int8))
    fixed: tuple[int, ...] = ()
    node_ids: np.ndarray | None = None

    def __post_init__(self):
        self.poses = _poses7(self.poses, "poses")
        self.edge_i = np.asarray(self.edge_i, dtype=np.int64).reshape(-1)
        self.edge_j = np.asarray(self.edge_j, dtype=np.int64).reshape(-1)
        self.measurements = (
            _poses7(self.measurements, "measurements") if np.size(self.measurements)
            else np.zeros((0, self.poses.shape[1]))
        )
        self.information = _as_numpy(self.information, "information")
        if self.information.size == 0:
            self.information = np.zeros((0, self.dof, self.dof))
        self.kinds = np.asarray(self.kinds, dtype=np.int8).reshape(-1)
        if self.kinds.size == 0:  # not given: every edge odometry
            self.kinds = np.zeros(self.edge_i.shape[0], np.int8)
        self.fixed = tuple(int(f) for f in self.fixed)
        if self.node_ids is None:
            self.node_ids = np.arange(self.poses.shape[0], dtype=np.int64)
        self.node_ids = np.asarray(self.node_ids, dtype=np.int64)

    # ---- construction ---------------------------------------------------------------------------
    @classmethod
    def from_edges(cls, poses, edges, measurements, information=None, kinds=None, fixed=()) -> "PoseGraph":
        """Build a graph from nodes and edge lists.

        Args:
            poses: ``[N, 4, 4]`` c2w matrices or ``[N, 7]`` (numpy or torch); ``[N, 3]`` for an SE(2) graph.
            edges: ``[M, 2]`` node indices ``(i, j)``.
            measurements: ``[M, 4, 4]`` or ``[M, 7]`` relative poses ``T_i^-1 T_j`` (``[M, 3]`` for SE(2)).
            information: ``[M, D, D]``, one ``[D, D]`` for all edges, or None (identity).
            kinds: ``[M]`` strings ``"odometry"`` / ``"loop"`` or ints 0 / 1; None: all odometry.
            fixed: default fixed node indices.
        """
        edges = np.asarray(edges, dtype=np.int64)
        if edges.size == 0:
            edges = edges.reshape(0, 2)
        if edges.ndim != 2 or edges.shape[1] != 2:
            raise ValueError(f"edges: expected shape [M, 2], got {list(edges.shape)}")
        m = edges.shape[0]
        poses = _poses7(poses, "poses")
        d = 3 if poses.shape[1] == 3 else 6
        meas = _poses7(measurements, "measurements") if m else np.zeros((0, poses.shape[1]))
        if information is None:
            info = np.broadcast_to(np.eye(d), (m, d, d)).copy()
        else:
            info = _as_numpy(information, "information")
            if info.shape == (d, d):
                info = np.broadcast_to(info, (m, d, d)).copy()
        if kinds is None:
            kind_arr = np.zeros(m, np.int8)
        else:
            kind_arr = np.array([_kind_code(k, n) for n, k in enumerate(kinds)], dtype=np.int8).reshape(-1)
        return cls(poses, edges[:, 0], edges[:, 1], meas, info, kind_arr, tuple(fixed))

    @classmethod
    def from_g2o(cls, path: str | os.PathLike, unknown: str = "error") -> "PoseGraph":
        """Read a g2o file (:func:`slc2.data.g2o.read_g2o`). g2o has no edge kinds: an edge between nodes
        adjacent in id order is ``odometry``, any other ``loop``."""
        from ..data.g2o import read_g2o

        return cls.from_g2o_graph(read_g2o(path, unknown=unknown))

    @classmethod
    def from_g2o_graph(cls, g) -> "PoseGraph":
        """The graph of parsed g2o arrays (:class:`slc2.data.g2o.G2OGraph`), kinds as in :meth:`from_g2o`."""
        kinds = np.where(np.abs(g.edge_i - g.edge_j) == 1, 0, 1).astype(np.int8)
        return cls(g.poses, g.edge_i, g.edge_j, g.measurements, g.information, kinds, g.fixed, g.node_ids)

    def to_g2o(self, path: str | os.PathLike) -> None:
        """Write the graph (current poses) as g2o, atomically."""
        from ..data.g2o import write_g2o

        write_g2o(self, path)

    def with_poses(self, poses) -> "PoseGraph":
        """A copy with other node poses ``[N, 7]`` or ``[N, 4, 4]`` (``[N, 3]`` for an SE(2) graph)."""
        p = _poses7(poses, "poses")
        if p.shape != self.poses.shape:
            raise ValueError(f"poses: expected {self.num_nodes} poses, got {p.shape[0]}")
        return PoseGraph(p, self.edge_i, self.edge_j, self.measurements, self.information, self.kinds,
                         self.fixed, self.node_ids)

    # ---- views ----------------------------------------------------------------------------------
    @property
    def planar(self) -> bool:
        """An SE(2) graph (poses ``[N, 3]``)."""
        return self.poses.shape[1] == 3

    @property
    def dof(self) -> int:
        """Degrees of freedom per pose, D: 3 (SE(2)) or 6 (SE(3))."""
        return 3 if self.planar else 6

    @property
    def num_nodes(self) -> int:
        return int(self.poses.shape[0])

    @property
    def num_edges(self) -> int:
        return int(self.edge_i.shape[0])

    def c2w(self) -> np.ndarray:
        """Node poses as ``[N, 4, 4]`` matrices (SE(2) poses lie in the plane z = 0)."""
        return _c2w(self.poses)

    # ---- checks ---------------------------------------------------------------------------------
    def validate(self, fixed: tuple[int, ...] | None = None) -> None:
        """Raise one ``ValueError`` naming the first problem: shapes, NaN, magnitudes beyond
        ``MAX_MAGNITUDE``, bad indices, self-loops, non-SPD information, unknown kinds, fixed indices, or a
        connected component without a fixed node (its poses would be undetermined)."""
        n, m, d, w = self.num_nodes, self.num_edges, self.dof, self.poses.shape[1]
        if n == 0:
            raise ValueError("pose graph: no nodes")
        _check_values("node", "pose", self.poses)
        if not self.planar:
            qn = np.linalg.norm(self.poses[:, 3:], axis=1)
            if np.any(qn < 1e-12):
                raise ValueError(f"pose graph: node {int(np.argmax(qn < 1e-12))} has a zero quaternion")
        for name, arr, shape in (
            ("edge_j", self.edge_j, (m,)),
            ("measurements", self.measurements, (m, w)),
            ("information", self.information, (m, d, d)),
            ("kinds", self.kinds, (m,)),
        ):
            if arr.shape != shape:
                raise ValueError(f"pose graph: {name} has shape {list(arr.shape)}, expected {list(shape)}")
        if self.node_ids.shape != (n,):
            raise ValueError(f"pose graph: node_ids has shape {list(self.node_ids.shape)}, expected [{n}]")
        if m:
            for name, idx in (("i", self.edge_i), ("j", self.edge_j)):
                out = (idx < 0) | (idx >= n)
                if np.any(out):
                    k = int(np.argmax(out))
                    raise ValueError(f"pose graph: edge {k} has node index {name}={int(idx[k])} outside [0, {n})")
            selfl = self.edge_i == self.edge_j
            if np.any(selfl):
                k = int(np.argmax(selfl))
                raise ValueError(f"pose graph: edge {k} connects node {int(self.edge_i[k])} to itself")
            _check_values("edge", "measurement", self.measurements)
            if not self.planar and np.any(np.linalg.norm(self.measurements[:, 3:], axis=1) < 1e-12):
                raise ValueError("pose graph: an edge measurement has a zero quaternion")
            info = self.information
            finite = np.all(np.isfinite(info), axis=(1, 2))
            if not np.all(finite):
                raise ValueError(f"pose graph: edge {int(np.argmax(~finite))} has a NaN/inf information matrix")
            big = np.abs(info).max(axis=(1, 2)) > MAX_MAGNITUDE
            if np.any(big):
                k = int(np.argmax(big))
                raise ValueError(f"pose graph: edge {k} has an information entry of magnitude "
                                 f"{np.abs(info[k]).max():.3e}, above {MAX_MAGNITUDE:.0e}")
            asym = np.abs(info - info.transpose(0, 2, 1)).max(axis=(1, 2))
            scale = 1.0 + np.abs(info).max(axis=(1, 2))
            if np.any(asym > 1e-9 * scale):
                raise ValueError(f"pose graph: edge {int(np.argmax(asym > 1e-9 * scale))} has a non-symmetric information matrix")
            low = np.linalg.eigvalsh(info)[:, 0]
            bad_pd = low <= 1e-12 * scale
            if np.any(bad_pd):
                k = int(np.argmax(bad_pd))
                raise ValueError(
                    f"pose graph: edge {k} ({int(self.edge_i[k])} -> {int(self.edge_j[k])}) has an information "
                    f"matrix that is not positive definite (smallest eigenvalue {low[k]:.3e}; {int(bad_pd.sum())} "
                    f"such edges); `slc2 pgo --repair-information` (PoseGraph.repaired()) projects them to the "
                    f"nearest positive-definite matrices"
                )
            if np.any((self.kinds != 0) & (self.kinds != 1)):
                raise ValueError(f"pose graph: kinds must be 0 (odometry) or 1 (loop), got {sorted(set(self.kinds.tolist()))}")
        fixed = self.default_fixed() if fixed is None else tuple(fixed)
        if not fixed:
            raise ValueError("pose graph: at least one node must be fixed (the gauge: poses are relative)")
        bad = [f for f in fixed if not 0 <= f < n]
        if bad:
            raise ValueError(f"pose graph: fixed node(s) {bad} outside [0, {n})")
        self._check_connected(fixed)

    def repaired(self) -> tuple["PoseGraph", int]:
        """A copy whose indefinite (or nearly singular) information matrices are replaced by the nearest
        positive-definite ones, and how many were replaced.

        Each such matrix ``V diag(l) V^T`` becomes ``V diag(max(l, floor)) V^T`` (Frobenius-nearest with
        eigenvalues >= floor), ``floor = 1e-9 * max(1, |l|_max)``: comfortably above :meth:`validate`'s
        threshold, so the result is accepted and its Cholesky factor is well defined.
        """
        info = self.information.copy()
        if self.num_edges:
            sym = 0.5 * (info + info.transpose(0, 2, 1))
            lam, vec = np.linalg.eigh(sym)
            scale = 1.0 + np.abs(info).max(axis=(1, 2))
            bad = np.flatnonzero(lam[:, 0] <= 1e-12 * scale)
            if bad.size:
                floor = 1e-9 * np.maximum(1.0, np.abs(lam[bad]).max(axis=1))
                lam_b = np.maximum(lam[bad], floor[:, None])
                info[bad] = np.einsum("mij,mj,mkj->mik", vec[bad], lam_b, vec[bad])
        else:
            bad = np.zeros(0, np.int64)
        g = PoseGraph(self.poses, self.edge_i, self.edge_j, self.measurements, info, self.kinds, self.fixed,
                      self.node_ids)
        return g, int(bad.size)

    def default_fixed(self) -> tuple[int, ...]:
        """``self.fixed`` if set, else the first node."""
        return self.fixed if self.fixed else (0,)

    def _check_connected(self, fixed) -> None:
        label = _components(self.num_nodes, self.edge_i, self.edge_j)
        anchored_roots = set(label[list(fixed)].tolist())
        anchored = np.isin(label, list(anchored_roots))
        if not anchored.all():
            ncomp = np.unique(label).size
            loose = np.flatnonzero(~anchored)
            n_loose = np.unique(label[loose]).size
            raise ValueError(
                f"pose graph is disconnected: {ncomp} connected components, {n_loose} without a "
                f"fixed node; e.g. node(s) {loose[:8].tolist()} are not connected to any of the fixed nodes "
                f"{list(fixed)[:8]} (add edges or fix a node in every component)"
            )

    def sqrt_information(self) -> np.ndarray:
        """``[M, D, D]`` upper factors ``U = L^T`` with ``Omega = L L^T = U^T U`` (the whitening)."""
        if self.num_edges == 0:
            return np.zeros((0, self.dof, self.dof))
        return np.linalg.cholesky(self.information).transpose(0, 2, 1).copy()

    def residuals(self, poses=None) -> np.ndarray:
        """Whitened residuals ``U e`` ``[M, D]`` at ``poses`` (default: the graph's), computed in torch."""
        import torch

        p = self.poses if poses is None else _poses7(poses, "poses")
        p, z = torch.as_tensor(p), torch.as_tensor(self.measurements)
        if self.planar:
            from .posegraph_torch import edge_residuals2d as residual_fn
        else:
            from .posegraph_torch import edge_residuals as residual_fn

            p, z = _unit_quat7(p), _unit_quat7(z)
        r, _, _ = residual_fn(p, torch.as_tensor(self.edge_i), torch.as_tensor(self.edge_j), z,
                              torch.as_tensor(self.sqrt_information()))
        return r.numpy()

    def cost(self, poses=None, robust: str | None = None, robust_scale: float = 1.0) -> float:
        """``0.5 * sum rho(|U e|^2)`` at ``poses`` (default: the graph's); see the module docstring."""
        import torch

        from .posegraph_torch import robust_rho

        _check_robust(robust, robust_scale)
        with np.errstate(over="ignore"):  # an overflow gives inf, which optimize() reports as a failure
            s = torch.as_tensor((self.residuals(poses) ** 2).sum(-1))
        rho, _ = robust_rho(s, robust, robust_scale)
        rho = torch.where(torch.as_tensor(self.kinds == 1), rho, s)
        return 0.5 * float(rho.sum())


def _check_values(what: str, name: str, a: np.ndarray) -> None:
    """Rows of ``a [K, W]`` must be finite and within ``MAX_MAGNITUDE`` (squares stay finite)."""
    finite = np.all(np.isfinite(a), axis=1)
    if not np.all(finite):
        bad = np.flatnonzero(~finite)
        raise ValueError(f"pose graph: {what} {int(bad[0])} has a NaN/inf {name} ({bad.size} such {what}s)")
    big = np.abs(a).max(axis=1, initial=0.0) > MAX_MAGNITUDE
    if np.any(big):
        k = int(np.argmax(big))
        raise ValueError(f"pose graph: {what} {k} has a {name} entry of magnitude {np.abs(a[k]).max():.3e}, "
                         f"above {MAX_MAGNITUDE:.0e} ({int(big.sum())} such {what}s)")


def _components(n: int, edge_i: np.ndarray, edge_j: np.ndarray) -> np.ndarray:
    """Connected-component label ``[N]`` (a representative node) of every node, by union-find.

    Plain Python rather than scipy.sparse.csgraph: importing scipy costs more than this on the SLAM's small
    graphs, and a pass over the edges stays fast on benchmark-sized ones.
    """
    parent = list(range(n))

    def root(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a, b in zip(edge_i.tolist(), edge_j.tolist()):
        ra, rb = root(a), root(b)
        if ra != rb:
            parent[ra] = rb
    return np.array([root(a) for a in range(n)], dtype=np.int64)


def _c2w(poses: np.ndarray) -> np.ndarray:
    """``[N, 4, 4]`` matrices of ``[N, 7]`` or planar ``[N, 3]`` poses."""
    from ..geometry.se3 import pose_from_tq

    if poses.shape[1] == 3:
        out = np.tile(np.eye(4), (poses.shape[0], 1, 1))
        c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = c, -s, s, c
        out[:, :2, 3] = poses[:, :2]
        return out
    return pose_from_tq(poses[:, :3], poses[:, 3:])


def _unit_quat7(p):
    """``[K, 7]`` torch poses with unit quaternions (the graph is validated: no zero quaternion)."""
    import torch

    from ..geometry.lie import quat_normalize

    return torch.cat([p[:, :3], quat_normalize(p[:, 3:])], 1)


def _kind_code(k, n: int) -> int:
    if isinstance(k, str):
        if k not in KINDS:
            raise ValueError(f"kinds[{n}]: unknown edge kind {k!r} (odometry, loop)")
        return KINDS.index(k)
    if int(k) not in (0, 1):
        raise ValueError(f"kinds[{n}]: unknown edge kind {k!r} (0 odometry, 1 loop)")
    return int(k)


def _check_robust(robust, scale) -> None:
    if robust is not None and robust not in ROBUST:
        raise ValueError(f"robust: unknown loss {robust!r} (None, {', '.join(ROBUST)})")
    if robust is not None and not scale > 0:
        raise ValueError(f"robust_scale must be > 0, got {scale}")


@dataclass
class SolverOptions:
    """Settings shared by the backends (each uses what applies to it).

    Attributes:
        function_tolerance, gradient_tolerance, parameter_tolerance: stopping rules, Ceres' meanings and
            defaults except ``function_tolerance`` (Ceres: 1e-6), lowered so that flat directions are solved:
            at 1e-6 parking-garage stopped 0.2 m RMS short of the minimum that GTSAM and torch reach.
        threads: Ceres threads (None: ``os.cpu_count()``).
        jacobian: Ceres residual Jacobians, ``"analytic"`` (faster, see benchmarks/history/posegraph.md) or ``"autodiff"``.
        sparse_library: Ceres sparse Cholesky, ``"auto"`` (SuiteSparse, else Eigen), ``"suitesparse"``, ``"eigen"``.
        strategy: Ceres' trust-region strategy, ``"levenberg_marquardt"`` or ``"dogleg"``.
        initial_trust_region_radius: Ceres' first radius (the torch backend starts at damping 1 / radius).
            Ceres' default 1e4 damps the first steps heavily; 1e11 starts near Gauss-Newton, as GTSAM's LM
            does (its initial lambda 1e-5), and takes 2-15x fewer iterations on the standard graphs (1e12 was
            as fast on the 3-D ones but 5x slower on MIT). A far-off start may then settle in a worse minimum
            (torus3D: 26375 vs 22556 at 1e4, benchmarks/history/posegraph.md): pass 1e4 for such graphs.
        extrapolated_stop: Ceres also stops after an accepted step once the next decrease, extrapolated from
            the last two (``d_k^2 / d_(k-1)``), is below ``function_tolerance * cost``. Ceres' own test needs a
            candidate step it then discards, one linear solve per run (sphere2500: 7 solves instead of 6, at
            the same final cost; see ``csrc/posegraph/posegraph.h``). The torch backend tests accepted steps.
        initialization: start of the solve. ``"chordal"``: the free nodes' poses are replaced by the chordal
            estimate (rotations, then translations, by sparse linear least squares; ``slc2.ops.posegraph_init``)
            before Levenberg-Marquardt, which then needs fewer iterations and often reaches a lower minimum
            (sphere2500 6 -> 3 iterations; MIT and torus3D far lower costs; benchmarks/history/posegraph.md).
            ``"none"``: start from the graph's poses. ``"auto"`` (default): chordal, except when a robust loss is
            set and the graph has loop edges: a linear solve cannot down-weight a wrong loop edge, so such graphs
            (the SLAM's loop closing) start from their current estimate.
        pypose_max_memory_mb: refuse the pypose backend when its dense Jacobian would need more.
        verbose: per-iteration progress and solver messages on stderr.
    """

    function_tolerance: float = 1e-9
    gradient_tolerance: float = 1e-10
    parameter_tolerance: float = 1e-8
    threads: int | None = None
    jacobian: str = "analytic"
    sparse_library: str = "auto"
    strategy: str = "levenberg_marquardt"
    initial_trust_region_radius: float = 1e11
    extrapolated_stop: bool = True
    initialization: str = "auto"
    pypose_max_memory_mb: float = 2048.0
    verbose: bool = False


@dataclass
class PoseGraphResult:
    """What :func:`optimize` returns. ``poses [N, 7]`` (``[N, 3]``); costs as in the module docstring;
    ``iterations`` the trust-region steps taken (accepted or rejected), ``termination`` Ceres' kind of stop
    (``CONVERGENCE``, ``NO_CONVERGENCE`` at ``max_iters``, ``FAILURE``) and ``message`` its reason; ``seconds`` is
    the wall-clock time of :func:`optimize` (validation and set-up included), ``solver_seconds`` the
    backend's own time (Ceres' ``total_time_in_seconds``; the LM loop for torch / pypose); ``initialization``
    the start used (``"chordal"`` or ``"none"``, :attr:`SolverOptions.initialization`); ``initial_cost`` is
    always the cost of the poses given."""

    poses: np.ndarray
    initial_cost: float
    final_cost: float
    iterations: int
    seconds: float
    termination: str
    backend: str
    message: str = ""
    solver_seconds: float = 0.0
    initialization: str = "none"

    @property
    def converged(self) -> bool:
        return self.termination == "CONVERGENCE"

    def c2w(self) -> np.ndarray:
        """Optimised poses ``[N, 4, 4]``."""
        return _c2w(self.poses)

    def summary(self) -> dict:
        return {
            "backend": self.backend,
            "initial_cost": self.initial_cost,
            "final_cost": self.final_cost,
            "iterations": self.iterations,
            "seconds": self.seconds,
            "termination": self.termination,
            "message": self.message,
            "initialization": self.initialization,
        }


def optimize(
    graph: PoseGraph,
    backend: str | None = None,
    max_iters: int = 100,
    fixed=None,
    robust: str | None = None,
    robust_scale: float = 1.0,
    options: SolverOptions | None = None,
) -> PoseGraphResult:
    """Levenberg-Marquardt on ``graph``; the graph itself is not modified.

    Args:
        graph: the pose graph (validated here).
        backend: ``None`` / ``"auto"`` (ceres where built, else torch), ``"ceres"``, ``"torch"``, ``"pypose"``.
        max_iters: most LM iterations (0 returns the start: the chordal estimate where
            ``options.initialization`` resolves to ``"chordal"``).
        fixed: node indices held constant; None: ``graph.fixed`` or else the first node.
        robust: ``None``, ``"huber"`` or ``"cauchy"``: robust loss on loop edges.
        robust_scale: the loss's scale in whitened residual units.
        options: tolerances and backend settings (:class:`SolverOptions`).

    Returns:
        :class:`PoseGraphResult` with the optimised poses ``[N, 7]``.
    """
    opts = options or SolverOptions()
    name = _backend.resolve("posegraph", backend)
    if int(max_iters) < 0:
        raise ValueError(f"max_iters must be >= 0, got {max_iters}")
    if not (np.isfinite(opts.initial_trust_region_radius) and opts.initial_trust_region_radius > 0):
        raise ValueError(f"initial_trust_region_radius must be finite and > 0, got {opts.initial_trust_region_radius}")
    _check_robust(robust, robust_scale)
    init = resolve_initialization(opts.initialization, graph, robust)
    fixed_t = graph.default_fixed() if fixed is None else tuple(int(f) for f in fixed)
    graph.validate(fixed_t)
    t0 = time.perf_counter()
    if name == "ceres":
        res = _solve_ceres(graph, fixed_t, int(max_iters), robust, robust_scale, opts, init)
    else:
        start, cost0 = graph, None
        if init == "chordal" and graph.num_edges:
            from .posegraph_init import chordal_initialization

            cost0 = graph.cost(robust=robust, robust_scale=robust_scale)
            _check_finite_cost(name, "initial cost", cost0)
            start = graph.with_poses(chordal_initialization(graph.poses, graph.edge_i, graph.edge_j,
                                                            graph.measurements, graph.information,
                                                            np.asarray(fixed_t, np.int64)))
        solve = _solve_torch if name == "torch" else _solve_pypose
        res = solve(start, fixed_t, int(max_iters), robust, robust_scale, opts)
        if cost0 is not None:  # initial_cost is the cost of the poses given, in every backend
            res.initial_cost = cost0
    res.initialization = init
    res.solver_seconds = res.seconds
    res.seconds = time.perf_counter() - t0
    # An overflowing cost (huge information times a large error) leaves no usable solution: fail loudly
    # rather than hand back poses and a cost that is not valid JSON.
    for label, value in (("initial cost", res.initial_cost), ("final cost", res.final_cost)):
        _check_finite_cost(name, label, value)
    if not np.all(np.isfinite(res.poses)):
        raise RuntimeError(f"{name} pose-graph solve failed: non-finite poses")
    return res


def _check_finite_cost(backend: str, label: str, value: float) -> None:
    if not np.isfinite(value):
        raise RuntimeError(f"{backend} pose-graph solve failed: the {label} is {value} (overflow: information "
                           f"entries or errors too large for float64)")


INITIALIZATIONS = ("auto", "chordal", "none")


def resolve_initialization(kind: str, graph: PoseGraph, robust: str | None) -> str:
    """``"chordal"`` or ``"none"`` for :attr:`SolverOptions.initialization` ``kind`` on ``graph``."""
    if kind not in INITIALIZATIONS:
        raise ValueError(f"initialization must be one of {', '.join(INITIALIZATIONS)}, got {kind!r}")
    if kind != "auto":
        return kind
    return "none" if robust and bool(np.any(graph.kinds == 1)) else "chordal"


def _solve_ceres(graph, fixed, max_iters, robust, robust_scale, opts, init="none") -> PoseGraphResult:
    nat = _backend.native_module()
    threads = opts.threads or os.cpu_count() or 1
    poses, s = nat.posegraph_solve(
        np.ascontiguousarray(graph.poses), np.ascontiguousarray(graph.edge_i), np.ascontiguousarray(graph.edge_j),
        np.ascontiguousarray(graph.measurements), np.ascontiguousarray(graph.information),
        np.ascontiguousarray(graph.kinds), np.asarray(fixed, dtype=np.int64),
        max_iterations=max_iters, num_threads=int(threads), robust=robust or "none", robust_scale=float(robust_scale),
        jacobian=opts.jacobian, sparse_library=opts.sparse_library,
        function_tolerance=opts.function_tolerance, gradient_tolerance=opts.gradient_tolerance,
        parameter_tolerance=opts.parameter_tolerance, strategy=opts.strategy,
        initial_trust_region_radius=float(opts.initial_trust_region_radius),
        extrapolated_stop=bool(opts.extrapolated_stop), verbose=opts.verbose, initialization=init,
    )
    if not s["usable"]:
        # Ceres hands back its last iterate even on FAILURE; those poses must not reach a map or a file.
        raise RuntimeError(f"ceres pose-graph solve failed ({s['termination']}): {s['message']}")
    return PoseGraphResult(poses, s["initial_cost"], s["final_cost"], s["iterations"], s["seconds"],
                           s["termination"], "ceres", s["message"])


def _solve_torch(graph, fixed, max_iters, robust, robust_scale, opts) -> PoseGraphResult:
    from .posegraph_torch import LMOptions, solve_lm

    lm = LMOptions(max_iters=max_iters, function_tolerance=opts.function_tolerance,
                   gradient_tolerance=opts.gradient_tolerance, parameter_tolerance=opts.parameter_tolerance,
                   initial_lambda=1.0 / float(opts.initial_trust_region_radius),
                   robust=robust, robust_scale=robust_scale, verbose=opts.verbose)
    r = solve_lm(graph.poses, graph.edge_i, graph.edge_j, graph.measurements, graph.sqrt_information(),
                 graph.kinds == 1, np.asarray(fixed, dtype=np.int64), lm)
    return PoseGraphResult(r.poses, r.initial_cost, r.final_cost, r.iterations, r.seconds, r.termination,
                           "torch", r.message)


def pypose_memory_mb(num_nodes: int, num_edges: int, num_fixed: int = 1, planar: bool = False) -> float:
    """Estimated peak memory of the pypose backend (dense ``[6M, 7F]`` Jacobian built by a vectorised
    reverse pass over ``6M`` outputs, whose per-edge intermediates are ``[6M, M, 7]``; ``[3M, 3F]`` and
    ``[3M, M, 3]`` for a planar graph)."""
    d, w = (3, 3) if planar else (6, 7)
    rows = d * num_edges
    cols = w * max(num_nodes - num_fixed, 1)
    return 8.0 * rows * (cols + 16 * num_edges) / 2**20


def _make_pypose_lm(pp, model, kernels, correctors, use_kernel):
    return pp.optim.LM(
        model,
        solver=pp.optim.solver.Cholesky(),
        strategy=pp.optim.strategy.TrustRegion(),
        kernel=kernels if use_kernel else None,
        corrector=correctors if use_kernel else None,
        vectorize=True,
    )


def _solve_pypose(graph, fixed, max_iters, robust, robust_scale, opts) -> PoseGraphResult:
    with warnings.catch_warnings():
        # PyPose 0.9 uses torch.jit.script, deprecated in torch 2.13: not the caller's concern.
        warnings.simplefilter("ignore", DeprecationWarning)
        return _solve_pypose_impl(graph, fixed, max_iters, robust, robust_scale, opts)


def _solve_pypose_impl(graph, fixed, max_iters, robust, robust_scale, opts) -> PoseGraphResult:
    import pypose as pp
    import torch

    from ..geometry.lie import log_to_quat_error

    need = pypose_memory_mb(graph.num_nodes, graph.num_edges, len(fixed), graph.planar)
    if need > opts.pypose_max_memory_mb:
        raise ValueError(
            f"backend 'pypose' builds a dense Jacobian: this graph ({graph.num_nodes} nodes, {graph.num_edges} "
            f"edges) needs about {need:.0f} MB, above the limit of {opts.pypose_max_memory_mb:.0f} MB "
            f"(`slc2 pgo --pypose-max-memory-mb`, SolverOptions.pypose_max_memory_mb); use backend 'ceres' "
            f"or 'torch', or raise the limit"
        )
    t0 = time.perf_counter()
    if graph.num_edges == 0 or len(set(fixed)) == graph.num_nodes:
        c = graph.cost(robust=robust, robust_scale=robust_scale) if graph.num_edges else 0.0
        return PoseGraphResult(graph.poses.copy(), c, c, 0, 0.0, "CONVERGENCE", "pypose", "nothing to optimise")
    f64 = torch.float64
    n = graph.num_nodes
    p = torch.as_tensor(graph.poses, dtype=f64)
    if not graph.planar:
        p = _unit_quat7(p)
    fixed_idx = np.asarray(sorted(set(fixed)), dtype=np.int64)
    free_idx = np.setdiff1d(np.arange(n), fixed_idx)
    # Position of each node in cat([free, fixed]).
    where = np.empty(n, dtype=np.int64)
    where[free_idx] = np.arange(free_idx.size)
    where[fixed_idx] = free_idx.size + np.arange(fixed_idx.size)
    z = torch.as_tensor(graph.measurements, dtype=f64)
    u = torch.as_tensor(graph.sqrt_information(), dtype=f64)
    ii = torch.as_tensor(where[graph.edge_i])
    jj = torch.as_tensor(where[graph.edge_j])
    groups = [torch.as_tensor(np.flatnonzero(graph.kinds == k)) for k in (0, 1)]
    groups = [(k, g) for k, g in enumerate(groups) if g.numel()]

    if graph.planar:
        from .posegraph_torch import edge_residuals2d

        # PyPose has no SE(2) group: (x, y, theta) is a plain parameter, updated additively (the residual
        # wraps the angle), the parameterisation of the other planar backends.
        def residuals(nodes):
            return edge_residuals2d(nodes, ii, jj, z, u)[0]

        def parameter(x):
            return torch.nn.Parameter(x)

        def group(x):
            return x
    else:
        z = pp.SE3(_unit_quat7(z))

        def residuals(nodes):
            err = (z.Inv() @ nodes[ii].Inv() @ nodes[jj]).Log().tensor()
            return (u @ log_to_quat_error(err)[:, :, None])[:, :, 0]

        def parameter(x):
            return pp.Parameter(pp.SE3(x))

        group = pp.SE3

    class Graph(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.nodes = parameter(p[free_idx].clone())
            self.register_buffer("anchor", p[fixed_idx].clone())

        def forward(self, _input):
            r = residuals(torch.cat([self.nodes, group(self.anchor)], 0))
            return tuple(r[g] for _, g in groups)

    model = Graph()
    kernels, correctors = [], []
    for k, _ in groups:
        if k == 1 and robust is not None:
            kern = (pp.optim.kernel.Huber if robust == "huber" else pp.optim.kernel.Cauchy)(robust_scale)
            kernels.append(kern)
            correctors.append(pp.optim.corrector.FastTriggs(kern))
        else:
            kernels.append(None)
            correctors.append(None)
    use_kernel = any(k is not None for k in kernels)
    optimizer = _make_pypose_lm(pp, model, kernels, correctors, use_kernel)

    def current() -> np.ndarray:
        out = p.clone()
        nodes = model.nodes.detach()
        out[free_idx] = nodes if graph.planar else nodes.tensor()
        return out.numpy()

    best = current()
    initial_cost = graph.cost(best, robust, robust_scale)
    if not np.isfinite(initial_cost):
        return PoseGraphResult(best, initial_cost, initial_cost, 0, time.perf_counter() - t0, "FAILURE", "pypose",
                               "non-finite initial cost")
    cost, it = initial_cost, 0
    termination, message = "NO_CONVERGENCE", "maximum number of iterations reached"
    dummy = torch.zeros(1, dtype=f64)
    while it < max_iters:
        it += 1
        optimizer.step(input=dummy)
        now = current()
        new_cost = graph.cost(now, robust, robust_scale)
        decrease = cost - new_cost
        # PyPose accepts a worse step after 16 rejections; keep the best poses seen.
        if decrease > 0:
            best, cost = now, new_cost
        if decrease <= opts.function_tolerance * max(cost, 1e-300):
            termination, message = "CONVERGENCE", "function tolerance reached"
            break
    return PoseGraphResult(best, initial_cost, cost, it, time.perf_counter() - t0, termination, "pypose",
                           message)
