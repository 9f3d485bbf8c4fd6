"""COLMAP: read sparse models, convert them into the MVSNet scene layout, and make them from
photos (structure from motion through the optional ``pycolmap``).

Modules, one idea each:

- :mod:`.model`: the data (camera models, cameras, images, points, quaternions);
- :mod:`.formats`: the text and binary readers (``read_model``);
- :mod:`.conversion`: an undistorted model + its images -> ``images/``, ``cams/``, ``pair.txt``
  (per-view depth ranges, view selection, optional metric scale);
- :mod:`.sfm`: photos -> features, matches, incremental mapping, undistortion -> conversion;
- :mod:`.cli`: ``python -m ctmvs_jax.data.colmap`` for both.

The names below are re-exported here (``from ctmvs_jax.data import colmap; colmap.convert(...)``).
"""

from .conversion import (ConversionResult, camera_distance_scale, check_observations, convert,
                         depth_ranges, float32_pixel_error, image_paths, observation_depths,
                         observations, pinhole_intrinsic, scaled_model, view_selection)
from .formats import (MODEL_FILES, POINT2D_DTYPE, read_cameras_binary, read_cameras_text,
                      read_images_binary, read_images_text, read_model, read_points3d_binary,
                      read_points3d_text)
from .model import (CAMERA_MODEL_IDS, CAMERA_MODELS, CameraModel, ColmapCamera, ColmapImage,
                    ColmapModel, Points3D, UnsupportedCameraError, qvec_to_rotmat, rotmat_to_qvec)
from .sfm import (CAMERA_MODES, EXHAUSTIVE_MAX_IMAGES, GUIDED_MATCHING, PEAK_THRESHOLD, SfmError, SfmResult,
                  reconstruct, require_pycolmap)
from .cli import main

__all__ = [
    "CameraModel", "CAMERA_MODELS", "CAMERA_MODEL_IDS", "ColmapCamera", "ColmapImage", "Points3D",
    "ColmapModel", "UnsupportedCameraError", "qvec_to_rotmat", "rotmat_to_qvec", "MODEL_FILES",
    "POINT2D_DTYPE", "read_model", "read_cameras_text", "read_cameras_binary", "read_images_text",
    "read_images_binary", "read_points3d_text", "read_points3d_binary", "pinhole_intrinsic",
    "observations", "observation_depths", "check_observations", "depth_ranges", "view_selection",
    "float32_pixel_error", "image_paths", "camera_distance_scale", "scaled_model",
    "ConversionResult", "convert", "CAMERA_MODES", "EXHAUSTIVE_MAX_IMAGES", "GUIDED_MATCHING", "PEAK_THRESHOLD",
    "SfmError", "SfmResult",
    "reconstruct", "require_pycolmap", "main",
]
