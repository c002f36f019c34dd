"""3D Gaussian Splatting: spherical harmonics, differentiable rasterizer, Gaussian model and training."""
