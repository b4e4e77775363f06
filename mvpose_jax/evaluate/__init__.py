"""Evaluation protocols: MVOR's 2D PCK, 3D part error by supporting views, 3D detection AP.

- :mod:`~mvpose_jax.evaluate.results`: the ground truth and the result lists, read and built.
- :mod:`~mvpose_jax.evaluate.pck`: MVOR's 2D PCK; 2D person detection and its operating point.
- :mod:`~mvpose_jax.evaluate.pck_bootstrap`: bootstrap intervals of a 2D PCK over test
  images, alone and paired.
- :mod:`~mvpose_jax.evaluate.ceilings`: detections built from the truth (the truth itself, the
  best skeleton of given candidates), the ceilings of a 2D PCK result.
- :mod:`~mvpose_jax.evaluate.failures`: where the 2D PCK loses its points (unmatched people,
  neighbours' skeletons, joints on the other side or on a neighbour).
- :mod:`~mvpose_jax.evaluate.match3d`: 3D skeletons matched by head and neck distance.
- :mod:`~mvpose_jax.evaluate.part_errors`: 3D part error by supporting views (Table 2).
- :mod:`~mvpose_jax.evaluate.paired`: errors of several prediction sets on the same matched
  skeletons, with paired bootstrap intervals.
- :mod:`~mvpose_jax.evaluate.detection3d`: 3D detection precision-recall and AP (one
  matcher for the predictions files and the prior's fused detections).
- :mod:`~mvpose_jax.evaluate.ranking`: average precision of a ranking.
- :mod:`~mvpose_jax.evaluate.cli`: ``python -m mvpose_jax.evaluate pck2d|errors3d|detect3d``.
"""

from mvpose_jax.evaluate.ceilings import (
    TRUTH_ORDERS,
    best_candidate_detections,
    truth_detections,
)
from mvpose_jax.evaluate.cli import main
from mvpose_jax.evaluate.detection3d import (
    detect3d,
    detection_pr,
    format_detect3d,
    match_detections3d,
    precision_at_recall,
)
from mvpose_jax.evaluate.failures import NEIGHBOUR_CAUSES, format_failures, pck_failures
from mvpose_jax.evaluate.match3d import MAX_DIST_MM, match_frame3d
from mvpose_jax.evaluate.paired import (
    PAIRED_GROUPS,
    error_intervals,
    error_spread,
    median_difference,
    paired_errors3d,
    truth_paired_errors3d,
)
from mvpose_jax.evaluate.part_errors import ERROR_PARTS, MVOR_PARTS, errors3d, format_errors3d
from mvpose_jax.evaluate.pck import (
    PCK_COLUMNS,
    annotated_joints,
    best_operating_point,
    best_pck_operating_point,
    box_coverage,
    detect2d,
    format_pck,
    keypoint_box,
    match_detection,
    pck2d,
    pck_per_joint,
    person_size,
)
from mvpose_jax.evaluate.pck_bootstrap import (
    PCK_INTERVAL_COLUMNS,
    pck_by_size,
    pck_differences,
    pck_intervals,
)
from mvpose_jax.evaluate.ranking import average_precision
from mvpose_jax.evaluate.results import (
    coco17_to_mvor10_eval,
    detections_from_arrays,
    parse_keypoints3d,
    predictions3d_from_arrays,
)

__all__ = [
    "ERROR_PARTS",
    "MAX_DIST_MM",
    "MVOR_PARTS",
    "NEIGHBOUR_CAUSES",
    "PAIRED_GROUPS",
    "PCK_COLUMNS",
    "PCK_INTERVAL_COLUMNS",
    "TRUTH_ORDERS",
    "average_precision",
    "best_candidate_detections",
    "best_operating_point",
    "best_pck_operating_point",
    "box_coverage",
    "coco17_to_mvor10_eval",
    "detect2d",
    "detect3d",
    "detection_pr",
    "detections_from_arrays",
    "error_intervals",
    "error_spread",
    "errors3d",
    "format_detect3d",
    "format_errors3d",
    "format_failures",
    "format_pck",
    "keypoint_box",
    "main",
    "match_detection",
    "match_detections3d",
    "match_frame3d",
    "median_difference",
    "paired_errors3d",
    "parse_keypoints3d",
    "pck2d",
    "pck_differences",
    "pck_failures",
    "annotated_joints",
    "pck_by_size",
    "pck_intervals",
    "pck_per_joint",
    "person_size",
    "precision_at_recall",
    "truth_paired_errors3d",
    "predictions3d_from_arrays",
    "truth_detections",
]
