"""Pipeline runs of the experiments: the pipeline of a config, training on some frames and
testing on others, and the metrics they write."""

from __future__ import annotations

import pathlib
import time

from mvpose_jax import distributed, pipeline


def build_pipeline(config, **models):
    """A :class:`Pipeline` for ``config`` (the whole pipeline config), reporting skipped
    stages on stdout."""
    pl = pipeline.Pipeline(config, **models)
    for stage, why in pl.skipped.items():
        print(f"[pipeline] stage {stage!r} skipped: {why}")
    return pl


def prior_mismatch(pl) -> list[str]:
    """Lines on the pipeline's models that its loaded prior was not fitted with (a forest
    judges the skeletons of the chain it was fitted on; ``experiments/fit_prior.py`` refits
    the shipped one); empty when they agree or when it cannot tell."""
    paths = pl.model_paths
    if paths["prior"] is None:
        return []
    models = {k: paths[k] for k in ("detector", "pictorial") if paths[k] is not None}
    lines = pipeline.prior_model_mismatch(paths["prior"], **models)
    if lines:
        lines.append(
            f"the prior {paths['prior']} may misjudge these skeletons: refit it "
            "(python -m experiments.fit_prior --config=configs/fit_prior.py) or give "
            "data.train_days"
        )
    return lines


def train_and_test(
    pl, train_ds, test_ds, workdir, config, *, progress: bool = True, train_dir=None
) -> dict:
    """Fits the prior (and part lengths) on ``train_ds``, runs ``test_ds``, evaluates.

    Args:
      pl: the pipeline.
      train_ds: the training frames, or None to keep the pipeline's forest and part lengths.
      test_ds: the test frames.
      workdir: the test run's folder.
      config: the pipeline config.
      train_dir: where the training frames' single-view skeletons are (or go): a results
        folder of runs with ``prior=False, refine=False``; default ``workdir/train``. Frames
        already there are reused, so folds of a cross-validation share one pass.

    Returns:
      :func:`mvpose_jax.pipeline.evaluate_records`'s metrics (None where the test frames
      lack the truth) with ``run`` (timings, counts, failed frames, where the prior came
      from), ``stage_seconds`` and ``skipped_stages``. Failed frames are counted on stdout
      with the file that lists their errors.

    Raises:
      mvpose_jax.pipeline.FramesFailedError: every training or every test frame failed.
    """
    workdir = pathlib.Path(workdir)
    train_dir = workdir / "train" if train_dir is None else pathlib.Path(train_dir)
    info = {}
    prior_ok = True  # False: the training frames gave no prior, the test frames run without
    t0 = time.perf_counter()
    if train_ds is None and pl.use_prior:
        info["prior"] = pl.model_paths["prior"] or "given"
        info["prior_notes"] = prior_mismatch(pl)
        for line in info["prior_notes"]:
            print(f"[pipeline] note: {line}")
    if train_ds is not None and pl.use_prior:
        prior_ok = _fit_prior(pl, train_ds, train_dir, config, info, progress=progress)
    if train_ds is not None and pl.use_refine and not len(config.refine.part_lengths):
        if pipeline.truth_present(train_ds)["3d"]:
            pl.set_part_lengths(pipeline.gt_part_lengths(train_ds))
        else:
            print("[pipeline] the training frames have no 3D truth: default part lengths")
        info["part_lengths_mm"] = pl.part_lengths.round(1).tolist()
    info["seconds_train"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    extra = {} if prior_ok else {"prior": False}
    summary = pipeline.run_dataset(
        pl, test_ds, workdir, progress=progress, resume=bool(config.runner.resume), **extra
    )
    distributed.barrier("test_frames")
    info["seconds_test"] = time.perf_counter() - t0
    info["frames_run"] = summary.frames_run
    info["frames_resumed"] = summary.frames_done_before
    records = pipeline.collect_results(workdir)
    metrics = pipeline.evaluate_records(test_ds, records, workdir)
    if metrics["num_failed_frames"]:
        first = next(r for r in records if r["frame_id"] == metrics["failed_frames"][0])
        print(
            f"[pipeline] {pipeline.failure_line(metrics)}; first, frame {first['frame_id']}: "
            f"{first['error']}"
        )
    metrics["run"] = info
    metrics["stage_seconds"] = dict(pl.times.seconds)
    metrics["skipped_stages"] = dict(pl.skipped)
    if not prior_ok:
        metrics["skipped_stages"]["prior"] = info["prior_skipped"]
    return metrics


def _fit_prior(pl, train_ds, train_dir, config, info: dict, *, progress: bool) -> bool:
    """Runs the training frames without prior and refinement (frames already in
    ``train_dir`` are reused), fits the prior on their skeletons and sets it on ``pl``;
    records what happened in ``info``. Returns False where the forest could not be fitted."""
    s = pipeline.run_dataset(pl, train_ds, train_dir, progress=progress, prior=False, refine=False)
    if s.frames_failed:
        print(f"[pipeline] training frames: {s.failure_note()}")
    info["train_frames_failed"] = s.frames_failed
    distributed.barrier("train_skeletons")  # every process's share is on disk
    wanted = set(train_ds.frame_ids)
    train_recs = [r for r in pipeline.collect_results(train_dir) if r["frame_id"] in wanted]
    try:
        forest, info["prior_training"] = pipeline.fit_prior(
            train_recs, train_ds, config.prior.forest
        )
        pl.set_forest(forest)
    except ValueError as exc:
        # Documented degradation: a training set the forest cannot learn from (no
        # skeletons, or only one class) runs the test frames without the prior.
        info["prior_skipped"] = str(exc)
        print(f"[pipeline] prior not trained, test frames run without it: {exc}")
        return False
    info["prior"] = f"fitted on {len(train_ds)} training frames"
    return True


def short_metrics(m: dict) -> dict:
    """Metrics without the long per-prediction lists (kept in the evaluate outputs)."""
    out = dict(m)
    for key in ("detect3d", "detect3d_initial"):
        if out.get(key) is not None:
            out[key] = {
                k: v
                for k, v in out[key].items()
                if k not in ("precision", "recall", "scores", "tp")
            }
    return out
