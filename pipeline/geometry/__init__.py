"""Cameras (OpenCV axes, world-to-camera R, t), rigid and similarity transforms, ray
casting: the geometry every stage and renderer shares."""
