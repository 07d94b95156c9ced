"""Synthetic captures with ground truth: poses, depth and separate novel test views."""

from .object_scene import generate_object
from .scene import generate

__all__ = ["generate", "generate_object"]
