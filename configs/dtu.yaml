# DTU (NeuS layout: cameras_sphere.npz, images/, mask/). Sparse-view protocol of RegNeRF / pixelNeRF:
# training views in the order 25, 22, 28, 40, 44, 48, 0, 8, 13 (first 3 for 3 views, first 5 for 5 views).
scene:
  format: dtu
  train_views: [25, 22, 28, 40, 44]
  test_views: [1, 2, 9, 10, 11, 12, 14, 15, 23, 24, 26, 27, 29, 30, 31, 32, 33, 34, 35, 41, 42, 43, 45, 46, 47]
  downscale: 4
  background: black
coarse_sdf:             # sparse views (bench/results/dtu_coarse.md): colour cannot explain what geometry must
  init: sphere          # the masks cannot carve the building (it fills every frame): a hull start gave 17.61 dB vs 19.82
  eikonal_weight: 0.0   # the settings the DTU bench was tuned and measured with ...
  sdf_second_moment: per_entry  # ... per-entry Adam ...
  lr_sdf: 0.005         # ... at its learning rate
  view_dependent: false # one colour per point: 5 views cannot tell view-dependent colour from wrong depth
  smooth_render: true   # Voxurf's smoothed SDF: the photo texture cannot carve voxel-sized grooves
  grad_smooth_sigma: 0.8  # ... blurred this much (the default 1.5 is tuned for the blurred gradient, not the rendered grid)
  tv_sdf_weight: 3.0    # 30x the default TV, flat where nothing is matched (96^3: 20.06 dB held out vs 19.48 at 1.0)
  point_weight: 0.1     # pin the surface to matched points (Geo-NeuS): the paper's normal priors are not shipped
  free_space_weight: 0.1  # ... and keep the camera-to-point segments empty (1.0 tunnels through the walls)
  anchor_points: stereo # the plane-sweep points (~190k on scan24) rather than the ~300 SfM points
fine_sdf:               # the anchor and the flat prior kept through the fine stage (5 views, dtu_cpu budgets: held-out 20.70 dB without, the facades blobs again)
  point_weight: 0.1     # the coarse stage's anchor ... (21.08 dB, the window rows back on the facades)
  free_space_weight: 0.1  # ... with its free space
  anchor_points: stereo # ... on the same plane-sweep points
  tv_sdf_weight: 3.0    # and its TV, flat where nothing is matched (21.16 dB; smooth_render on top: 21.19)
sparse:
  max_image_size: 800   # SIFT at half resolution: the epipolar matcher costs ~8 s per pair at full size on CPU
evaluate:
  max_dist: 20.0        # DTU-style outlier cap in millimetres
