"""Data I/O for ctnerf-lite: scenes in, poses out, and a synthetic scene generator.

All axis conventions are converted here, once: inside the package a pose is a
camera-to-world 4x4 in OpenCV axes (x right, y down, z forward).
"""
from .readers import detect_format, load_scene, read_image
from .scene import Scene, SceneError, cv_to_gl, gl_to_cv, natural_key
from .synth import make_scene, render, trajectory, write_synthetic
from .writers import save_colmap_text, save_transforms, save_tum

__all__ = ["Scene", "SceneError", "load_scene", "detect_format", "read_image", "save_transforms",
           "save_colmap_text", "save_tum", "write_synthetic", "make_scene", "render", "trajectory",
           "gl_to_cv", "cv_to_gl", "natural_key"]
