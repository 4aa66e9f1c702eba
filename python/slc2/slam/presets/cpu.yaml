# Tuned for 2 CPU cores: ~320x240 images, fewer rays and samples, larger tracking steps with extra iterations
# when the loss stays high (fast motion). Speed levers that change the method live here, never in `paper`.
scale: 1.0
# 320 px wide (7-Scenes is read at half its size, the synthetic scenes at theirs): as many rays as at 160, and the
# multi-room scenario's first 500 frames drift 11.3 cm at 160 (10 m margin) against 7.7 cm at 320 (8 m margin)
# (issue 27; history/drift.md).
image_width: 320
truncation: 0.1
sharpness: 0.1
checkpoint_every: 100
threads: 1
field: {n_levels: 16, features_per_level: 2, log2_hashmap_size: 16, voxel_size: 0.02, oneblob_bins: 16,
        hidden: 32, geo_feature: 15}
sampling: {n_uniform: 12, n_surface: 11, near: 0.0, far: 5.0, surface_range: 0.1}
loss: {rgb: 5.0, depth: 0.1, sdf: 1000.0, fs: 10.0, sem: 10.0, smooth: 1.0e-6}
# Tracking stops once the best loss fell by less than 1 % over 3 iterations (7.7 instead of 15 iterations a
# frame: 0:300 of 7-Scenes 2.49 cm vs 2.63 cm, synthetic 1.55 cm vs 1.42 cm; benchmarks/history/slam.md, issue 13).
# Three quarters of the tracking rays are drawn where colour or depth changes (on a table top uniform rays see a
# plane that leaves the pose free along it): 7-Scenes 4.00 -> 3.61 cm, synthetic 1.55 -> 1.36 cm (issue 13).
# Rays whose rendered depth at the initial guess is off by more than 10x the median are left out of the frame's
# tracking: they see what the map does not hold yet (the camera walking into a new room). With it and the 10 m
# bounds margin below the cpu preset keeps track through the multi-room scenario (ATE 15.9 cm over 1821 frames,
# against 4.9 m; its first 500 frames: 18.6 -> 13.8 cm with the dataset's bounds; issue 27, history/drift.md).
# Each frame's descent starts from dense RGB-D odometry against the previous frame (it needs no map), not from
# the last motion again: on the multi-room scenario seeds 1 and 2 lost track from the constant-velocity guess
# (ATE 2.0 and 2.4 m without loops; seed 0 15.9 cm) and keep it from odometry (9.4 and 8.0 cm; issue 27,
# history/drift.md).
tracking: {iters: 15, extra_iters: 10, high_loss_factor: 1.5, rays: 256, border: 5, lr_rot: 3.0e-3, lr_trans: 3.0e-3,
           converge_tol: 0.01, converge_window: 3, edge_fraction: 0.75, outlier_factor: 10.0, init: odometry}
# A frame between two keyframes takes its share of both keyframes' later BA corrections instead of moving
# rigidly with the one before it (the step onto each keyframe was twice the others): reported poses only,
# 7-Scenes 3.61 -> 3.50 cm, synthetic 1.36 -> 1.14 cm on the same runs (issue 13).
# BA every frame for 2 iterations instead of every 5th for 10 (the same BA work, and every frame's rays reach
# the map as the current frame, not only the keyframes'): 7-Scenes 3.70 -> 3.40 cm (mean of seeds 0-3, each
# seed lower), synthetic 1.24 -> 1.13 cm (seeds 0-1), frames/s unchanged (issue 13).
mapping: {first_iters: 150, iters: 2, map_every: 1, keyframe_every: 5, rays: 1024, current_rays: 256,
          store_fraction: 0.1, store_max_rays: 200000, optimize_poses: true, lr_grid: 1.0e-2,
          lr_decoder: 1.0e-2, lr_pose: 1.0e-3, smooth_points: 0, frame_poses: interpolate}
# The first frame's box plus 10 m on every side (the hash grid is sparse, so a large box costs resolution only at
# its coarse levels): with 2.5 m, 16 % of the multi-room scenario's first 500 frames fell outside and were
# clamped (ATE 28.6 cm; 8 m: 7.7 cm). The dataset's bounds, where used, get 0.5 m (they may end at the walls).
bounds: {source: auto, margin: 10.0, dataset_margin: 0.5}
mesh: {voxel_size: 0.02}
# Loop closure (slc2/loop/config.py documents every key; unlisted keys take its defaults).
# The loops correct the trajectory, not the map (correct: trajectory): on the multi-room scenario the map
# carries the drift and moved poses were pulled back to it (ATE 1.12-2.3x without loops; issue 27). Accepted
# loops must be 30 degrees apart at most by the estimate (5 below the ground-truth criterion: a 35.0-degree pair
# was accepted at 35), and an ICP that can slide along a direction (min_constraint) is not an edge.
loop: {enabled: true, tau_covis: 0.45, tau_place: 0.3, semantics_source: auto, samples: 1024, codebook_size: 64,
       kmeans_iters: 10, top_k: 3, exclude_recent: 30, min_overlap: 0.2, min_semantic: 0.6, ba_iters: 10,
       correct: trajectory, max_loop_deg: 30.0, min_constraint: 0.06, refit_iters: 1000}
