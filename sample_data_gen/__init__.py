"""Synthetic captures with ground truth: poses, depth and separate novel test views."""

from .scene import generate

__all__ = ["generate"]
