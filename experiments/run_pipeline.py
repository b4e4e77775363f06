"""The whole pipeline on any MVOR-layout dataset: predictions, metrics.json, figures.

    python -m experiments.run_pipeline --config=configs/pipeline.py \
        --config.data.annotations=DIR/annotations/mvor.json [--config.data.root=DIR] \
        [--config.data.train_days=1] [--config.output=outputs/pipeline]

Without ``data.train_days`` the shipped prior and the refinement's default part lengths are
used, so a recording without annotations (``python -m mvpose_jax.data.importer``) runs as
it is; metrics are computed where the dataset has the truth they need. Interrupted runs
continue where they stopped (``results.jsonl`` in the output folder); failed frames are
counted and listed in ``errors.json``, and a run in which every frame failed exits with
status 1 and its first error.
"""

import pathlib

import jax

from experiments import cli, figures, runs
from mvpose_jax import distributed, pipeline
from mvpose_jax.files import write_json


def run_experiment(config, workdir: str | None = None) -> dict:
    """``experiments/run_pipeline.py``: the pipeline on ``config.data`` with metrics.

    With ``data.train_days`` set, the prior and part lengths are fitted on those days and
    the remaining days (or ``data.days``) are the test frames; otherwise the models of
    ``config.models`` are used as they are (by default the shipped ones, prior included).

    Raises:
      mvpose_jax.pipeline.FramesFailedError: every frame failed (the command line prints
        the first error and exits with status 1).
    """
    distributed.initialize_distributed(config.distributed)
    workdir = pathlib.Path(workdir or config.output)
    ds = pipeline.open_dataset(config.data.annotations, config.data.root)
    train_days = [int(d) for d in config.data.train_days]
    test_days = [int(d) for d in (config.data.days or [d for d in ds.days if d not in train_days])]
    if not test_days:
        raise ValueError(
            f"no test days: the dataset has days {ds.days} and train_days {train_days}"
        )
    test_ds = ds.split(test_days)
    train_ds = ds.split(train_days) if train_days else None
    if config.data.max_frames:
        keep = set(test_ds.frame_ids[: int(config.data.max_frames)])
        test_ds = test_ds.subset(keep)
    pl = runs.build_pipeline(config)
    metrics = runs.train_and_test(
        pl, train_ds, test_ds, workdir, config, progress=bool(config.runner.progress)
    )
    if jax.process_index() == 0:
        metrics["dataset"] = {
            "annotations": str(config.data.annotations),
            "test_days": test_days,
            "train_days": train_days,
        }
        metrics["figures"] = figures.run_figures(
            test_ds, workdir, metrics, num_frames=int(config.figures.num_frames)
        )
        metrics["config"] = config.to_dict()
        write_json(workdir / "metrics.json", runs.short_metrics(metrics))
        print(
            pipeline.format_report(
                metrics, f"Pipeline on {config.data.annotations} (days {test_days})"
            )
        )
    return metrics


if __name__ == "__main__":
    cli.run_script(
        run_experiment, "configs/pipeline.py", None, "output folder (default: config.output)"
    )
