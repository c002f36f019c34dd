"""Results in the source scene's world frame and exports for other tools (meshes, splats, cameras)."""
