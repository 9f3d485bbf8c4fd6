"""Point-cloud and depth-map metrics (numpy + scipy, no JAX, so evaluation workers start fast).

Modules:
  dtu        the official DTU protocol (:func:`dtu_evaluate`, :func:`evaluate_dtu_scans` in
             parallel), the SampleSet readers.
  tnt        the Tanks-and-Temples F-score (:func:`tnt_fscore`).
  tnt_toolbox  the official T&T protocol (:func:`evaluate_tnt_scene`): the toolbox's crop
             JSON / trans / .log readers, polygon crop, trajectory RANSAC, ICP with scale,
             ``EvaluateHisto``.
  depth      depth-map errors against GT depth (:func:`depth_errors`).
  neighbors  KD-tree nearest distances and the DTU thinning (:func:`reduce_points`).
  report     the paper's DTU tables, Markdown and ``{name}.json`` / ``.md`` files.

Point clouds are read with :func:`ctmvs_jax.ply.read_ply`. Units are those of the clouds (mm
for DTU).
"""

from .depth import depth_errors
from .dtu import (DTU_TEST_SCANS, DTUSampleSet, dtu_evaluate, dtu_ply_name, evaluate_dtu_scans,
                  load_dtu_gt_points, load_dtu_sample_set, obs_mask_lookup)
from .neighbors import nearest_distances, reduce_points, spatial_order
from .report import format_dtu_table, format_results_markdown, mean_dtu_results, save_results
from .tnt import FScore, fscore_from_distances, tnt_fscore, voxel_downsample
from .tnt_toolbox import (TNT_TRAINING_TAU, CropVolume, ICPResult, TNTFormatError,
                          align_trajectory, camera_centres, estimate_similarity, evaluate_histo,
                          evaluate_tnt_scene, icp_similarity, ransac_similarity, read_alignment,
                          read_crop_volume, read_trajectory, refine_registration,
                          tnt_toolbox_evaluate, toolbox_files, write_trajectory)

__all__ = [
    "DTU_TEST_SCANS", "DTUSampleSet", "dtu_evaluate", "dtu_ply_name", "evaluate_dtu_scans",
    "load_dtu_gt_points", "load_dtu_sample_set", "obs_mask_lookup", "depth_errors",
    "nearest_distances", "reduce_points", "spatial_order", "format_dtu_table",
    "format_results_markdown", "mean_dtu_results", "save_results", "FScore", "tnt_fscore",
    "voxel_downsample", "fscore_from_distances", "TNT_TRAINING_TAU", "CropVolume", "ICPResult",
    "TNTFormatError", "align_trajectory", "camera_centres", "estimate_similarity",
    "evaluate_histo", "evaluate_tnt_scene", "icp_similarity", "ransac_similarity",
    "read_alignment", "read_crop_volume", "read_trajectory", "refine_registration",
    "tnt_toolbox_evaluate", "toolbox_files", "write_trajectory",
]
