"""g2o pose-graph files: ``VERTEX_SE3:QUAT``, ``EDGE_SE3:QUAT``, their planar ``VERTEX_SE2`` / ``EDGE_SE2``,
and ``FIX`` (R. Kuemmerle et al., "g2o: A general framework for graph optimization", ICRA 2011).

Lines::

    VERTEX_SE3:QUAT id x y z qx qy qz qw
    EDGE_SE3:QUAT i j x y z qx qy qz qw  I11 I12 ... I16  I22 ... I26  ...  I66   (21 upper-triangular entries,
                                                                                 translation block first)
    VERTEX_SE2 id x y theta
    EDGE_SE2 i j dx dy dtheta  I11 I12 I13 I22 I23 I33
    FIX id [id ...]

A file is either 3-D or 2-D (mixing is an error). A 2-D file may list only edges (no ``VERTEX_SE2`` line, as
some public benchmarks do): the nodes are then the edges' ids, posed by chaining the odometry edges between
consecutive ids from the first at the origin (``G2OGraph.chained`` tells the caller, which says so).

This module only parses and writes arrays (:class:`G2OGraph`); ``slc2.ops.posegraph.PoseGraph.from_g2o``
builds an optimisable graph from them (data sits below ops in the layers). A malformed line raises :class:`G2OFormatError` naming the file and line. Lines with any other tag
are never skipped silently: by default they raise one error listing every unknown tag with its first line;
``unknown="warn"`` reads the known lines and emits one warning listing them instead.
"""

from __future__ import annotations

import os
import warnings
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._atomic import atomic_write

VERTEX = "VERTEX_SE3:QUAT"
EDGE = "EDGE_SE3:QUAT"
VERTEX2 = "VERTEX_SE2"
EDGE2 = "EDGE_SE2"
FIX = "FIX"

_TRIU = np.triu_indices(6)
_TRIU2 = np.triu_indices(3)
# tag -> (dimension, values of a vertex, values of an edge measurement, information size)
_KIND = {VERTEX: (3, 7, 7, 6), EDGE: (3, 7, 7, 6), VERTEX2: (2, 3, 3, 3), EDGE2: (2, 3, 3, 3)}


class G2OFormatError(ValueError):
    """A g2o file that cannot be read; the message names the file and (where known) the line."""


@dataclass
class G2OGraph:
    """The arrays of a g2o file; nodes are in increasing id order.

    Attributes:
        poses: ``[N, 7]`` (t, quat xyzw), or ``[N, 3]`` (x, y, theta) for a 2-D file. node_ids: ``[N]`` the
            file's vertex ids.
        edge_i, edge_j: ``[M]`` node *indices* (into ``poses``). measurements: ``[M, 7]`` / ``[M, 3]``.
        information: ``[M, 6, 6]`` / ``[M, 3, 3]`` symmetric. fixed: indices of ``FIX``-ed nodes.
        chained: the file had no vertex lines; ``poses`` were chained along the consecutive-id edges.
    """

    poses: np.ndarray
    edge_i: np.ndarray
    edge_j: np.ndarray
    measurements: np.ndarray
    information: np.ndarray
    fixed: tuple[int, ...] = ()
    node_ids: np.ndarray = field(default=None)  # type: ignore[assignment]
    chained: bool = False

    def __post_init__(self):
        if self.node_ids is None:
            self.node_ids = np.arange(len(self.poses), dtype=np.int64)

    @property
    def num_nodes(self) -> int:
        return int(self.poses.shape[0])

    @property
    def num_edges(self) -> int:
        return int(self.edge_i.shape[0])


def read_g2o(path: str | os.PathLike, unknown: str = "error") -> G2OGraph:
    """Read a 3-D or 2-D g2o pose graph.

    Args:
        path: the ``.g2o`` file.
        unknown: ``"error"`` (default) raises on lines with unknown tags, ``"warn"`` warns once and reads on.

    Returns:
        a :class:`G2OGraph` (nodes in increasing id order; ``fixed`` the indices of ``FIX``-ed vertices).
    """
    if unknown not in ("error", "warn"):
        raise ValueError(f"read_g2o: unknown must be 'error' or 'warn', got {unknown!r}")
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"g2o file not found: {path}")
    vertices: dict[int, tuple[int, list[float]]] = {}
    edges: list[tuple[int, int, int, list[float], list[float]]] = []
    fixed_ids: list[tuple[int, int]] = []
    unknown_tags: OrderedDict[str, list[int]] = OrderedDict()
    dim: list[tuple[int, int, str]] = []  # (dimension, line, tag) of the first pose line

    def fail(lineno: int, msg: str) -> G2OFormatError:
        return G2OFormatError(f"{path}:{lineno}: {msg}")

    def numbers(lineno, tok, tag, conv=float):
        try:
            vals = [conv(t) for t in tok]
        except ValueError as exc:
            raise fail(lineno, f"{tag}: {exc}") from None
        if conv is float and not np.all(np.isfinite(vals)):
            raise fail(lineno, f"{tag}: non-finite number")
        return vals

    with open(path, "rb") as fh:
        for lineno, raw in enumerate(fh, start=1):
            # Decoded per line so that a binary or mis-encoded file is reported with its line number.
            try:
                line = raw.decode("utf-8")
            except UnicodeDecodeError as exc:
                raise fail(lineno, f"not UTF-8 text ({exc.reason} at byte {exc.start} of the line)") from None
            tok = line.split()
            if not tok or tok[0].startswith("#"):
                continue
            tag = tok[0]
            if tag in _KIND:
                d, nv, nz, ni = _KIND[tag]
                if not dim:
                    dim.append((d, lineno, tag))
                elif dim[0][0] != d:
                    raise fail(lineno, f"{tag} in a {dim[0][0]}-D file (line {dim[0][1]} is {dim[0][2]}): "
                                       "2-D and 3-D lines cannot be mixed")
            if tag in (VERTEX, VERTEX2):
                if len(tok) != 2 + nv:
                    raise fail(lineno, f"{tag} needs an id and {nv} numbers, got {len(tok) - 1} fields")
                (vid,) = numbers(lineno, tok[1:2], tag, int)
                if vid in vertices:
                    raise fail(lineno, f"{tag}: vertex {vid} defined twice (first on line {vertices[vid][0]})")
                pose = numbers(lineno, tok[2:], tag)
                if d == 3 and np.linalg.norm(pose[3:]) < 1e-12:
                    raise fail(lineno, f"{tag}: vertex {vid} has a zero quaternion")
                vertices[vid] = (lineno, pose)
            elif tag in (EDGE, EDGE2):
                ntri = ni * (ni + 1) // 2
                if len(tok) != 3 + nz + ntri:
                    raise fail(lineno, f"{tag} needs 2 ids, {nz} numbers and {ntri} information entries, "
                                       f"got {len(tok) - 1} fields")
                i, j = numbers(lineno, tok[1:3], tag, int)
                meas = numbers(lineno, tok[3:3 + nz], tag)
                if d == 3 and np.linalg.norm(meas[3:]) < 1e-12:
                    raise fail(lineno, f"{tag}: edge {i} -> {j} has a zero quaternion")
                edges.append((lineno, i, j, meas, numbers(lineno, tok[3 + nz:], tag)))
            elif tag == FIX:
                if len(tok) < 2:
                    raise fail(lineno, "FIX needs at least one vertex id")
                fixed_ids += [(lineno, v) for v in numbers(lineno, tok[1:], FIX, int)]
            else:
                unknown_tags.setdefault(tag, []).append(lineno)

    if unknown_tags:
        listing = ", ".join(f"{t} ({len(ls)} lines, first line {ls[0]})" for t, ls in unknown_tags.items())
        msg = f"{path}: unsupported g2o tags: {listing} (supported: {VERTEX}, {EDGE}, {VERTEX2}, {EDGE2}, {FIX})"
        if unknown == "error":
            raise G2OFormatError(msg)
        warnings.warn(msg + "; those lines were not read", RuntimeWarning, stacklevel=2)
    planar = bool(dim) and dim[0][0] == 2
    chained = False
    if not vertices:
        if not (planar and edges):
            raise G2OFormatError(f"{path}: no {VERTEX} or {VERTEX2} lines")
        chained = True
    vtag, etag = (VERTEX2, EDGE2) if planar else (VERTEX, EDGE)
    ids = np.array(sorted(vertices) if not chained else sorted({v for e in edges for v in e[1:3]}), dtype=np.int64)
    index = {int(v): k for k, v in enumerate(ids)}
    m = len(edges)
    w, ni = (3, 3) if planar else (7, 6)
    triu = _TRIU2 if planar else _TRIU
    ei = np.empty(m, dtype=np.int64)
    ej = np.empty(m, dtype=np.int64)
    meas = np.empty((m, w))
    info = np.zeros((m, ni, ni))
    for k, (lineno, i, j, z, upper) in enumerate(edges):
        for v in (i, j):
            if v not in index:
                raise fail(lineno, f"{etag}: vertex {v} is not defined by any {vtag} line")
        ei[k], ej[k] = index[i], index[j]
        meas[k] = z
        info[k][triu] = upper
        info[k] = info[k] + np.triu(info[k], 1).T
    if chained:
        poses = _chain_se2(path, ids, ei, ej, meas, [e[0] for e in edges])
    else:
        poses = np.array([vertices[int(v)][1] for v in ids], dtype=np.float64)
    fixed = []
    for lineno, v in fixed_ids:
        if v not in index:
            raise fail(lineno, f"FIX: vertex {v} is not defined by any {vtag} line")
        fixed.append(index[v])
    return G2OGraph(poses, ei, ej, meas, info, fixed=tuple(sorted(set(fixed))), node_ids=ids, chained=chained)


def _chain_se2(path, ids, ei, ej, meas, lines) -> np.ndarray:
    """Initial poses ``[N, 3]`` of an edges-only 2-D file: node 0 at the origin, each next one composed with
    the edge from its predecessor in id order (or the inverse of the edge back to it)."""
    n = ids.size
    step: dict[int, np.ndarray] = {}
    for k in range(ei.size):
        a, b = int(ei[k]), int(ej[k])
        if b == a + 1 and ids[b] == ids[a] + 1:
            step.setdefault(a, meas[k])
        elif a == b + 1 and ids[a] == ids[b] + 1 and b not in step:
            x, y, t = meas[k]
            c, s = np.cos(t), np.sin(t)
            step[b] = np.array([-(c * x + s * y), s * x - c * y, -t])  # the inverse pose
    poses = np.zeros((n, 3))
    for a in range(n - 1):
        if a not in step:
            raise G2OFormatError(
                f"{path}: no {VERTEX2} lines and no {EDGE2} between consecutive ids {int(ids[a])} and "
                f"{int(ids[a + 1])} to chain initial poses along (line {lines[0]} is the first edge)"
            )
        x, y, t = poses[a]
        dx, dy, dt = step[a]
        c, s = np.cos(t), np.sin(t)
        poses[a + 1] = [x + c * dx - s * dy, y + s * dx + c * dy, t + dt]
    return poses


def _fmt(v: float) -> str:
    return repr(float(v))  # shortest string that reads back to the same double


def write_g2o(graph, path: str | os.PathLike, fixed: bool = True) -> None:
    """Write a graph as g2o (2-D tags for ``[N, 3]`` poses); atomic (temp file + rename).

    Args:
        graph: a :class:`G2OGraph` or anything with its attributes (e.g. ``slc2.ops.posegraph.PoseGraph``).
        path: the output file.
        fixed: write a ``FIX`` line for ``graph.fixed`` (when non-empty).
    """
    path = Path(path)
    ids = graph.node_ids
    planar = graph.poses.shape[1] == 3
    vtag, etag, triu = (VERTEX2, EDGE2, _TRIU2) if planar else (VERTEX, EDGE, _TRIU)
    lines = []
    for k in range(graph.num_nodes):
        lines.append(" ".join([vtag, str(int(ids[k]))] + [_fmt(v) for v in graph.poses[k]]))
    for k in range(graph.num_edges):
        upper = graph.information[k][triu]
        lines.append(
            " ".join(
                [etag, str(int(ids[graph.edge_i[k]])), str(int(ids[graph.edge_j[k]]))]
                + [_fmt(v) for v in graph.measurements[k]]
                + [_fmt(v) for v in upper]
            )
        )
    if fixed and graph.fixed:
        lines.append(" ".join([FIX] + [str(int(ids[f])) for f in graph.fixed]))
    atomic_write(path, "\n".join(lines) + "\n")
