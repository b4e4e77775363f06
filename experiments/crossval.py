"""4-fold leave-one-day-out cross-validation of the whole pipeline (the paper's protocol).

    python -m experiments.crossval --config=configs/pipeline.py \
        [--config.data.annotations=DIR/annotations/mvor.json] [--workdir=outputs/crossval]

Without ``data.annotations`` a 4-day synthetic operating room (``config.synthetic``) is
generated once and reused.
"""

import pathlib

from experiments import cli, datasets, figures, runs
from mvpose_jax import pipeline
from mvpose_jax.files import write_json


def run_crossval(config, workdir: str | None = None) -> dict:
    """Leave-one-day-out cross-validation of the whole pipeline (the paper's 4 folds).

    Args:
      config: the pipeline config (``configs/pipeline.py``); the dataset is
        ``config.data.annotations``, or, when that is empty, the synthetic one of
        ``config.synthetic``; ``config.crossval.max_frames_per_day`` (0 = all) caps each
        day's frames.

    For each day: the prior and part lengths are fitted on the other days, the pipeline runs
    on the held-out day (``fold_<day>/``). The training days' single-view skeletons come from
    one shared pass (``front/``). The pooled metrics score all folds' predictions together;
    per-fold metrics are kept beside them.
    """
    workdir = pathlib.Path(workdir or config.output)
    if config.data.annotations:
        ds = pipeline.open_dataset(config.data.annotations, config.data.root, config.data.days)
    else:
        ds = pipeline.open_dataset(str(datasets.synthetic_dataset(config.synthetic)))
    days = ds.days
    if len(days) < 2:
        raise ValueError(f"cross-validation needs at least 2 days, the dataset has {days}")
    cap = int(config.crossval.max_frames_per_day)
    by_day = {d: ds.split([d]).frame_ids[: cap or None] for d in days}
    pl = runs.build_pipeline(config)
    folds, records = {}, []
    for d in days:
        train_days = [x for x in days if x != d]
        print(f"[crossval] fold: test day {d}, train days {train_days}")
        test_ds = ds.subset(by_day[d])
        train_ds = ds.subset(f for x in train_days for f in by_day[x])
        fold_dir = workdir / f"fold_{d}"
        m = runs.train_and_test(
            pl,
            train_ds,
            test_ds,
            fold_dir,
            config,
            train_dir=workdir / "front",
            progress=bool(config.runner.progress),
        )
        m["train_days"], m["test_day"] = train_days, d
        folds[str(d)] = runs.short_metrics(m)
        print(pipeline.format_report(m, f"fold: test day {d}"))
        records += [
            r for r in pipeline.collect_results(fold_dir) if r["frame_id"] in set(by_day[d])
        ]
    tested = ds.subset(r["frame_id"] for r in records)
    pooled = pipeline.evaluate_records(tested, records, workdir)
    pooled["folds"] = folds
    pooled["config"] = config.to_dict()
    pooled["figures"] = figures.make_figures(
        tested, records, workdir, pooled, num_frames=int(config.figures.num_frames)
    )
    write_json(workdir / "metrics.json", runs.short_metrics(pooled))
    print(
        pipeline.format_report(
            pooled, f"{len(days)}-fold leave-one-day-out cross-validation (pooled over folds)"
        )
    )
    return pooled


if __name__ == "__main__":
    cli.run_script(run_crossval, "configs/pipeline.py", "outputs/crossval", "output folder")
