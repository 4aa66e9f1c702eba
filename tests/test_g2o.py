"""g2o reading and writing: round trip, FIX, malformed lines and unknown tags."""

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
        f"{V} 0 0 0 0 0 0 0 1\nVERTEX_SE2 3 0 0 0\n{V} 1 1 0 0 0 0 0 1\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\n"
        f"{E} 0 1 1 0 0 0 0 0 1 {INFO}\nVERTEX_SE2 4 0 0 0\n"
    )
    with pytest.raises(G2OFormatError, match=r"unsupported g2o tags: VERTEX_SE2 \(2 lines, first line 2\), "
                                             r"EDGE_SE2 \(1 lines, first line 4\)"):
        read_g2o(path)
    with pytest.warns(RuntimeWarning, match="VERTEX_SE2.*EDGE_SE2.*not read"):
        g = read_g2o(path, unknown="warn")
    assert (g.num_nodes, g.num_edges) == (2, 1)
    with pytest.raises(ValueError, match="unknown must be"):
        read_g2o(path, unknown="ignore")


def test_missing_and_empty_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="g2o file not found"):
        read_g2o(tmp_path / "nope.g2o")
    empty = tmp_path / "empty.g2o"
    empty.write_text("# nothing\n")
    with pytest.raises(G2OFormatError, match="no VERTEX_SE3:QUAT lines"):
        read_g2o(empty)


def test_failed_write_leaves_nothing(tmp_path):
    g = _random_graph()
    g.measurements = g.measurements[:2]  # inconsistent with the edge count: write fails half-way
    with pytest.raises(IndexError):
        write_g2o(g, tmp_path / "out.g2o")
    assert list(tmp_path.iterdir()) == []
