# Test preset: a tiny demo scene and a few iterations per stage, so an end-to-end run takes seconds.
# Used by tests/ (and handy for smoke runs). Only the keys that differ from configs/default.yaml.
demo: {}
scene: {}
sparse: {}
coarse_sdf: {}
mesh: {}
fine_sdf: {}
sample_points: {}
gaussians: {}
expand_poses: {}
novel_views: {}
evaluate: {}
neusg: {}
