"""ctnerf-lite: CT-NeRF, incremental radiance field and camera poses from RGB only."""
from .config import PRESETS, Config, default_preset, get_config
from .ctnerf import (
    MLPField, SceneBox, Sim3, TriPlaneField, align_sim3, backproject, c2f_weights, compose_update, composite,
    depth_error, distortion_loss, draw_correspondences, fit_field, make_field, photometric_loss, pixel_grid,
    pixel_rays, pose_errors, positional_encoding, project, psnr, render_image, render_rays, reproject,
    reprojection_error, reprojection_loss, rotation_error_deg, sample_depths, se3_exp, select_sparse, so3_exp,
    so3_log, ssim,
)
from .matchers import MatcherUnavailable, cached_match, match

__version__ = "0.1.0"
