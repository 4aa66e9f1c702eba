"""Settings of loop closure (the ``loop`` section of the SLAM configuration, ``slc2.slam.config``)."""

from __future__ import annotations

from dataclasses import dataclass

from .._checks import at_least, greater_than, one_of, ranged, satisfies, within

__all__ = ["LoopConfig"]


@dataclass(frozen=True)
class LoopConfig:
    """Hierarchical keyframes, loop detection and loop closing.

    Attributes:
        enabled: loop closure on (``slc2 run --no-loop`` turns it off).
        tau_covis: a keyframe becomes covisible when its overlap with the last covisible frame is below this.
        tau_place: a keyframe becomes a place frame when its overlap with every place frame is below this.
        depth_tol: metres of depth agreement in the keyframe-hierarchy overlap (``slc2.geometry.overlap``).
        overlap_step: pixel subsampling of the overlap's source points.
        semantics_source: labels guiding the sampling: ``auto`` (``rendered`` when SemNet exists, else
            ``geometric``), ``rendered``, ``input``, ``geometric`` or ``random``.
        samples: pixels sampled per frame (M).
        min_per_region: samples every semantic region gets at least (when it has that many pixels).
        codebook_size: VLAD centres (K).
        kmeans_iters: Lloyd iterations cap per codebook update (warm-started; stops earlier on convergence).
        kmeans_points: codes the k-means runs on (a fixed-seed subset of the place samples beyond this).
        levels: hash-grid levels whose codes are the local features (empty: all levels).
        top_k: candidates retrieved per query.
        shortlist: places ranked by the descriptors cached at the last codebook update, whose descriptors are
            recomputed from the current map at the query and re-ranked (>= top_k).
        exclude_recent: place frames within this many frames of the query are not candidates.
        min_travel_m: nor are place frames fewer than this many metres of estimated camera path before the query
            (a loop worth closing is a revisit after the camera has left: on the multi-room scenario 30 of 43
            accepted loops linked keyframes 30-75 frames and 0.4-1 m of path apart, the neighbours of the last
            place frame, and raised the ATE; 7-Scenes' revisits come after 2-7 m of path). 0 = frames only.
        max_distance: candidates farther in descriptor space (L2 of unit VLADs, in [0, 2]) are dropped.
        min_overlap: validation: overlap between query and candidate under the estimated poses.
        validate_depth_tol: depth tolerance (m) of that overlap (looser than ``depth_tol``: it has to see
            through the drift the loop is about to correct).
        semantic_radius: metres within which a query sample and a candidate sample count as the same surface.
        min_semantic: validation: share of such overlapping samples whose labels agree.
        edge_target: what the query's depth is registered to: ``frame`` (default, the paper's): the place
            frame's depth; ``fused``: the keyframes within ``fuse_window`` keyframes of the place frame (and at
            least ``exclude_recent`` frames before the query) fused into a TSDF of ``fuse_voxel`` voxels under
            their estimated poses, its surface inside the query's view (:mod:`slc2.loop.fusion`; use with a
            finest ``icp_voxels`` of ``fuse_voxel``). On 7-Scenes ``fused`` edges are closer to the ground
            truth (2.7 against 3.3 cm, offline), but in the SLAM they cost 1.5 s a hypothesis and did not
            lower ATE (benchmarks/history/loop-closure.md, "Loop closure", fifth session).
        fuse_window, fuse_voxel: see ``edge_target``.
        icp_voxels: voxel sizes (m) of the coarse-to-fine point-to-plane ICP; correspondences within 2 voxels.
        icp_iters: ICP iterations per level.
        min_fitness: ICP acceptance: share of query points with a correspondence at the finest level.
        max_rmse: ICP acceptance: inlier RMSE (m) at the finest level.
        min_constraint: ICP acceptance: the smallest eigenvalue of the mean ``n n^T`` over the finest level's
            correspondences (place normals; ``slc2.loop.closer.plane_information``; at most 1/3). Below it the
            registration can slide along a direction few surfaces face: on the multi-room scenario (seed 1) the
            four accepted edges 25-69 cm off the ground truth had 0.007-0.047, the 50 accurate ones of seeds
            0-1 0.028-0.41 (all of seed 0's >= 0.068).
        max_correction_m, max_correction_deg: ICP acceptance: how far the edge may move the query from its
            current estimate relative to the place frame.
        min_correction_m, min_correction_deg: an edge that moves the query less than both (its estimate is
            already consistent with the place frame) is not closed: the map was built at the current poses,
            and moving keyframes by less than the tracking noise only makes the map disagree with them
            (measured: repeated centimetre corrections on the synthetic room broke tracking later). The
            gate also has to exceed the ICP edge's own error: on 7-Scenes (Kinect depth at 160x120) pairwise
            ICP disagrees with the ground truth by 1-5 cm, as much as the tracking drift it would correct; at
            3 cm / 1.5 deg 22 loops were closed and ATE rose 4.00 -> 4.90 cm, at 5 cm / 2.5 deg 5 loops and
            4.08 cm (benchmarks/history/loop-closure.md, "Loop closure").
        min_correction_chi2: an edge whose correction is smaller than this against its own uncertainty
            (``closer.correction_chi2``; chi-square with 6 degrees of freedom if the edge's error alone made it:
            16.8 at 99 %) is not closed (ORB-SLAM's and Kimera's consistency idea); 0 = off. Measured offline on
            the runs of issue 27 (same edges, pose graph re-solved): at 16.8 no 7-Scenes loop passes (ATE 1.000x
            without, against 1.023x), the multi-room scenario keeps 18 of 40 (0.709x against 0.637x).
        max_loop_m, max_loop_deg: ICP acceptance: the aligned query must lie within this distance and angle
            of the place frame (the loop definition of the SLC2-SLAM protocol, 1 m / 35 deg, applied to the
            *estimated* relative pose; farther pairs can overlap, but are not revisits).
        odom_sigma_t, odom_sigma_r: odometry-edge standard deviations (m, rad) of the pose graph. Their ratio
            (4 m) is the lever arm beyond which the graph explains drift by turning rather than shifting.
        loop_sigma: per-point standard deviation (m) turning the ICP information into the loop edge's.
        robust: robust loss on the loop edge (``huber`` or ``cauchy``), scale ``robust_scale`` (whitened units).
        backend: pose-graph backend (``auto``: ceres where built, ``ceres``, ``torch``, ``pypose``).
        ba_iters: bundle-adjustment iterations after an accepted loop (the issue's ``loop_ba_iters``).
        ba_poses: let that bundle adjustment move the keyframe poses too (false: the map is refitted to the
            corrected poses, which the pose graph has just made consistent).
        cooldown: frames after an accepted loop during which no new loop is searched.
        correct: what an accepted loop corrects. ``map`` (the paper's): the pose graph's poses replace the
            keyframe poses and ``ba_iters`` BA iterations refit the map to them. ``trajectory``: the map and the
            tracking stay in the frame the map was built in (the *map frame*; a run's tracking is then the same
            with loops or without) and the loop corrects where that frame lies in the world, keyframe by
            keyframe: a pose graph over every keyframe (odometry edges from the map-frame poses, every accepted
            loop edge so far, keyframe 0 fixed) gives keyframe k its correction ``C_k`` (world = ``C_k`` map),
            which its frames follow and the keyframes after it inherit; validation and ICP start from the
            corrected poses. On the multi-room scenario the map carries the drift, and ``map`` corrections
            were pulled back by tracking (ATE 1.12-2.3x the run without loops; issue 27).
        refit_iters: with ``correct: trajectory``, once a loop was closed: the run's mesh comes from a map fitted
            from scratch at the world poses (``refit_iters`` bundle-adjustment iterations over the keyframe ray
            store, poses held; ``SLAM.refit``), so that it lies where the corrected trajectory does. 0: the mesh
            is the online map's, in the map frame (``trajectory_map.txt``).
        hold_poses_frames: frames after an accepted loop during which the regular bundle adjustment keeps the
            keyframe poses fixed and refits only the map to them (the map still holds the surfaces where the
            drift put them, and moving the poses too pulls them back there); 0 = poses move again at once.
    """

    enabled: bool = True
    tau_covis: float = ranged(0.45, within("[0, 1]"))
    tau_place: float = ranged(0.3, within("[0, 1]"))
    depth_tol: float = ranged(0.05, greater_than(0))
    overlap_step: int = ranged(2, at_least(1))
    semantics_source: str = ranged("auto", one_of("auto", "rendered", "input", "geometric", "random"))
    samples: int = ranged(1024, at_least(1))
    min_per_region: int = ranged(16, at_least(0))
    codebook_size: int = ranged(64, at_least(1))
    kmeans_iters: int = ranged(10, at_least(1))
    kmeans_points: int = ranged(20000, at_least(1))
    levels: tuple = ranged((), satisfies(lambda v: all(x >= 0 and x == int(x) for x in v) and len(set(v)) == len(v),
                                  "distinct level indices >= 0 (empty: all)"))
    top_k: int = ranged(3, at_least(1))
    shortlist: int = ranged(10, at_least(1))
    exclude_recent: int = ranged(30, at_least(0))
    min_travel_m: float = ranged(0.0, at_least(0))
    max_distance: float = ranged(2.0, within("(0, 2]", "unit descriptors"))
    min_overlap: float = ranged(0.2, within("[0, 1]"))
    validate_depth_tol: float = ranged(0.15, greater_than(0))
    semantic_radius: float = ranged(0.1, greater_than(0))
    min_semantic: float = ranged(0.6, within("[0, 1]"))
    edge_target: str = ranged("frame", one_of("fused", "frame"))
    fuse_window: int = ranged(6, at_least(0))
    fuse_voxel: float = ranged(0.01, greater_than(0))
    icp_voxels: tuple = ranged((0.08, 0.04, 0.02), satisfies(lambda v: len(v) >= 1 and all(x > 0 for x in v), "a non-empty list of sizes > 0"))
    icp_iters: int = ranged(30, at_least(1))
    min_fitness: float = ranged(0.3, within("[0, 1]"))
    max_rmse: float = ranged(0.025, greater_than(0))
    min_constraint: float = ranged(0.0, within("[0, 1]"))
    max_correction_m: float = ranged(0.5, greater_than(0))
    max_correction_deg: float = ranged(15.0, within("(0, 180]"))
    min_correction_m: float = ranged(0.05, at_least(0))
    min_correction_chi2: float = ranged(0.0, at_least(0))
    max_loop_m: float = ranged(1.0, greater_than(0))
    max_loop_deg: float = ranged(35.0, within("(0, 180]"))
    min_correction_deg: float = ranged(2.5, at_least(0))
    odom_sigma_t: float = ranged(0.02, greater_than(0))
    odom_sigma_r: float = ranged(0.005, greater_than(0))
    loop_sigma: float = ranged(0.01, greater_than(0))
    robust: str = ranged("huber", one_of("huber", "cauchy"))
    robust_scale: float = ranged(5.0, greater_than(0))
    backend: str = ranged("auto", one_of("auto", "ceres", "torch", "pypose"))
    ba_iters: int = ranged(10, at_least(0))
    ba_poses: bool = False
    cooldown: int = ranged(15, at_least(0))
    hold_poses_frames: int = ranged(0, at_least(0))
    correct: str = ranged("map", one_of("map", "trajectory"))
    refit_iters: int = ranged(0, at_least(0))
