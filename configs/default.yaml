# Every configuration key of the pipeline, with its default (paper settings at full size) and a one-line comment.
# A run merges: this file <- --config FILE(s) <- --set key.path=value. Unknown keys are an error.
# Each section is read by one stage as a typed dataclass; a stage's cache signature covers only its sections.

device: auto            # auto | cpu | cuda | cuda:N — where torch stages run (not part of any signature)
threads: 0              # torch CPU threads per stage process; 0 = torch's default (not part of any signature)

scene:                  # PrepareScene: loading and normalising the source scene (stages/scene/config.py)
  format: auto          # auto | dtu | mobilebrick | blender | ingp | llff | colmap — source layout; auto detects it
  train_views: null     # list of view indices for training (e.g. DTU 3-view [25, 22, 28]); null = by n_train / all
  n_train: null         # number of training views chosen evenly when train_views is null; null = all non-test views
  test_views: null      # list of held-out view indices ([] = none); null = the format's test split, else views not used for training
  holdout_every: 8      # no test split and neither train_views nor n_train: hold out views 0, 8, 16, ... (LLFF / 3DGS); 0 = none
  n_test: null          # cap on the number of held-out views (evenly spaced); null = all
  downscale: 1          # integer image downscale factor (K scaled with it)
  background: white     # white | black | none — composite images over this colour where a mask/alpha exists
  bbox_padding: 0.05    # relative padding of the object bounding box
  simulated_normals: false  # GT-mesh scenes: priors = true normals + noise + smooth bias (a monocular stand-in)
  simulated_normals_noise_deg: 5.0  # RMS angle (degrees) of the per-pixel noise of the simulated priors
  simulated_normals_bias_deg: 10.0  # angle (degrees) of their low-frequency bias: a rotation field, at most this
  simulated_normals_bias_cells: 4   # cells per image side of the random grid the bias is bilinear between
  simulated_normals_seed: 0         # seed of the simulated noise and bias (combined with the view's index)

demo:                   # the built-in synthetic `demo` scene: a textured mug rendered from two rings (stages/scene/demo.py)
  resolution: 128       # image width = height in pixels
  n_train: 10           # training views on a ring around the object
  n_test: 20            # held-out views on a second ring, offset in azimuth and 10 degrees higher
  focal: 1.4            # focal length relative to the image width
  radius: 2.5           # camera distance from the object centre
  elevation: 25.0       # mean elevation of the training ring in degrees
  seed: 0               # texture palette / camera jitter seed (the scene is deterministic)

sparse:                 # SparsePoints: pycolmap SIFT + matching + triangulation with known poses (stages/sparse.py)
  max_image_size: 1600  # SIFT on images downscaled to at most this many pixels (longest side)
  max_num_features: 8192  # SIFT features per image
  matcher: epipolar     # epipolar: matches guided by the known cameras | exhaustive: COLMAP matching + RANSAC
  max_epipolar_error: 4.0  # epipolar matcher: max distance (px) of a match to the epipolar lines, both ways
  max_ratio: 0.7        # SIFT ratio test (best / second-best descriptor angle; COLMAP's own default is 0.8)
  max_distance: 0.7     # maximum descriptor angle (radians) of a match
  min_num_inliers: 15   # verified matches an image pair needs to be used for triangulation
  min_tri_angle: 1.5    # minimum triangulation angle in degrees
  max_reproj_error: 4.0 # maximum reprojection error in pixels for a triangulated point
  min_track_length: 2   # minimum number of images observing a kept point (2 keeps two-view tracks)
  seed: 0               # RANSAC / triangulation random seed (deterministic output)

stereo:                 # StereoPoints: plane-sweep multi-view stereo with known poses + consistency fusion (stages/stereo.py)
  depth_planes: 192     # planes per view and normal, uniform in inverse depth over the scene bbox
  slants: 4             # tilted plane normals swept besides the fronto-parallel one (0: fronto-parallel only)
  slant_angle: 40.0     # degrees between the tilted normals and the optical axis
  window: 7             # NCC window side in pixels (odd)
  sources: 4            # source views per reference view: those with the closest viewing direction
  best_sources: 2       # average only the best this many sources' NCC per pixel and plane (0: all; occlusion-robust)
  max_source_angle: 90.0  # degrees; views whose optical axis is further from the reference's are not used
  min_ncc: 0.3          # minimum mean NCC (over the best sources) at the chosen plane for a depth to be kept
  smooth_small: 0.1     # semi-global matching: penalty (in 1 - NCC) for a one-plane step between neighbours
  smooth_large: 1.0     # ... and for a larger jump (0: no aggregation, each pixel takes its own best plane)
  min_consistent: 1     # other views whose depth maps must agree with a kept depth
  max_reproj_error: 1.5 # forward-backward reprojection error (pixels) of an agreeing view
  max_depth_error: 0.01 # relative depth difference of an agreeing view
  plane_chunk: 16       # planes warped at once (memory: chunk x H x W floats per buffer)

visual_hull:            # VisualHull: space carving of the training masks, the classical floor (stages/visual_hull.py)
  resolution: 128       # carving grid resolution: cube root of the number of grid points in the scene bbox
  mask_dilation: 0      # pixels by which masks grow before carving (tolerance to mask / calibration errors)
  truncation: 0.1       # |signed distance| is clipped to this (normalised units; the far field is unused)
  chunk: 1048576        # grid points projected at once

coarse_sdf:             # CoarseSDF: Voxurf-style coarse SDF grid (stages/sdf/config.py CoarseSDFConfig)
  iterations: 10000      # training iterations
  batch_rays: 8192       # rays per iteration, drawn at random from all training pixels
  step_ratio: 0.5        # ray-marching step in voxels
  gradient: central      # SDF gradient: central differences (smooth, Voxurf) | trilinear (8x cheaper)
  section: sampled       # SDF at the ends of a sample's ray section: sampled from the grid (exact transmittance) | extrapolated with the gradient (NeuS)
  feature_channels: 12   # channels of the colour feature grid
  lr_sdf: 0.01           # Adam learning rate of the SDF grid (normalised length units; 2x per_entry's 5e-3: blend halves typical steps)
  sdf_second_moment: blend  # Adam's second moment on the SDF grid: per_entry | shared (one RMS: smooth steps) | blend (both: smoother walls, see the README)
  lr_feature: 0.03       # Adam learning rate of the feature grid (calm: few rays a surface voxel per step, ~0.1 on the fine grid at the demo's size and at full size alike)
  lr_net: 0.001          # Adam learning rate of the colour MLP(s)
  sdf_warmup_frac: 0.0   # the SDF's learning rate ramps from 0 over this fraction of the run (colour fits first)
  lr_final_ratio: 0.1    # learning rates decay exponentially to this fraction at the last iteration
  inv_s_start: null      # NeuS inverse standard deviation s at iteration 0; null = by the start: 100 from the visual hull or the truth (near the surface: sharp at once), 5 from a sphere
  inv_s_end: 200.0       # s at the last iteration (linear schedule)
  rgb_loss: mse          # photometric loss: mse | l1
  tv_sdf_weight: 0.1     # weight of the total-variation gradient on the SDF grid (added to touched voxels)
  tv_grad_weight: 0.1    # weight of the total variation of the SDF gradient (bi-Laplacian smoothing)
  tv_region: touched     # where the TV terms act: touched (the batch's cell corners) | band (every near-surface point)
  tv_feature_weight: 0.0  # weight of the total-variation gradient on the feature grid
  eikonal_weight: 0.1    # weight of the eikonal loss (|grad f| - 1)^2 on the samples (Voxurf: off; bench/quality.py: on)
  mask_weight: 0.1       # weight of the BCE between rendered opacity and the mask (views with masks only)
  normal_weight: 0.05    # weight of the normal-consistency loss vs the monocular prior (off without priors)
  fg_ratio: 0.8          # fraction of each batch drawn from mask foreground pixels (when masks exist)
  pixel_jitter: false    # training rays through a random point of their pixel (its box filter) instead of the centre
  edge_rays: 2           # rays per pixel side on training pixels at the anti-aliased mask edge (coverage strictly between 0 and 1), averaged, the coverage their mask target (their box filter, as the photograph integrates it); 1 = one ray through the centre
  diffuse_shortcut: true  # add the first 3 feature channels to the colour logit (DVGO; fast colour; the fine stage's carried-over grid keeps its meaning)
  net_width: 128         # hidden width of the colour MLP(s)
  net_depth: 3           # hidden layers of the colour MLP(s)
  viewdir_freqs: 4       # positional-encoding frequencies of the view direction (unused when view_dependent is false)
  view_dependent: true   # feed the view direction to the colour nets (off: one colour per point, sparse views)
  normal_input: true     # feed the SDF normal to the colour nets (IDR/NeuS; off: shading baked into the colour grid)
  normal_grad: true      # the photometric loss reaches the SDF through that normal too (IDR/NeuS's shading cue); false: the nets read it detached, and the SDF moves only by where the rays stop
  grad_smooth_sigma: 1.5  # Gaussian blur (voxels) of the SDF gradient (and of smooth_render): few rays a voxel, Adam random-walks it otherwise; 0 = off
  smooth_render: false   # render the blurred grid (Voxurf's smoothed SDF: Adam moves a raw grid behind it)
  weight_threshold: 0.0001  # samples whose rendering weight is below this are skipped (no colour, no grad)
  band_factor: 12.0      # samples are marched only where |sdf| < band_factor / s + 1.8 voxels (empty-space skip)
  occupancy_every: 16    # iterations between refreshes of the near-surface occupancy grid
  log_every: 0           # iterations between log.csv rows (0 = auto: ~100 rows per run)
  checkpoint_every: 0    # iterations between checkpoints, to resume from (0 = auto: ~5 per run)
  render_test: true      # render the scene's test views into renders/test/ at the end
  render_chunk: 4096     # rays per chunk when rendering full images
  render_supersample: 2  # rays per pixel side of the test renders, averaged (the pixel's box filter, as in anti-aliased ground truth)
  seed: 0                # random seed (ray batches, jitter, network init)
  resolution: 96         # grid resolution: cube root of the number of voxels inside the bounding box
  hull_resolution: 0     # carving grid of the visual-hull bbox (masks) / frustum check; 0 = 2/3 of resolution, up to a multiple of 8 (64)
  mask_dilation: 2       # pixels by which masks are dilated before carving the visual hull
  bbox_padding: 0.05     # relative padding of the visual-hull bounding box
  init: auto             # initial SDF: sphere | visual_hull (signed distance to the VisualHull stage's hull) | auto (the hull where masks exist, else the sphere) | ground_truth (signed distance to the scene's gt_mesh.ply: a diagnostic, bench/quality.py's fine_from_truth)
  init_radius: 0.75      # initial sphere radius as a fraction of the bbox's smallest half extent
  point_weight: 0.0      # weight of |f(p)| at the anchor points (Geo-NeuS); > 0 runs the `anchor_points` stage
  free_space_weight: 0.0  # weight of relu(voxel - f) on the camera-to-anchor-point segments (> 0 runs it too)
  anchor_points: sparse  # anchor points: sparse (SfM points, SparsePoints) | stereo (plane-sweep MVS, StereoPoints)
  anchor_batch: 8192     # anchor points and observations drawn per step
mesh:                   # ExtractMesh: marching cubes + largest-component cleaning (stages/sdf/config.py MeshConfig)
  resolution: 512        # marching-cubes resolution: cube root of the number of voxels in the SDF's bbox
  clean: true            # keep only the largest connected component (by face count)
  smooth_sigma: 1.0      # Gaussian blur (voxels of the SDF's own grid) of the SDF before marching cubes: damps the voxel-scale bumps the per-voxel optimisation leaves (see the README); 0 = the raw grid's zero level; with fairing_tau > 0 the field the fairing's limits are measured from
  fairing_tau: 2.0       # thin-plate fairing of the SDF before marching cubes, the time (voxels^4) of v_t = -laplacian^2 v: keeps planes and spheres, damps a wavelength of 4 voxels to 3e-4, 6 to 0.14, 8 to 0.5 (the blur's 0.29 / 0.58 / 0.73), 12 to 0.87; 0 = off (the Gaussian blur alone); for the visual hull and coarse meshes (the fine meshes: fine_sdf.mesh_fairing_tau)
  fairing_margin: 1.5    # voxels: the fairing removes (adds) at most the part's (gap's) local half-thickness less this, so thin legs and handles are not cut through
  fairing_radius: 2      # voxels: a point's local half-thickness is the largest |SDF| of the blurred field within this many grid points of it, on its side of the surface
  chunk: 4194304         # points per chunk of the trilinear resampling
fine_sdf:               # FineSDF: upsampled SDF grid, dual colour network, extra views (stages/sdf/config.py FineSDFConfig)
  iterations: 20000      # training iterations
  batch_rays: 8192       # rays per iteration, drawn at random from all training pixels; follows coarse_sdf.batch_rays unless a config sets it (pipeline/config.py FOLLOWS)
  step_ratio: 0.5        # ray-marching step in voxels
  gradient: central      # SDF gradient: central differences (smooth, Voxurf) | trilinear (8x cheaper)
  section: sampled       # SDF at the ends of a sample's ray section: sampled from the grid (exact transmittance) | extrapolated with the gradient (NeuS)
  feature_channels: 12   # channels of the colour feature grid
  lr_sdf: 0.004          # Adam learning rate of the SDF grid (2x per_entry's 2e-3, as coarse)
  sdf_second_moment: blend  # Adam's second moment on the SDF grid: per_entry | shared (one RMS: smooth steps) | blend (both: smoother walls, see the README)
  lr_feature: 0.03       # Adam learning rate of the feature grid (calm: few rays a surface voxel per step, ~0.1 on the fine grid at the demo's size and at full size alike)
  lr_net: 0.001          # Adam learning rate of the colour MLP(s)
  sdf_warmup_frac: 0.0   # the SDF's learning rate ramps from 0 over this fraction of the run (colour fits first)
  lr_final_ratio: 0.1    # learning rates decay exponentially to this fraction at the last iteration
  inv_s_start: 200.0     # NeuS s at iteration 0
  inv_s_end: 1000.0      # NeuS s at the last iteration (linear schedule)
  rgb_loss: mse          # photometric loss: mse | l1
  tv_sdf_weight: 0.05    # weight of the total-variation gradient on the SDF grid
  tv_grad_weight: 0.1    # weight of the total variation of the SDF gradient
  tv_region: touched     # where the TV terms act: touched (the batch's cell corners) | band (every near-surface point)
  tv_feature_weight: 0.0  # weight of the total-variation gradient on the feature grid
  eikonal_weight: 0.1    # weight of the eikonal loss (|grad f| - 1)^2 on the samples (Voxurf: off; bench/quality.py: on)
  mask_weight: 0.1       # weight of the BCE between rendered opacity and the mask (views with masks only)
  normal_weight: 0.05    # weight of the normal-consistency loss vs the monocular prior (off without priors)
  fg_ratio: 0.8          # fraction of each batch drawn from mask foreground pixels (when masks exist)
  pixel_jitter: false    # training rays through a random point of their pixel (its box filter) instead of the centre
  edge_rays: 2           # rays per pixel side on training pixels at the anti-aliased mask edge (coverage strictly between 0 and 1), averaged, the coverage their mask target (their box filter, as the photograph integrates it); 1 = one ray through the centre
  diffuse_shortcut: true  # add the first 3 feature channels to the colour logit (DVGO; fast colour; the fine stage's carried-over grid keeps its meaning)
  net_width: null        # hidden width of the colour MLPs; null = the previous stage's colour net (coarse_sdf.net_width), so carry_over keeps it
  net_depth: null        # hidden layers of the colour MLPs; null = the previous stage's colour net (coarse_sdf.net_depth)
  viewdir_freqs: 4       # positional-encoding frequencies of the view direction (unused here: view_dependent is false)
  view_dependent: false  # feed the view direction to the colour nets; off here: one colour per point, so what differs between the photos is left to the geometry, not to a view-dependent colour that does not carry over to new views (held-out +0.2-1.4 dB, Chamfer 0.96-1.00x, see the README); on in the coarse stage
  normal_input: true     # feed the SDF normal to the colour nets (IDR/NeuS; off: shading baked into the colour grid)
  normal_grad: false     # the photometric loss reaches the SDF through the colour nets' normal input; off here (read detached: calmer walls, see the README), on in the coarse stage
  grad_smooth_sigma: 1.5  # Gaussian blur (voxels) of the SDF gradient (and of smooth_render): few rays a voxel, Adam random-walks it otherwise; 0 = off
  smooth_render: false   # render the blurred grid (Voxurf's smoothed SDF: Adam moves a raw grid behind it)
  weight_threshold: 0.0001  # samples whose rendering weight is below this are skipped (no colour, no grad)
  band_factor: 12.0      # samples are marched only where |sdf| < band_factor / s + 1.8 voxels (empty-space skip)
  occupancy_every: 16    # iterations between refreshes of the near-surface occupancy grid
  log_every: 0           # iterations between log.csv rows (0 = auto: ~100 rows per run)
  checkpoint_every: 0    # iterations between checkpoints, to resume from (0 = auto: ~5 per run)
  render_test: true      # render the scene's test views into renders/test/ at the end
  render_chunk: 4096     # rays per chunk when rendering full images
  render_supersample: 2  # rays per pixel side of the test renders, averaged (the pixel's box filter, as in anti-aliased ground truth)
  seed: 0                # random seed (ray batches, jitter, network init)
  point_weight: 0.0      # weight of |f(p)| at the anchor points through the fine stage too (Geo-NeuS; configs/dtu.yaml); > 0 runs the `anchor_points` stage
  free_space_weight: 0.0  # weight of relu(voxel - f) on the camera-to-anchor-point segments (> 0 runs it too)
  anchor_points: sparse  # anchor points: sparse (SfM points, SparsePoints) | stereo (plane-sweep MVS, StereoPoints)
  anchor_batch: 8192     # anchor points and observations drawn per step
  resolution_start: 160  # grid resolution at iteration 0 (the initial SDF is resampled to it)
  resolution: 256        # final grid resolution after progressive upsampling
  upsample_at_frac: [0.75]  # fractions of the run at which the grid is upsampled (geometric steps to `resolution`; 20k: 15000)
  position_freqs: null   # positional-encoding frequencies of the position for the first (geometry) colour net; null = one per octave of the final grid, floor(log2(resolution)) - 2 (4 at 96^3, 6 at 256^3)
  geo_rgb_weight: 1.0    # weight of the RGB loss on the first colour net's output (the second gets 1)
  extra_weight: 1.0      # loss weight of the rays of the extra (3DGS-rendered) views
  extra_rays: 0.5        # rays a step from the extra views, a multiple of batch_rays, drawn on top of the batch_rays from the training views
  carry_over: true       # start from the previous stage's feature grid and colour nets (where shapes match)
  continue_fine: true    # from a fine SDF (cycle >= 2): keep its resolution and sharpness (no restart)
  mesh_fairing_tau: 4.0  # thin-plate fairing time (voxels^4 of the fine grid) of this stage's mesh, in place of mesh.fairing_tau (which the visual hull and the coarse mesh keep): twice the smoothing (a wavelength of 6 voxels to 0.02, 8 to 0.25, 12 to 0.75), see the README
sample_points:          # SamplePoints: mesh depth samples + sparse background points (stages/gaussians/config.py)
  init: mesh+colmap     # colmap = sparse points only, mesh = mesh samples only, mesh+colmap = both, random = n_random points in the bbox (no geometry)
  points_per_view: 5000  # mesh depth pixels sampled per training view (paper: ~5k per view)
  use_mask: true        # keep only depth pixels inside the view's object mask when it has one
  background_margin: 0.02  # sparse points count as background when farther than this from the mesh
  n_random: 10000       # random points inside the bbox: init=random, or init=colmap finding no sparse points
  seed: 0               # random seed of the pixel / random-point sampling
gaussians:              # TrainGaussians: standard 3DGS optimisation (stages/gaussians/config.py)
  iterations: 7000      # optimisation steps, one training view each
  sh_degree: 3          # maximum spherical-harmonics degree
  sh_increase_every_frac: 0.142857  # SH degree +1 every this fraction of the run (7k: 1000; 0 = full at once)
  sh_views_per_coefficient: 2.0  # active SH degree l capped at (l + 1)^2 <= training views / this: 5 views -> 0, 10 -> 1, 18 -> 2, 32 -> 3 (few views cannot pin down view dependence; bench/quality.py, README); the PLY keeps sh_degree's layout, higher bands zero; 0 = no cap
  init_opacity: 0.1     # opacity of freshly initialised Gaussians
  position_lr_init: 1.6e-4  # position learning rate at step 0 (times the scene extent)
  position_lr_final: 1.6e-6  # position learning rate at the last step (times the scene extent)
  feature_lr: 2.5e-3    # learning rate of the SH DC colour (higher orders use feature_lr / 20)
  opacity_lr: 0.05      # learning rate of the opacity logits
  scaling_lr: 5.0e-3    # learning rate of the log scales
  rotation_lr: 1.0e-3   # learning rate of the raw quaternions
  lambda_dssim: 0.2     # weight of D-SSIM in (1 - l) * L1 + l * D-SSIM
  flatten_weight: 0.0   # > 0: add this x mean of the smallest scales / extent (NeuSG L_scale) to the loss: flat Gaussians
  densify_from_frac: 0.0714286  # densification starts after this fraction of the run (7k: step 500)
  densify_until_frac: 0.5  # ... and stops at this fraction of the run (7k: step 3500)
  densify_every_frac: 0.0142857  # densify / prune period, a fraction of the run (7k: every 100 steps)
  densify_grad_threshold: 2.0e-4  # mean NDC-space gradient norm above which a Gaussian is cloned or split
  percent_dense: 0.01   # clone if max scale <= percent_dense * extent, else split
  opacity_reset_every_frac: 0.428571  # opacities -> min(o, 0.01) every this fraction (7k: 3000; 0 = never)
  min_opacity: 0.005    # prune Gaussians more transparent than this
  max_screen_size: 0.0  # after the first reset, prune Gaussians with a screen radius above this (px; 0 = off)
  max_world_size: 0.1   # after the first opacity reset, prune Gaussians larger than this times the extent
  max_gaussians: 0      # stop cloning/splitting once the model holds this many Gaussians (0 = no cap)
  backend: auto         # rasterizer: auto (gsplat on CUDA if installed, else torch), torch, reference, gsplat
  checkpoint_every: 0   # write checkpoint.pt every this many steps (0 = auto: ~5 per run)
  log_every: 0          # append a row to log.csv every this many steps (0 = auto: ~100 rows per run)
  seed: 0               # random seed
expand_poses:           # ExpandPoses: new camera poses from the training cameras (stages/poses.py)
  mode: spline          # spline = between the training cameras, perturb = jittered around them, parallax = spline at other elevations (cycle 2 swung the other way from cycle 1)
  n_views: 10           # number of new poses (paper: 10 novel renders per cycle)
  spline_orientation: interpolate  # interpolate = rotation spline, look_at = aim at centre
  closed_max_gap_deg: 90.0  # the cameras form a closed ring when no azimuth gap between them exceeds this
  perturb_sigma: 0.1    # std of the position noise, relative to the camera's distance from the centre
  parallax_deg: 10.0    # parallax: elevation change of the spline poses about the centre (alternately up, down); 20 loses the cow's 5-view 0.9x (bench/experiments.md, stop 43)
  max_elevation_deg: 80.0  # parallax: no new camera beyond this elevation above / below the horizon
  seed: 0               # random seed of the perturbation
novel_views:            # RenderNovelViews: 3DGS renders of the new poses (stages/gaussians/config.py)
  alpha_threshold: 0.5  # pixels with rendered alpha above this are object (masks/<name>.png with mask_coverage 0; the confidence terms' object pixels)
  write_masks: true     # also write masks/ (FineSDF can then use the rendered views with a mask loss)
  mask_coverage: 0.02   # > 0: masks/ hold the alpha as the object's coverage (FineSDF's edge_rays fit the fractional pixels to it), 0 below this and 1 above 1 - this; 0: alpha > alpha_threshold as 0 / 1 (bench/quality.py: 0.02 better in cycles 1 and 2, see the README)
  alpha_floor: 0.7      # with mask_coverage > 0, the coverage is (alpha - this) / (1 - this): at new poses the Gaussians' tails fatten the outline, this much alpha counts as none (bench/quality.py: 5 views 0.847x SDF-only against 0.881x at 0, README); 0 = the alpha itself
  max_translucent: 0.25 # with mask_coverage > 0, a view whose render is see-through inside (more than this share of the pixels over 2 px inside its outline below 1 - mask_coverage) gets alpha > alpha_threshold (5 views: 0.42-0.53 on DTU scan24, <= 0.10 on the synthetic shapes); 1 = never
  # per-pixel confidence (confidence/<name>.png, FineSDF's per-ray loss weight): the product of the terms on
  confidence_alpha: false  # weigh by the alpha's certainty |2 alpha - 1| (half-transparent edges count less)
  confidence_depth: 0.0  # > 0: weigh by exp(-(dz / this)^2 / 2), dz = 3DGS depth - the cycle's mesh depth (normalised units)
  confidence_angle_deg: 0.0  # > 0: weigh by exp(-(theta / this)^2 / 2), theta = angle to the nearest training camera's ray
  confidence_photo: 0.05  # > 0: weigh object pixels by exp(-(e / this)^2 / 2), e = |RGB| difference to the nearest training photos at the rendered point
  confidence_photo_views: 2  # training views (nearest in direction) confidence_photo compares with
  confidence_photo_radius: 1  # best match within this many pixels of the projection (tolerates the renders' ~1 px depth error)
  backend: auto         # rasterizer: auto (gsplat on CUDA if installed, else torch), torch, reference, gsplat
tsdf:                   # GaussianMesh: TSDF fusion of 3DGS depth, the 3DGS-only baseline mesh (stages/tsdf.py)
  resolution: 256       # cube root of the number of TSDF voxels in the scene bbox (as the SDF grids count); follows fine_sdf.resolution unless a config sets it (pipeline/config.py FOLLOWS): the 3DGS mesh at the SDF methods' grid
  sdf_trunc: 5.0        # truncation distance of the signed distance, in voxels (2DGS: 5)
  depth_trunc: 0.0      # ignore rendered depth beyond this (normalised units); 0 = farthest scene-bbox corner
  alpha_threshold: 0.8  # a pixel's depth is fused only where the rendered opacity exceeds this (drops rims)
  n_interpolated: 0     # extra poses spline-interpolated between training cameras (0 = training views only)
  crop_to_bbox: true    # drop triangles with a vertex outside the scene bbox (background Gaussians)
  min_weight: 1.0       # mesh only voxels observed (within the truncation band) by at least this many views
  backend: auto         # rasterizer: auto (gsplat on CUDA if installed, else torch), torch, reference, gsplat
evaluate:               # Evaluate: mesh vs GT mesh (world units of the source) and renders vs held-out views
  n_samples: 1000000    # points sampled (area-weighted) on each surface, after cropping
  seed: 0               # surface sampling seed
  crop: true            # cut both surfaces to the object bounds (scene.bbox padded by crop_padding) before sampling
  crop_padding: 0.05    # padding of the crop box, relative to the bbox size on each axis
  max_dist: 0.0         # DTU-style outlier cap (world units): larger distances are left out of the means; 0 = off
  thresholds_rel: [0.005, 0.01, 0.02]  # F-score thresholds as fractions of the GT bbox diagonal
  thresholds_abs: []    # extra F-score thresholds in world units (MobileBrick: [0.0025, 0.005] m)
  roughness_radius_rel: 0.05  # roughness (RMS of the bumps where the truth is smooth): bumps narrower than ~2x this fraction of the GT bbox diagonal count
  roughness_points: 20000  # roughness: samples of each surface in its local means (a random subset)
  observed_views: 1     # observed completeness / Chamfer: a GT sample counts when this many training views see it, unoccluded (DTU's observation masks); 0 = off
  lpips: true           # compute LPIPS when the `lpips` package (and its weights) is available
  lpips_net: alex       # LPIPS backbone: alex | vgg | squeeze
neusg:                  # NeuSG joint SDF + Gaussian optimisation (stages/neusg/config.py); the SDF side reads fine_sdf
  eikonal_weight: 0.1   # w_eik: replaces fine_sdf.eikonal_weight in the joint stage (NeuSG: 0.1)
  rgb_loss: l1          # L_rgb of the joint stage, replaces fine_sdf.rgb_loss (NeuSG, after NeuS: L1)
  pt_weight: 1.0        # w_pt of L_pt = mean |f(p_i)| (Gaussian centres onto the zero level set)
  scale_weight: 100.0   # w_scale of L_scale = mean |min_k s_ik| (flat Gaussians)
  align_weight: 1.0     # w_align of L_align = mean |1 - |n_i . grad f / |grad f||| (thin axis along the normal)
  pt_to_sdf: true       # L_pt updates the SDF grid (in the SDF steps)
  pt_to_gaussians: true # L_pt updates the Gaussian centres (in the Gaussian phases)
  align_to_sdf: false   # L_align also updates the SDF through its gradient (paper: no)
  align_to_gaussians: true  # L_align updates the Gaussian rotations (in the Gaussian phases)
  points_per_step: 0    # Gaussian centres drawn at random for L_pt / L_align per SDF step (0 = all)
  point_min_opacity: 0.0  # Gaussians more transparent than this give no L_pt / L_align (0 = all)
  gaussian_phase_every_frac: 0.2  # a Gaussian phase after every this fraction of fine_sdf.iterations (paper: 100k)
  gaussian_phase_steps_frac: 0.06  # Gaussian steps a phase, a fraction of fine_sdf.iterations (paper 30k; 0 = none)
  gaussian_position_lr_init: 1.6e-5  # centre learning rate at the first Gaussian step (times the extent)
  gaussian_position_lr_final: 1.6e-6  # centre learning rate at the last Gaussian step (times the extent)
  gaussian_scaling_lr: 5.0e-3  # learning rate of the log scales in the Gaussian phases
  gaussian_rotation_lr: 1.0e-3  # learning rate of the raw quaternions in the Gaussian phases
  gaussian_backend: auto  # rasterizer of the Gaussian phases: auto, torch, reference, gsplat
  seed: 0               # random seed (point draws, Gaussian view order)

cycle:                  # SurfaceSplatCycle
  cycles: 1             # number of SDF -> 3DGS -> SDF cycles (overridden by --cycles)
  neusg_constraints: false  # add NeuSG's L_pt / L_scale / L_align between fine SDF and the cycle's Gaussians

cluster:                # cluster submission (pipeline/cluster.py); never part of a signature
  backend: local        # local | slurm — run stages in the Luigi workers, or one Slurm job per stage (sbatch)
  partition: ""         # Slurm partition (--partition) of every job; empty = the cluster's default partition
  gpu_partition: ""     # partition of GPU stages (when gpus > 0); empty = partition
  cpus: 4               # CPUs of each job (--cpus-per-task)
  mem: 16G              # memory of each job (--mem); empty = the partition's default
  time: "04:00:00"      # wall-time limit of each job (--time; quote it, YAML reads 4:00:00 as a number)
  gpus: 1               # GPUs (--gpus) of GPU stages (SDF, 3DGS, novel views, TSDF, NeuSG); 0 = no GPU
  extra_flags: ""       # more sbatch flags for every job, shell-split (e.g. "--account=proj --qos=normal")
  overrides: {}         # {StageName: {cpus, mem, time, partition, gpus, extra_flags}}, e.g. {FineSDF: {mem: 32G}}
  poll_seconds: 10.0    # how often a waiting worker asks `scontrol show job` for the job's state
  python: ""            # Python interpreter on the compute nodes; empty = the one running Luigi
