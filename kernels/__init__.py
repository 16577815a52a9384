"""warp kernels (no torch here)."""
