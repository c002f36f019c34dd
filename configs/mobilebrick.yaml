# MobileBrick (10 training views, metric scale in metres): the paper's main benchmark.
# --scene is one sequence folder as the dataset ships it: image/*.jpg, mask/*.png, intrinsic/*.txt (3x3 K),
# pose/*.txt (4x4 camera-to-world, OpenCV), mesh/gt_mesh.ply (the ground truth Evaluate scores against).
scene:
  format: mobilebrick   # insist on the layout (a folder that is not a sequence is an error naming it)
  n_train: 10
  background: white
evaluate:
  thresholds_abs: [0.0025, 0.005]   # MobileBrick F1 thresholds in metres (2.5 mm, 5 mm)
