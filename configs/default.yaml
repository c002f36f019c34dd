# Every configuration key of the pipeline, with its default (paper settings at full size) and a one-line comment.
# A run merges: this file <- --config FILE(s) <- --set key.path=value. Unknown keys are an error.
# Each section is read by one stage as a typed dataclass; a stage's cache signature covers only its sections.

device: auto            # auto | cpu | cuda | cuda:N — where torch stages run (not part of any signature)

scene:                  # PrepareScene: loading and normalising the source scene (stages/scene/config.py)
  format: auto          # auto | dtu | blender | ingp | colmap — source layout; auto detects it
  train_views: null     # list of view indices for training (e.g. DTU 3-view [25, 22, 28]); null = by n_train / all
  n_train: null         # number of training views chosen evenly when train_views is null; null = all non-test views
  test_views: null      # list of held-out view indices; null = the format's test split / views not used for training
  n_test: null          # cap on the number of held-out views (evenly spaced); null = all
  downscale: 1          # integer image downscale factor
  background: white     # white | black | none — composite images over this colour where a mask/alpha exists
  bbox_padding: 0.05    # relative padding of the object bounding box

demo:                   # the built-in synthetic `demo` scene (stages/scene/demo.py)
  resolution: 96        # image width = height in pixels
  n_train: 10           # training views on a ring around the object
  n_test: 20            # held-out views on a second, offset ring
  focal: 1.2            # focal length relative to the image width
  radius: 3.0           # camera distance from the object centre
  elevation: 25.0       # mean camera elevation in degrees
  seed: 0               # texture / jitter seed (the scene is deterministic)

sparse:                 # SparsePoints: pycolmap SIFT + matching + triangulation with known poses
  max_image_size: 1600  # SIFT on images downscaled to at most this many pixels (longest side)
  max_num_features: 8192  # SIFT features per image
  min_tri_angle: 1.5    # minimum triangulation angle in degrees
  max_reproj_error: 4.0 # maximum reprojection error in pixels for a triangulated point

coarse_sdf: {}          # CoarseSDF (stages/sdf/config.py) — filled by the SDF stage
mesh: {}                # ExtractMesh (stages/sdf/config.py)
fine_sdf: {}            # FineSDF (stages/sdf/config.py)
sample_points: {}       # SamplePoints (stages/gaussians/config.py)
gaussians: {}           # TrainGaussians (stages/gaussians/config.py)
expand_poses: {}        # ExpandPoses (stages/poses.py)
novel_views: {}         # RenderNovelViews (stages/gaussians/config.py)
evaluate: {}            # Evaluate (stages/evaluate/config.py)
neusg: {}               # NeuSG joint optimisation (stages/neusg/config.py)

cycle:                  # SurfaceSplatCycle
  cycles: 1             # number of SDF -> 3DGS -> SDF cycles (overridden by --cycles)
  neusg_constraints: false  # add NeuSG's L_pt / L_scale / L_align between fine SDF and the cycle's Gaussians

cluster: {}             # cluster submission (pipeline/cluster.py)
