# DTU on a laptop CPU: budgets only, layered over configs/dtu.yaml (which sets the scene and the method's settings):
#   surfacesplat run SurfaceSplatCycle --scene ../shared/data/dtu_scan24 --config configs/dtu.yaml --config configs/dtu_cpu.yaml
# One cycle on scan24 (5 views at 1/4 resolution) in <= 30 min on 2 cores (bench/results/dtu_cpu.md).
stereo:
  depth_planes: 128     # planes per view and normal, instead of 192
coarse_sdf:
  resolution: 64        # 64^3 grid instead of 96^3
  hull_resolution: 64   # the carving grid measured in bench/results/dtu_cpu.md (auto would give 48 at 64^3; not re-measured)
  iterations: 1500      # instead of 10k
  batch_rays: 1024      # instead of 8192
  net_width: 64         # smaller colour MLP
  net_depth: 2          # smaller colour MLP
  render_test: false    # no coarse renders of the 25 held-out views (the fine SDF's and the 3DGS's are scored)
mesh:
  resolution: 256       # marching cubes at 256^3 instead of 512^3
fine_sdf:
  resolution_start: 80  # 80^3 -> 112^3 instead of 160^3 -> 256^3
  resolution: 112       # final grid
  upsample_at_frac: [0.5]  # one upsampling step, half-way
  iterations: 1200      # instead of 20k
  position_freqs: 6     # the frequencies measured in bench/results/dtu_cpu.md (auto would give 4 at 112^3; not re-measured)
  render_supersample: 1  # one ray a pixel for the 25 held-out 400x300 renders (2x2 is 4x the rays: an estimated 4-5 min more on 2 cores)
gaussians:
  iterations: 800       # instead of 7000 (graphdeco's schedule scales with the run)
  max_gaussians: 50000  # cap on the model size
