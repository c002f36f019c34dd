# CPU demo preset: the built-in `demo` scene, one full SurfaceSplat cycle in <= 10 minutes on 2 cores.
# Only the keys that differ from configs/default.yaml.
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
