"""`make demo`: synthetic OR → shipped models → pipeline → paper-style tables and figures.

python -m experiments.demo [--config=configs/demo.py[:smoke]] [--workdir=outputs/demo]
"""

import pathlib
import time

from experiments import cli, datasets, figures, runs
from mvpose_jax import pictorial, pipeline
from mvpose_jax.files import write_json


def run_demo(config, workdir: str | None = None) -> dict:
    """``make demo``: synthetic OR → shipped models → pipeline on the test day → tables."""
    t_all = time.perf_counter()
    workdir = pathlib.Path(workdir or config.output)
    print(
        f"[demo] 1/4 rendering a synthetic operating room ({config.synthetic.frames} frames, "
        f"{config.synthetic.days} days) into {config.synthetic.out}"
    )
    ann = datasets.synthetic_dataset(config.synthetic)
    ds = pipeline.open_dataset(str(ann))
    train_ds = ds.split([int(d) for d in config.train_days]) if config.train_days else None
    test_ds = ds.split([int(d) for d in config.test_days])
    fitted = (
        f"the prior and part lengths fitted on days {list(config.train_days)} "
        f"({len(train_ds)} frames)"
        if train_ds is not None
        else "the shipped prior"
    )
    print(
        f"[demo] 2/4 loading the shipped models, {fitted}; test days "
        f"{list(config.test_days)} ({len(test_ds)} frames)"
    )
    models, notes = {}, []
    try:
        pipeline.resolve_asset(config.pipeline.models.pictorial)
    except FileNotFoundError as exc:
        # Documented degradation: without trained pictorial-structures parameters the
        # single-view stage is the per-part argmax baseline (one skeleton per view).
        models["pictorial_params"] = pictorial.argmax_params()
        notes.append(
            f"{exc}: single-view skeletons come from the per-part argmax baseline "
            "(one skeleton per view), NOT the trained 3D pictorial structures"
        )
        print(f"[demo] {notes[-1]}")
    try:
        pl = runs.build_pipeline(config.pipeline, **models)
    except FileNotFoundError as exc:
        raise FileNotFoundError(
            f"{exc}. The demo uses the models shipped in mvpose_jax/assets (detector: "
            "experiments/train_detector.py with configs/detector.py:shipped; pictorial "
            "parameters: experiments/single_view.py); point --config.pipeline.models.detector "
            "/ .pictorial at your own to use others"
        ) from None
    print("[demo] 3/4 running the pipeline on the test frames")
    metrics = runs.train_and_test(
        pl,
        train_ds,
        test_ds,
        workdir,
        config.pipeline,
        progress=bool(config.pipeline.runner.progress),
    )
    print("[demo] 4/4 figures")
    metrics["figures"] = figures.run_figures(
        test_ds, workdir, metrics, num_frames=int(config.figures.num_frames)
    )
    metrics["seconds_total"] = time.perf_counter() - t_all
    metrics["notes"] = notes
    metrics["config"] = config.to_dict()
    write_json(workdir / "metrics.json", runs.short_metrics(metrics))
    print()
    print(
        pipeline.format_report(
            metrics, f"mvpose_jax demo: synthetic OR, test day {list(config.test_days)}"
        )
    )
    for note in notes:
        print(f"NOTE: {note}")
    print(f"\nfigures: {', '.join(metrics['figures'])}")
    print(f"metrics: {workdir / 'metrics.json'}   total {metrics['seconds_total']:.0f} s")
    return metrics


if __name__ == "__main__":
    cli.run_script(run_demo, "configs/demo.py", None, "output folder (default: config.output)")
