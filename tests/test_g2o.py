"""g2o reading and writing: round trip, FIX, malformed lines and unknown tags, 2-D files."""

from __future__ import annotations

import numpy as np
import pytest

from slc2.data.g2o import G2OFormatError, G2OGraph, read_g2o, write_g2o
from slc2.ops.posegraph import PoseGraph

V = "VERTEX_SE3:QUAT"
E = "EDGE_SE3:QUAT"
INFO = " ".join(["10 0 0 0 0 0", "10 0 0 0 0", "10 0 0 0", "40 0 0", "40 0", "40"])


def _random_graph(seed=0, n=7):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    poses = np.concatenate([rng.normal(size=(n, 3)) * 5, q / np.linalg.norm(q, axis=1, keepdims=True)], 1)
    pairs = np.array([(k, k + 1) for k in range(n - 1)] + [(n - 1, 0), (2, 5)])
    m = len(pairs)
    qm = rng.normal(size=(m, 4))
    meas = np.concatenate([rng.normal(size=(m, 3)), qm / np.linalg.norm(qm, axis=1, keepdims=True)], 1)
    a = rng.normal(size=(m, 6, 6))
    info = np.einsum("mij,mkj->mik", a, a) + 3 * np.eye(6)
    return PoseGraph(poses, pairs[:, 0], pairs[:, 1], meas, info, np.where(np.abs(pairs[:, 0] - pairs[:, 1]) == 1, 0, 1),
                     fixed=(0, 3), node_ids=np.arange(n) * 10 + 100)


def test_round_trip_is_exact(tmp_path):
    g = _random_graph()
    path = tmp_path / "g.g2o"
    write_g2o(g, path)
    back = read_g2o(path)
    np.testing.assert_array_equal(back.poses, g.poses)
    np.testing.assert_array_equal(back.measurements, g.measurements)
    np.testing.assert_array_equal(back.information, g.information)
    np.testing.assert_array_equal(back.edge_i, g.edge_i)
    np.testing.assert_array_equal(back.edge_j, g.edge_j)
    np.testing.assert_array_equal(back.node_ids, g.node_ids)
    assert back.fixed == (0, 3)
    pg = PoseGraph.from_g2o(path)
    np.testing.assert_array_equal(pg.kinds, g.kinds)  # consecutive ids (100, 110, ...) are odometry by index
    assert pg.fixed == (0, 3)
    # Writing again gives the same bytes; no temp files are left behind.
    write_g2o(back, tmp_path / "h.g2o")
    assert (tmp_path / "h.g2o").read_bytes() == path.read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g.g2o", "h.g2o"]
    assert path.stat().st_mode & 0o777 == 0o644  # not the private mode of the temp file


def test_information_layout_translation_first(tmp_path):
    path = tmp_path / "one.g2o"
    upper = " ".join(str(v) for v in range(1, 22))
    path.write_text(f"{V} 0 0 0 0 0 0 0 1\n{V} 1 1 0 0 0 0 0 1\n{E} 0 1 1 0 0 0 0 0 1 {upper}\n")
    g = read_g2o(path)
    info = g.information[0]
    np.testing.assert_array_equal(info, info.T)
    assert info[0, 0] == 1 and info[0, 5] == 6 and info[1, 1] == 7 and info[5, 5] == 21 and info[5, 0] == 6


def test_reads_the_benchmark_graph(posegraph_dir):
    g = read_g2o(posegraph_dir / "tinyGrid3D.g2o")
    assert isinstance(g, G2OGraph) and (g.num_nodes, g.num_edges) == (9, 11)
    assert np.allclose(np.linalg.norm(g.poses[:, 3:], axis=1), 1, atol=1e-6)


@pytest.mark.parametrize(
    "line, match",
    [
        (f"{V} 5 1 2 3", "VERTEX_SE3:QUAT needs an id and 7 numbers, got 4 fields"),
        (f"{V} x 0 0 0 0 0 0 1", "invalid literal"),
        (f"{V} 0 0 0 0 0 0 0 1", "vertex 0 defined twice \\(first on line 1\\)"),
        (f"{V} 7 0 0 0 0 0 0 0", "zero quaternion"),
        (f"{V} 7 0 nan 0 0 0 0 1", "non-finite"),
        (f"{E} 0 1 1 0 0 0 0 0 1 1 2 3", "needs 2 ids, 7 numbers and 21 information entries"),
        (f"{E} 0 9 1 0 0 0 0 0 1 {INFO}", "vertex 9 is not defined"),
        (f"{E} 0 1 1 0 0 0 0 0 1.x {INFO}", "could not convert"),
        ("FIX", "FIX needs at least one vertex id"),
        ("FIX 42", "FIX: vertex 42 is not defined"),
    ],
)
def test_malformed_lines_name_file_and_line(tmp_path, line, match):
    path = tmp_path / "bad.g2o"
    path.write_text(f"{V} 0 0 0 0 0 0 0 1\n{V} 1 1 0 0 0 0 0 1\n# a comment\n\n{line}\n")
    with pytest.raises(G2OFormatError, match=match) as info:
        read_g2o(path)
    assert f"{path}:5:" in str(info.value)


def test_binary_line_names_file_and_line(tmp_path):
    path = tmp_path / "binary.g2o"
    path.write_bytes(f"{V} 0 0 0 0 0 0 0 1\n{V} 1 1 0 0 0 0 0 1\n".encode() + b"\xff\xfe\x00junk\n")
    with pytest.raises(G2OFormatError, match="not UTF-8 text") as info:
        read_g2o(path)
    assert f"{path}:3:" in str(info.value)


def test_unknown_tags_are_reported_never_skipped(tmp_path):
    path = tmp_path / "mixed.g2o"
    path.write_text(
        f"{V} 0 0 0 0 0 0 0 1\nVERTEX_XY 3 0 0\n{V} 1 1 0 0 0 0 0 1\nEDGE_SE3_PRIOR 0 1 0 0 0 0 0 1\n"
        f"{E} 0 1 1 0 0 0 0 0 1 {INFO}\nVERTEX_XY 4 0 0\n"
    )
    with pytest.raises(G2OFormatError, match=r"unsupported g2o tags: VERTEX_XY \(2 lines, first line 2\), "
                                             r"EDGE_SE3_PRIOR \(1 lines, first line 4\)"):
        read_g2o(path)
    with pytest.warns(RuntimeWarning, match="VERTEX_XY.*EDGE_SE3_PRIOR.*not read"):
        g = read_g2o(path, unknown="warn")
    assert (g.num_nodes, g.num_edges) == (2, 1)
    with pytest.raises(ValueError, match="unknown must be"):
        read_g2o(path, unknown="ignore")


# ---- 2-D files ------------------------------------------------------------------------------------------------
V2 = "VERTEX_SE2"
E2 = "EDGE_SE2"


def _random_graph2d(seed=0, n=6):
    rng = np.random.default_rng(seed)
    poses = np.concatenate([rng.normal(size=(n, 2)) * 5, rng.uniform(-np.pi, np.pi, size=(n, 1))], 1)
    pairs = np.array([(k, k + 1) for k in range(n - 1)] + [(n - 1, 0), (1, 4)])
    meas = np.concatenate([rng.normal(size=(len(pairs), 2)), rng.uniform(-3, 3, size=(len(pairs), 1))], 1)
    a = rng.normal(size=(len(pairs), 3, 3))
    info = np.einsum("mij,mkj->mik", a, a) + 2 * np.eye(3)
    kinds = np.where(np.abs(pairs[:, 0] - pairs[:, 1]) == 1, 0, 1)
    return PoseGraph(poses, pairs[:, 0], pairs[:, 1], meas, info, kinds, fixed=(2,), node_ids=np.arange(n) + 5)


def test_se2_round_trip_is_exact(tmp_path):
    g = _random_graph2d()
    path = tmp_path / "g2.g2o"
    g.to_g2o(path)
    text = path.read_text()
    assert text.startswith(f"{V2} 5 ") and f"\n{E2} 5 6 " in text and V not in text
    back = PoseGraph.from_g2o(path)
    assert back.planar and back.fixed == (2,)
    for name in ("poses", "measurements", "information", "edge_i", "edge_j", "node_ids", "kinds"):
        np.testing.assert_array_equal(getattr(back, name), getattr(g, name), err_msg=name)
    back.to_g2o(tmp_path / "again.g2o")
    assert (tmp_path / "again.g2o").read_bytes() == path.read_bytes()


def test_se2_information_layout(tmp_path):
    path = tmp_path / "one2.g2o"
    path.write_text(f"{V2} 0 0 0 0\n{V2} 1 1 0 0\n{E2} 0 1 1 0 0 1 2 3 4 5 6\n")
    info = read_g2o(path).information[0]
    np.testing.assert_array_equal(info, [[1, 2, 3], [2, 4, 5], [3, 5, 6]])


def test_se2_edges_only_file_starts_from_chained_odometry(tmp_path):
    path = tmp_path / "edges.g2o"
    # 10 -> 11 forward, 12 -> 11 given backwards (its inverse is used), and a loop 12 -> 10.
    path.write_text(f"{E2} 10 11 1 0 1.5707963267948966 {'1 0 0 1 0 1'}\n"
                    f"{E2} 12 11 0 1 0.5 1 0 0 1 0 1\n{E2} 12 10 0.3 0.1 0.2 1 0 0 1 0 1\n")
    g = read_g2o(path)
    assert g.chained and g.node_ids.tolist() == [10, 11, 12]
    np.testing.assert_allclose(g.poses[0], [0, 0, 0])
    np.testing.assert_allclose(g.poses[1], [1, 0, np.pi / 2], atol=1e-12)
    # Node 12 must satisfy the edge 12 -> 11 exactly: node 11 = node 12 (+) (0, 1, 0.5).
    p12 = g.poses[2]
    c, s = np.cos(p12[2]), np.sin(p12[2])
    np.testing.assert_allclose([p12[0] - s * 1.0, p12[1] + c * 1.0, p12[2] + 0.5], g.poses[1], atol=1e-12)
    pg = PoseGraph.from_g2o_graph(g)
    np.testing.assert_allclose(pg.residuals()[:2], 0.0, atol=1e-12)
    gap = tmp_path / "gap.g2o"
    gap.write_text(f"{E2} 0 1 1 0 0 1 0 0 1 0 1\n{E2} 2 3 1 0 0 1 0 0 1 0 1\n")
    with pytest.raises(G2OFormatError, match="no EDGE_SE2 between consecutive ids 1 and 2"):
        read_g2o(gap)


def test_reads_the_2d_benchmark_graphs(posegraph_dir):
    mit = read_g2o(posegraph_dir / "MIT.g2o")
    assert not mit.chained and mit.poses.shape == (808, 3) and mit.information.shape == (827, 3, 3)
    csail = read_g2o(posegraph_dir / "CSAIL.g2o")
    assert csail.chained and csail.poses.shape == (1045, 3) and csail.num_edges == 1172


@pytest.mark.parametrize(
    "text, match",
    [
        (f"{V} 0 0 0 0 0 0 0 1\n{V2} 1 0 0 0\n", "VERTEX_SE2 in a 3-D file \\(line 1 is VERTEX_SE3:QUAT\\)"),
        (f"{V2} 0 0 0 0\n{V2} 1 1 0\n", "VERTEX_SE2 needs an id and 3 numbers, got 3 fields"),
        (f"{V2} 0 0 0 0\n{E2} 0 1 1 0 0 1 0 0\n", "EDGE_SE2 needs 2 ids, 3 numbers and 6 information entries"),
        (f"{V2} 0 0 0 0\n{E2} 0 1 1 0 0 1 0 0 1 0 1\n", "vertex 1 is not defined by any VERTEX_SE2 line"),
    ],
)
def test_se2_malformed_files(tmp_path, text, match):
    path = tmp_path / "bad2.g2o"
    path.write_text(text)
    with pytest.raises(G2OFormatError, match=match) as info:
        read_g2o(path)
    assert f"{path}:2:" in str(info.value)


def test_missing_and_empty_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="g2o file not found"):
        read_g2o(tmp_path / "nope.g2o")
    empty = tmp_path / "empty.g2o"
    empty.write_text("# nothing\n")
    with pytest.raises(G2OFormatError, match="no VERTEX_SE3:QUAT or VERTEX_SE2 lines"):
        read_g2o(empty)


def test_failed_write_leaves_nothing(tmp_path):
    g = _random_graph()
    g.measurements = g.measurements[:2]  # inconsistent with the edge count: write fails half-way
    with pytest.raises(IndexError):
        write_g2o(g, tmp_path / "out.g2o")
    assert list(tmp_path.iterdir()) == []
