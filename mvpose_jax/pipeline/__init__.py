"""The whole method as one function of multi-view RGB-D frames, and its resumable runner.

* :mod:`~mvpose_jax.pipeline.frames` — :class:`FrameInput`, :func:`check_frame`,
  :func:`open_dataset`, :func:`load_frame`.
* :mod:`~mvpose_jax.pipeline.core` — :class:`Pipeline` (detector → pictorial structures →
  prior → fusion → refinement) and :func:`score_map_energy_config`.
* :mod:`~mvpose_jax.pipeline.runner` — :func:`run_dataset` / :func:`run_batch` (durable,
  resumable; :class:`FramesFailedError` when no frame has a result), :class:`ResultsWriter`,
  :func:`collect_results`.
* :mod:`~mvpose_jax.pipeline.results` — the result files (:func:`export_predictions`) and
  their scores where the dataset has truth (:func:`evaluate_records`; :func:`format_report`
  in :mod:`~mvpose_jax.pipeline.report`).
* :mod:`~mvpose_jax.pipeline.assets` — model paths (:func:`resolve_asset`) and what a
  shipped prior was fitted with (:func:`prior_model_mismatch`).
* :mod:`~mvpose_jax.pipeline.training` — :func:`fit_prior` and :func:`gt_part_lengths` from
  training results.

The stages, the result format and the runner are described in docs/pipeline.md.
"""

from mvpose_jax.pipeline.assets import (
    PROVENANCE_NAME,
    asset_digest,
    prior_model_mismatch,
    resolve_asset,
)
from mvpose_jax.pipeline.core import (
    STAGES,
    Pipeline,
    StageTimes,
    refine_rows,
    score_map_energy_config,
)
from mvpose_jax.pipeline.frames import (
    MIN_DEPTH_SHARE,
    FrameInput,
    check_frame,
    depth_share,
    format_view_quality,
    load_frame,
    open_dataset,
    sub_rig,
    view_quality,
)
from mvpose_jax.pipeline.report import failure_line, format_change, format_report
from mvpose_jax.pipeline.results import (
    ERRORS_NAME,
    evaluate_records,
    export_predictions,
    truth_present,
)
from mvpose_jax.pipeline.runner import (
    RESULTS_NAME,
    FramesFailedError,
    ResultsWriter,
    RunSummary,
    collect_results,
    latest_records,
    read_results,
    results_path,
    run_batch,
    run_dataset,
)
from mvpose_jax.pipeline.training import fit_prior, gt_part_lengths, prior_training_set

__all__ = [
    "ERRORS_NAME",
    "MIN_DEPTH_SHARE",
    "PROVENANCE_NAME",
    "RESULTS_NAME",
    "STAGES",
    "FrameInput",
    "FramesFailedError",
    "Pipeline",
    "ResultsWriter",
    "RunSummary",
    "StageTimes",
    "asset_digest",
    "check_frame",
    "depth_share",
    "collect_results",
    "evaluate_records",
    "export_predictions",
    "failure_line",
    "format_change",
    "fit_prior",
    "format_report",
    "format_view_quality",
    "gt_part_lengths",
    "latest_records",
    "load_frame",
    "open_dataset",
    "prior_model_mismatch",
    "prior_training_set",
    "read_results",
    "refine_rows",
    "resolve_asset",
    "results_path",
    "run_batch",
    "run_dataset",
    "score_map_energy_config",
    "sub_rig",
    "truth_present",
    "view_quality",
]
