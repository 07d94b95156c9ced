"""Files in and out: COLMAP models and dense arrays, images, H.264 video, Open3D."""
