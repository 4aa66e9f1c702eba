"""The loop-detection protocol: overlap, places, metrics on a hand-made set, baselines, a real-data run."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pytest

from slc2.cli import main as cli_main
from slc2.data import Frame
from slc2.eval.baselines import HSVHistogram, RandomMethod
from slc2.eval.loops import (
    LoopEvalSet,
    LoopProtocol,
    build_eval_set,
    evaluate_loops,
    expected_random_metrics,
    retrieval_metrics,
    select_places,
    true_matches,
)
from slc2.eval.orb_bow import OrbBow, assign_words, binary_kmeans
from slc2.geometry.overlap import directed_overlap, frame_overlap, make_view
from slc2.geometry.se3 import pose_from_tq

K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])


def _pose(x=0.0, y=0.0, z=0.0, yaw_deg=0.0):
    a = np.radians(yaw_deg) / 2
    return pose_from_tq([x, y, z], [0, np.sin(a), 0, np.cos(a)])


def _wall_view(x, depth=2.0, step=1):
    return make_view(np.full((100, 100), depth, np.float32), K, _pose(x), step)


# ---------------------------------------------------------------------------------------------- overlap
def test_overlap_known_answers():
    a = _wall_view(0.0)
    assert frame_overlap(a, a) == 1.0
    # At 2 m the image spans 2 m; a 1 m sideways move keeps half of it, 1.5 m a quarter.
    assert frame_overlap(a, _wall_view(1.0)) == pytest.approx(0.5, abs=0.02)
    assert frame_overlap(a, _wall_view(1.5)) == pytest.approx(0.25, abs=0.02)
    # The same camera seeing a depth 10 cm off: nothing agrees within 5 cm, but 4 cm does.
    assert frame_overlap(a, _wall_view(0.0, depth=2.1)) == 0.0
    assert frame_overlap(a, _wall_view(0.0, depth=2.04)) == 1.0
    # Subsampling the source points barely changes the fraction.
    assert directed_overlap(_wall_view(0.0, step=3), _wall_view(1.0)) == pytest.approx(0.5, abs=0.03)


def test_overlap_is_min_of_directions_and_handles_holes():
    depth = np.full((100, 100), 2.0, np.float32)
    depth[:, :50] = 0.0  # a views only the right half
    a = make_view(depth, K, _pose(0))
    b = _wall_view(0.0)
    assert directed_overlap(a, b) == 1.0
    assert directed_overlap(b, a) == pytest.approx(0.5, abs=0.01)
    assert frame_overlap(a, b) == pytest.approx(0.5, abs=0.01)
    empty = make_view(np.zeros((100, 100), np.float32), K, _pose(0))
    assert frame_overlap(empty, b) == 0.0
    with pytest.raises(ValueError, match="pose is not finite"):
        make_view(depth, K, np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match="depth must be"):
        make_view(np.zeros(10, np.float32), K, np.eye(4))


def test_place_selection_greedy():
    xs = [0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0]
    views = [_wall_view(x) for x in xs]
    # overlap with 0: .75 .5 .25 -> new place at 1.5; then with 1.5: .75 .5 .25 -> place at 3.0.
    assert select_places(views, threshold=0.3) == [0, 3, 6]
    assert select_places(views, threshold=0.6) == [0, 2, 4, 6]
    # A revisit: x = -0.2 overlaps the last place (1.5) by 0.15 but the first (0) by 0.9, so it is not a
    # place: the test is against every earlier place, not only the latest.
    revisit = [_wall_view(0.0), _wall_view(1.5), _wall_view(-0.2)]
    assert frame_overlap(revisit[2], revisit[1]) < 0.3 < frame_overlap(revisit[2], revisit[0])
    assert select_places(revisit, threshold=0.3) == [0, 1]


def test_transform_points_is_r_p_plus_t():
    from slc2.geometry.camera import transform_points

    rng = np.random.default_rng(3)
    T = pose_from_tq(rng.normal(size=3), rng.normal(size=4))
    pts = rng.normal(size=(7, 5, 3))
    want = np.einsum("ij,abj->abi", T[:3, :3], pts) + T[:3, 3]
    np.testing.assert_allclose(transform_points(pts, T), want, atol=1e-12)
    np.testing.assert_allclose(transform_points(pts, T[:3]), want, atol=1e-12)  # 3x4 works too
    np.testing.assert_allclose(transform_points(pts.astype(np.float32), T), want, atol=1e-5)
    import torch

    p_t = torch.tensor(pts, requires_grad=True)
    out = transform_points(p_t, torch.tensor(T))
    np.testing.assert_allclose(out.detach().numpy(), want, atol=1e-12)
    assert out.requires_grad


# ---------------------------------------------------------------------------------------------- metrics
def _hand_made():
    t, f = True, False
    cand = np.array([[t, t, t], [t, t, f], [t, t, t], [f, t, t]])
    truth = np.array([[f, t, f], [t, f, f], [f, f, f], [f, f, t]])
    es = LoopEvalSet(np.array([0, 100, 200]), np.array([10, 20, 30, 40]), cand, truth)
    scores = np.array([
        [0.1, 0.9, 0.3],   # top-1 place 1: correct
        [0.8, 0.2, 0.99],  # place 2 is not a candidate, so top-1 is place 0: correct
        [0.7, 0.1, 0.2],   # no true match: a false positive when accepted
        [0.95, 0.6, 0.5],  # place 0 excluded; top-1 place 1 is wrong, the true place 2 is second
    ])
    return es, scores


def test_hand_made_precision_recall_recall_at_k():
    es, scores = _hand_made()
    assert es.positives.tolist() == [True, True, False, True]
    m = retrieval_metrics(scores, es)
    # Thresholds .9/.8/.7/.6 give (P, R) = (1, 1/3), (1, 2/3), (2/3, 2/3), (1/2, 2/3): best F1 0.8 at .8.
    assert m.precision == pytest.approx(1.0)
    assert m.recall == pytest.approx(2 / 3)
    assert m.f1 == pytest.approx(0.8)
    assert m.threshold == pytest.approx(0.8)
    assert m.recall_at == pytest.approx([2 / 3, 1.0, 1.0])
    with pytest.raises(ValueError, match="shape"):
        retrieval_metrics(scores[:3], es)
    bad = scores.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        retrieval_metrics(bad, es)


def test_metrics_without_positives_or_queries_are_zero_not_nan():
    cand = np.ones((3, 2), bool)
    none_true = LoopEvalSet(np.array([0, 100]), np.array([40, 50, 60]), cand, np.zeros((3, 2), bool))
    no_queries = LoopEvalSet(np.array([0, 100]), np.zeros(0, np.int64), np.zeros((0, 2), bool),
                             np.zeros((0, 2), bool))
    no_cands = LoopEvalSet(np.array([0]), np.array([5, 10]), np.zeros((2, 1), bool), np.zeros((2, 1), bool))
    for es in (none_true, no_queries, no_cands):
        scores = np.random.default_rng(0).random(es.candidates.shape)
        for m in (retrieval_metrics(scores, es), expected_random_metrics(es)):
            assert (m.precision, m.recall, m.f1) == (0.0, 0.0, 0.0)
            assert m.recall_at == [0.0, 0.0, 0.0]


def test_expected_random_matches_formula_and_sampling():
    es, _ = _hand_made()
    e = expected_random_metrics(es)
    assert e.precision == pytest.approx(1 / 3)
    assert e.recall == pytest.approx(4 / 9)
    assert e.recall_at == pytest.approx([4 / 9, 8 / 9, 1.0])
    rng = np.random.default_rng(0)
    sampled = np.mean([retrieval_metrics(rng.random((4, 3)), es).recall_at for _ in range(4000)], axis=0)
    np.testing.assert_allclose(sampled, e.recall_at, atol=0.02)


def test_build_eval_set_window_and_truth():
    proto = LoopProtocol(exclude_window=30, true_dist_m=1.0, true_angle_deg=35)
    ids = np.arange(0, 100, 5)
    poses = np.stack([_pose(x=0.1 * i) for i in range(len(ids))])
    poses[-1] = _pose(x=0.0, yaw_deg=40)  # back at the start but turned beyond 35 degrees
    poses[-2] = _pose(x=0.05, yaw_deg=20)  # back at the start, turned within 35 degrees
    es = build_eval_set(ids, poses, [0, 10], proto)
    assert es.place_ids.tolist() == [0, 50]
    q = {int(i): k for k, i in enumerate(es.query_ids)}
    # Frame 25 is 25 frames from place 0: excluded; frame 35 is a candidate of place 0 (35 > 30).
    assert not es.candidates[q[25], 0] and es.candidates[q[35], 0]
    assert not es.candidates[q[80], 1] and es.candidates[q[85], 1]
    assert es.truth[q[90], 0] and not es.truth[q[95], 0]
    # Exactly 30 frames away is inside the window ("within 30 frames"): excluded; 35 is the first candidate.
    assert not es.candidates[q[30], 0]
    assert [int(i) for i in es.query_ids[es.candidates[:, 0]]][:1] == [35]
    tm = true_matches(poses[[18]], poses[[0]], 1.0, 35.0)
    assert tm.tolist() == [[True]]


@dataclass
class _Spy:
    """A method that records what it is shown and scores by a hidden id, to check the plumbing."""

    name: str = "spy"

    def fit(self, frames):
        assert all(f.pose is None for f in frames)
        self.fitted = len(frames)

    def describe(self, frame):
        assert frame.pose is None, "a method must never see ground truth"
        return np.array([float(frame.index)])

    def score(self, query, places):
        return -np.abs(places[:, 0] - query[0])  # nearest index wins


def _synthetic_frames(n=40):
    frames = []
    for i in range(n):
        depth = np.full((60, 80), 2.0, np.float32)
        rgb = np.full((60, 80, 3), (i * 6) % 256, np.uint8)
        # A path that goes out 3 m and comes back: later frames revisit earlier places.
        x = 0.15 * (i if i < n // 2 else n - i)
        frames.append(Frame(index=i * 5, timestamp=i / 6.0, rgb=rgb, depth=depth,
                            K=np.array([[80.0, 0, 40], [0, 80.0, 30], [0, 0, 1]]), pose=_pose(x)))
    return frames


def test_evaluate_loops_plumbing_and_no_ground_truth_to_methods():
    frames = _synthetic_frames()
    proto = LoopProtocol(exclude_window=30, true_dist_m=0.3, true_angle_deg=30)
    out = evaluate_loops(frames, [_Spy(), RandomMethod(seed=1), HSVHistogram()], proto)
    assert set(out) == {"places", "queries", "positives", "methods", "criterion", "criteria"}
    assert out["criterion"] == "paper" and set(out["criteria"]) == {"paper", "strict", "overlap"}
    assert out["criteria"]["paper"]["methods"] == out["methods"]
    assert out["criteria"]["paper"]["positives"] == out["positives"]
    assert out["places"] + out["queries"] == len(frames)
    assert out["places"] >= 2 and out["positives"] > 0
    for m in out["methods"].values():
        assert set(m) == {"precision", "recall", "f1", "recall_at", "ms_per_query"}
        assert len(m["recall_at"]) == 3 and all(0 <= r <= 1 for r in m["recall_at"])
    # Frames are never modified in place either.
    assert all(f.pose is not None for f in frames)


def test_hsv_histogram_cosine():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    f = Frame(index=0, timestamp=0.0, rgb=img, depth=np.ones((48, 64), np.float32), K=K)
    g = Frame(index=1, timestamp=0.0, rgb=255 - img, depth=np.ones((48, 64), np.float32), K=K)
    h = HSVHistogram()
    d = h.describe(f)
    assert d.shape == (512,) and np.linalg.norm(d) == pytest.approx(1.0, abs=1e-6)
    s = h.score(d, np.stack([d, h.describe(g)]))
    assert s[0] == pytest.approx(1.0, abs=1e-6) and s[1] < s[0]
    with pytest.raises(ValueError, match="uint8"):
        h.describe(Frame(index=2, timestamp=0.0, rgb=img.astype(np.float32), depth=f.depth, K=K))


# ---------------------------------------------------------------------------------------------- ORB-BoW
def test_binary_kmeans_recovers_prototypes():
    rng = np.random.default_rng(1)
    protos = rng.integers(0, 2, (5, 256)).astype(bool)
    labels = np.repeat(np.arange(5), 300)
    flips = rng.random((len(labels), 256)) < 0.05
    desc = np.packbits(protos[labels] ^ flips, axis=1)
    words = binary_kmeans(desc, 5, seed=0, iters=30, batch=512)
    unpacked = np.unpackbits(words, axis=1).astype(bool)
    # Each word is (almost exactly) one prototype, and all prototypes are found.
    ham = (unpacked[:, None, :] != protos[None, :, :]).sum(-1)
    assert sorted(ham.argmin(1).tolist()) == [0, 1, 2, 3, 4]
    assert ham.min(1).max() <= 2
    a = assign_words(desc, words)
    # Assignment by exact Hamming distance puts every descriptor with its own prototype's word.
    assert (ham.argmin(1)[a] == labels).all()
    with pytest.raises(ValueError, match="distinct descriptors"):
        binary_kmeans(desc[:3], 5)


def test_orb_bow_finds_the_readme_loop(redkitchen):
    from slc2.data import open_dataset

    ds = open_dataset(redkitchen)
    ids = [250, 945, 600, 100, 400, 800]
    frames = [ds[i] for i in ids]
    m = OrbBow(vocab_size=300, seed=0, iters=60)
    m.fit(frames)
    q = m.describe(frames[1])
    s = m.score(q, np.stack([m.describe(frames[k]) for k in (0, 2, 3, 4, 5)]))
    # Frame 945 revisits frame 250 (README): it must be the best match among the others.
    assert int(np.argmax(s)) == 0
    assert m.describe(frames[1]) @ q == pytest.approx(1.0, abs=1e-5)


def test_cli_loops_on_redkitchen_subset(redkitchen, capsys):
    rc = cli_main(["eval", "loops", str(redkitchen), "--method", "all", "--stride", "4", "--max-frames", "250",
                   "--keyframe-every", "5", "--exclude-window", "8", "--vocab", "200", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["places"] + out["queries"] == 50
    assert out["places"] >= 2 and out["positives"] > 0
    assert set(out["methods"]) == {"random", "hsv", "orb-bow"}
    r = {k: v["recall_at"][0] for k, v in out["methods"].items()}
    assert r["orb-bow"] > r["random"] and r["hsv"] > r["random"]
    rc = cli_main(["eval", "loops", str(redkitchen), "--method", "sift"])
    assert rc == 2 and "unknown method sift" in capsys.readouterr().err


def test_cli_traj_against_dataset_ground_truth(redkitchen, tmp_path, capsys):
    from slc2.data import open_dataset
    from slc2.data.trajectory import Trajectory, write_tum

    ds = open_dataset(redkitchen, check="exists")
    poses = ds.poses()[::10]
    est = Trajectory(ds.timestamps()[::10], pose_from_tq([0.5, -0.2, 1.0], [0, 0, 0.6, 0.8]) @ poses)
    write_tum(tmp_path / "est.txt", est)
    assert cli_main(["eval", "traj", str(tmp_path / "est.txt"), str(redkitchen), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["pairs"] == 100 and out["excluded"] == 0 and out["ate_rmse_m"] < 1e-6


# ---------------------------------------------------------------------------------------------- criteria
def test_overlap_criterion_is_the_gt_depth_overlap_of_each_candidate_pair():
    from slc2.eval.loops import evaluation_set_from_frames, select_places_by_spacing
    from slc2.geometry.overlap import frame_overlap, make_view

    frames = _synthetic_frames()
    proto = LoopProtocol(exclude_window=30, criterion="overlap", true_overlap=0.5)
    es = evaluation_set_from_frames(frames, proto)
    assert set(es.truths) == {"paper", "strict", "overlap"} and es.truth is es.truths["overlap"]
    views = {f.index: make_view(f.depth, f.K, f.pose, proto.overlap_step) for f in frames}
    brute = np.array([[c and frame_overlap(views[q], views[p]) >= 0.5 for p, c in zip(es.place_ids, row)]
                      for q, row in zip(es.query_ids, es.candidates)])
    assert np.array_equal(es.truths["overlap"], brute)
    assert es.truths["overlap"].any() and not es.truths["overlap"].all()
    # The strict criterion is a subset of the paper's (1 m / 35 deg) on the same candidates.
    assert not (es.truths["strict"] & ~es.truths["paper"]).any()
    assert np.array_equal(es.under("strict").truth, es.truths["strict"])
    # Sparse places: every pair of places at least the spacing apart, every keyframe near some place.
    poses = np.stack([f.pose for f in frames])
    pl = select_places_by_spacing(poses, 1.0)
    c = poses[pl, :3, 3]
    assert all(np.linalg.norm(c[i] - c[j]) >= 1.0 for i in range(len(pl)) for j in range(i))
    assert all(np.linalg.norm(c - p[:3, 3], axis=1).min() < 1.0 for p in poses)
    sparse = evaluation_set_from_frames(frames, LoopProtocol(exclude_window=30, place_spacing_m=1.0))
    assert list(sparse.place_ids) == [frames[k].index for k in pl]


def test_overlap_prune_is_exact_for_cameras_that_cannot_share_a_point():
    from slc2.eval.loops import overlap_matches
    from slc2.geometry.overlap import make_view

    depth = np.full((60, 80), 2.0, np.float32)
    Kc = np.array([[80.0, 0, 40], [0, 80.0, 30], [0, 0, 1]])
    a = make_view(depth, Kc, _pose(0.0))
    near, far = make_view(depth, Kc, _pose(0.2)), make_view(depth, Kc, _pose(9.0))
    got = overlap_matches([a], [near, far], np.ones((1, 2), bool), 0.3, 0.05)
    assert got.tolist() == [[True, False]]
    assert overlap_matches([a], [near, far], np.zeros((1, 2), bool), 0.3, 0.05).tolist() == [[False, False]]


def test_protocol_refuses_unknown_criteria_and_bad_thresholds():
    with pytest.raises(ValueError, match="criterion"):
        LoopProtocol(criterion="overlaps")
    with pytest.raises(ValueError, match="true_overlap"):
        LoopProtocol(true_overlap=0.0)
    with pytest.raises(ValueError, match="place_spacing_m"):
        LoopProtocol(place_spacing_m=-1.0)
