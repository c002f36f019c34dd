# NeuSG (Chen et al. 2023) at paper-like settings, for real data: combine it with a dataset preset, e.g.
#   --config configs/dtu.yaml,configs/neusg.yaml   (then run the NeuSG task, or SurfaceSplat with
#   --set cycle.neusg_constraints=true for the "SurfaceSplat + NeuSG constraints" variant).
# Paper: NeuS-style SDF trained 500k steps with 1024 rays a step, L = L_rgb + 0.1 L_eik + 1.0 L_pt + 100 L_scale +
# 1.0 L_align; every 100k SDF steps the Gaussians are optimised for 30k steps (scale + alignment terms); the
# Gaussians start from a fully trained 3DGS. Here the SDF is the project's dense grid (fine_sdf section), so the
# SDF-only baseline (coarse + fine) reads the same fine_sdf section and keeps exactly the same SDF budget.
# Expect hours on one GPU: 500k grid steps + 150k Gaussian steps.

fine_sdf:
  iterations: 500000    # NeuSG's 500k SDF steps (the grid converges much sooner; lower it with the baseline in mind)
  batch_rays: 1024      # NeuSG: 1024 rays a step
  upsample_at: [375000] # progressive upsampling 160^3 -> 256^3 at 3/4 of the run, as the fine stage's default
  log_every: 1000       # log.csv rows every 1000 steps
  checkpoint_every: 20000  # a 256^3 checkpoint is large: write one every 20k steps

gaussians:
  iterations: 30000     # NeuSG starts from a fully trained 3DGS (graphdeco's 30k steps)
  densify_until: 15000  # graphdeco: densify until half of the run

neusg:
  eikonal_weight: 0.1   # NeuSG's weights (also the defaults), listed for visibility
  pt_weight: 1.0        # L_pt: Gaussian centres onto the zero level set
  scale_weight: 100.0   # L_scale: flat Gaussians (paper: -> ~1e-8 at convergence)
  align_weight: 1.0     # L_align: thin axis along the SDF normal (paper: -> ~1e-3 at convergence)
  gaussian_phase_every: 100000  # a Gaussian phase every 100k SDF steps ...
  gaussian_phase_steps: 30000   # ... of 30k Gaussian steps
  schedule_ratio: 1.0   # the two above are used as they are (500k SDF steps = the paper's budget)
  points_per_step: 0    # every Gaussian centre in L_pt each SDF step (the paper's sum over the Gaussians)
