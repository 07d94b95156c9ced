"""3D Gaussian Splatting (Kerbl et al. 2023): projection, SH, the CPU rasterizer kernels
(numba) with the gsplat backend behind one function, losses, the trainer, the .ply format."""
