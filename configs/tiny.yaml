# Test preset: a tiny demo scene and a few iterations per stage, so an end-to-end run takes seconds.
# Used by tests/ (and handy for smoke runs). Only the keys that differ from configs/default.yaml; log rows and
# checkpoints follow the run length (log_every / checkpoint_every = 0: auto).
demo:
  resolution: 48        # tiny images
  n_train: 6            # a few training views
  n_test: 2             # two held-out views
scene: {}
sparse:
  min_num_inliers: 4    # 48 px images have ~15 SIFT keypoints; keeps a few points so the non-empty path runs
coarse_sdf:
  resolution: 24        # tiny grid
  iterations: 30        # seconds
  batch_rays: 256       # small batches
  net_width: 32         # tiny colour MLP
  net_depth: 1          # tiny colour MLP
  feature_channels: 4   # tiny feature grid
  hull_resolution: 24   # tiny carving grid
  inv_s_start: 5.0      # a short soft schedule ...
  inv_s_end: 60.0       # ... (the tiny hull is too coarse for a sharp start)
mesh:
  resolution: 40        # tiny marching-cubes grid
fine_sdf:
  resolution_start: 24  # tiny grids
  resolution: 32        # tiny grids
  upsample_at_frac: [0.5]  # exercises the progressive upsampling (step 15)
  iterations: 30        # seconds
  feature_channels: 4   # tiny feature grid
  inv_s_start: 60.0     # continue from the tiny coarse schedule
  inv_s_end: 120.0      # a short schedule
sample_points:
  points_per_view: 200  # a few hundred mesh samples
gaussians:
  iterations: 30        # seconds
  sh_degree: 1          # small SH
  sh_increase_every_frac: 0.333333  # SH degree 1 at step 10 (exercises the SH schedule)
  sh_views_per_coefficient: 1.0  # 6 views support degree 1 at one view a coefficient (the default 2 would cap it at 0)
  densify_from_frac: 0.166667  # densify after step 5 ...
  densify_until_frac: 0.833333  # ... until step 25 ...
  densify_every_frac: 0.166667  # ... every 5 steps (the default fractions would densify every step)
  opacity_reset_every_frac: 0.0  # no reset: 30 steps are too few to recover from it
  max_gaussians: 3000   # small model
expand_poses:
  n_views: 2            # two novel views
novel_views: {}
tsdf:
  alpha_threshold: 0.2  # 30 iterations of 3DGS leave the object semi-transparent
evaluate:
  n_samples: 20000      # seconds, not minutes
neusg:
  gaussian_phase_every_frac: 0.5  # two Gaussian phases (mid-run and at the end) of the 30 fine_sdf iterations ...
  gaussian_phase_steps_frac: 0.1  # ... of 3 Gaussian steps each
  points_per_step: 256  # a few Gaussian centres per SDF step
