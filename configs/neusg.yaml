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

gaussians:
  iterations: 30000     # NeuSG starts from a fully trained 3DGS (graphdeco's 30k steps; densify until half of it)
  sh_increase_every_frac: 0.0333333  # graphdeco's 30k schedule keeps the 7k one's steps: SH +1 every 1000 ...
  densify_from_frac: 0.0166667  # ... densify after step 500 ...
  densify_every_frac: 0.00333333  # ... every 100 steps ...
  opacity_reset_every_frac: 0.1  # ... and reset the opacities every 3000

neusg:
  eikonal_weight: 0.1   # NeuSG's weights (also the defaults), listed for visibility
  pt_weight: 1.0        # L_pt: Gaussian centres onto the zero level set
  scale_weight: 100.0   # L_scale: flat Gaussians (paper: -> ~1e-8 at convergence)
  align_weight: 1.0     # L_align: thin axis along the SDF normal (paper: -> ~1e-3 at convergence)
  gaussian_phase_every_frac: 0.2  # a Gaussian phase every 100k of the 500k SDF steps (also the default) ...
  gaussian_phase_steps_frac: 0.06  # ... of 30k Gaussian steps
  points_per_step: 0    # every Gaussian centre in L_pt each SDF step (the paper's sum over the Gaussians)
