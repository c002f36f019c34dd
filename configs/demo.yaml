# CPU demo preset: the built-in `demo` scene, one full SurfaceSplat cycle in <= 10 minutes on 2 cores.
# Only the keys that differ from configs/default.yaml.
demo: {}
scene: {}
sparse: {}
coarse_sdf:
  resolution: 64        # 64^3 grid instead of 96^3 (CPU budget: <= 2 min on 2 cores)
  iterations: 600       # instead of 10k
  batch_rays: 1024      # instead of 8192
  net_width: 64         # smaller colour MLP
  net_depth: 2          # smaller colour MLP
  lr_sdf: 0.02          # 2x: 600 steps must carry the surface in from the hull (bench/quality.py, 10 views: SDF-only 0.595x the hull vs 0.638x; the fine stage at 2x too: 0.609x)
mesh:
  resolution: 128       # marching cubes at 128^3 instead of 512^3
fine_sdf:
  resolution_start: 80  # 80^3 -> 96^3 instead of 160^3 -> 256^3 (CPU budget: <= 3 min on 2 cores)
  resolution: 96        # final grid
  upsample_at_frac: [0.6]  # one progressive upsampling step, at 300
  iterations: 500       # instead of 20k
  inv_s_end: 500.0      # sharper than coarse, less than the full-size 1000 (400 -> 1000: bumpier, 0.79x the hull)
  extra_rays: 1.0       # rays a step from the 3DGS renders, x batch_rays (default 0.5): with the random 3DGS start below, as many as from the photographs (bench/quality.py, 1 cycle / SDF-only: 5 views 0.902x vs 0.920x, 10 views 0.962x vs 0.968x; 2.0: 0.905x at 5 views, README)
sample_points:
  init: random          # not a budget: the cycle's 3DGS starts from 10k points in the bbox, not on the coarse mesh, so its renders do not repeat the mesh's errors (bench/quality.py, 1 cycle / SDF-only: 5 views 0.920x vs 0.956x, 10 views 0.968x vs 0.972x, README); the full-size default keeps the paper's mesh start (unmeasured here)
  points_per_view: 1000 # ~10k mesh samples in all instead of ~50k (CPU budget; the Ablation's mesh-start rows)
gaussians:              # graphdeco's schedule, as fractions of the run, at 1500 steps (<= 4 min on 2 cores); SH up to degree 1 at 10 views, 0 at 5 (sh_views_per_coefficient)
  iterations: 1500      # instead of 7000: SH +1 at 214 steps, densify 107..750, one opacity reset at 643 (600 steps: 1 cycle / SDF-only 0.989x at 10 views, 1500: 0.977x, README)
  densify_every_frac: 0.0416667  # every 63 steps (the default's 21: the same meshes, 3DGS slower and up to 0.3 dB worse, README)
  max_gaussians: 20000  # cap on the model size (CPU budget)
expand_poses:
  mode: parallax        # not a budget: the spline's poses swung up / down (bench/quality.py, 1 cycle / SDF-only: 5 views 0.895x vs the spline's 0.902x, 10 views 0.952x vs 0.962x, every scene at or below, at the default 10 deg swing; README); the full-size default keeps the paper's spline (unmeasured here)
novel_views: {}
tsdf: {}
evaluate:
  n_samples: 200000     # enough for the demo object, ~1 s per mesh
neusg:
  points_per_step: 4096 # a random subset of the Gaussian centres in L_pt each SDF step (CPU budget)
  gaussian_scaling_lr: 0.05  # 10x: the scaled schedule has 150 Gaussian steps (paper: 150k) to flatten them ...
  gaussian_rotation_lr: 0.01  # 10x: ... and to turn their thin axes onto the SDF normals
