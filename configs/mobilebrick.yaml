# MobileBrick (10 training views, metric scale in metres): the paper's main benchmark.
# Point it at a scene exported in the NeRF/Blender or COLMAP layout with masks.
scene:
  n_train: 10
  background: white
evaluate:
  thresholds_abs: [0.0025, 0.005]   # MobileBrick F1 thresholds in metres (2.5 mm, 5 mm)
