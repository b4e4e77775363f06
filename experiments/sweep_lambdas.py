"""(lambda1, lambda2) grid search on 50 frames by vmap, chosen by mean 3D error; heat map.

    python -m experiments.sweep_lambdas --config=configs/sweep_lambdas.py[:smoke] \
        [--workdir=outputs/sweep_lambdas]
"""

import json
import pathlib

import numpy as np
from absl import app, flags
from ml_collections import config_flags

from mvpose_jax import runtime

_CONFIG = config_flags.DEFINE_config_file("config", "configs/sweep_lambdas.py", lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", "outputs/sweep_lambdas", "where results go")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    runtime.configure()  # CPU-only: no accelerator probe; persistent compilation cache
    from mvpose_jax import viz
    from mvpose_jax.multiview import refine as R
    from mvpose_jax.multiview.refine_experiment import run_sweep, with_truth
    from mvpose_jax.prior.experiment import load_dataset

    config = _CONFIG.value
    workdir = pathlib.Path(_WORKDIR.value)
    workdir.mkdir(parents=True, exist_ok=True)
    ds = load_dataset(config.data).split(list(config.sweep_days))
    ds = with_truth(ds, config.data)
    mu = R.mean_part_lengths([ds.frame(f, load_images=False) for f in ds.frame_ids])
    res = run_sweep(ds, mu, config)
    mean_cm = np.asarray(res["mean_error_mm"]) / 10.0
    fig = viz.plot_heatmap(
        mean_cm,
        row_labels=[f"{x:g}" for x in res["lambda1"]],
        col_labels=[f"{x:g}" for x in res["lambda2"]],
        xlabel="lambda2",
        ylabel="lambda1",
        title="mean 3D error (cm), free joints",
        mark_min=True,
    )
    res["figure"] = viz.save_figure(fig, workdir / "lambda_heatmap.png")
    res["sources"] = dict(
        init=config.init,
        scores=config.scores,
        depth="dataset depth",
        truth=config.data.get("truth", "centres"),
    )
    res["config"] = config.to_dict()
    (workdir / "metrics.json").write_text(json.dumps(res, indent=2, default=str))
    print("lambda1 \\ lambda2 " + " ".join(f"{x:6g}" for x in res["lambda2"]))
    for a, row in zip(res["lambda1"], mean_cm):
        print(f"{a:17g} " + " ".join(f"{v:6.1f}" for v in row))
    b = res["best"]
    print(
        f"best: lambda1={b['lambda1']:g} lambda2={b['lambda2']:g} "
        f"({b['mean_error_mm'] / 10:.1f} cm) over {res['frames']} frames, {res['seconds']:.0f} s"
    )


if __name__ == "__main__":
    app.run(main)
