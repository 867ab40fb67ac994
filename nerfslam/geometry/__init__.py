"""Cameras, rigid and similarity transforms, projection and trajectory alignment."""

from nerfslam.geometry.camera import Intrinsics

__all__ = ["Intrinsics"]
