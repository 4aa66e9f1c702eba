# Co-SLAM's Replica/ScanNet settings (Wang et al., CVPR 2023) with SLC2-SLAM's semantic weight, at full
# resolution. Keep these numerics unchanged: this preset is the one comparable with the papers.
scale: 1.0
image_width: 0
truncation: 0.1
sharpness: 0.1
checkpoint_every: 200
threads: 0
field: {n_levels: 16, features_per_level: 2, log2_hashmap_size: 16, voxel_size: 0.02, oneblob_bins: 16,
        hidden: 32, geo_feature: 15, color_layers: 1}
sampling: {n_uniform: 32, n_surface: 11, near: 0.0, far: 5.0, surface_range: 0.1}
loss: {rgb: 5.0, depth: 0.1, sdf: 1000.0, fs: 10.0, sem: 10.0, smooth: 1.0e-6, rgb_missing: 0.05}
tracking: {iters: 10, extra_iters: 0, rays: 1024, border: 20, lr_rot: 1.0e-3, lr_trans: 1.0e-3}
mapping: {first_iters: 500, iters: 10, map_every: 5, keyframe_every: 5, rays: 2048, current_rays: 512,
          store_fraction: 0.05, optimize_poses: true, pose_every: 5, lr_grid: 1.0e-2, lr_decoder: 1.0e-2, lr_pose: 1.0e-3,
          smooth_points: 256}
bounds: {source: auto, margin: 2.5}
mesh: {voxel_size: 0.02}
# Loop closure (slc2/loop/config.py documents every key; unlisted keys take its defaults).
loop: {enabled: true, tau_covis: 0.45, tau_place: 0.3, semantics_source: auto, samples: 1024, codebook_size: 64,
       kmeans_iters: 10, top_k: 3, exclude_recent: 30, min_overlap: 0.2, min_semantic: 0.6, ba_iters: 10}
