"""Figure 4(a): accuracy of the OR prior against auto-context layers, with/without flipping.

    python -m experiments.prior --config=configs/prior.py[:smoke] [--workdir=outputs/prior]

The accuracy of the prior in telling real from spurious single-view skeletons, against the
number of auto-context layers, with and without flip augmentation: for every fold (one
recording day held out), one forest per flip setting is trained on the other days with
``max_layers`` layers, and the held-out accuracy of every layer (threshold 0.5) is
measured; the curves are the mean over folds. The dataset is any MVOR-layout dataset
(``config.data.annotations``) or, without one, the synthetic operating room generated once
into ``config.data.synthetic.out``.
"""

import time

import numpy as np

from experiments import cli, figures, prior_data
from mvpose_jax.files import write_json
from mvpose_jax.prior import crossval
from mvpose_jax.prior.crossval import SkeletonTable


def figure4a(table: SkeletonTable, forest_cfg, *, max_layers: int, flips=(False, True)) -> dict:
    """Leave-one-day-out accuracy per auto-context layer (see the module docstring).

    Returns:
      metrics: ``accuracy[flip_key]`` (max_layers,) mean over folds, ``per_fold`` details,
      ``majority_baseline`` (accuracy of always predicting the training majority class).
    """
    days = crossval.cross_validation_days(table)
    out = {
        "days": days,
        "layers": list(range(1, max_layers + 1)),
        "per_fold": [],
        "accuracy": {},
        "majority_baseline": 0.0,
    }
    acc = {flip: [] for flip in flips}
    base = []
    for k, day in enumerate(days):
        train, test = table.subset(table.day != day), table.subset(table.day == day)
        fold = {
            "test_day": day,
            "num_train": len(train),
            "num_test": len(test),
            "test_positive_rate": float(test.labels.mean()) if len(test) else 0.0,
        }
        majority = bool(train.labels.mean() >= 0.5)
        base.append(float(np.mean(test.labels == majority)) if len(test) else np.nan)
        for flip in flips:
            forest = crossval.make_forest(forest_cfg, flip=flip, n_layers=max_layers, seed_offset=k)
            forest.fit(train.features, train.labels, groups=train.frame)
            p = forest.predict_all_layers(test.features)
            a = np.mean((p >= 0.5) == test.labels[None], axis=1)
            acc[flip].append(a)
            fold[f"accuracy_flip_{flip}"] = a.tolist()
        out["per_fold"].append(fold)
    for flip in flips:
        out["accuracy"][f"flip_{flip}"] = np.nanmean(np.stack(acc[flip]), axis=0).tolist()
    out["majority_baseline"] = float(np.nanmean(base))
    return out


def run_prior(config, workdir) -> dict:
    """Figure 4(a): writes ``metrics.json``, ``figure4a.png`` and a trained forest."""
    plt = figures.pyplot()

    workdir, frames, table, info = prior_data.prior_experiment_data(config, workdir)
    t0 = time.perf_counter()
    res = figure4a(
        table,
        config.forest,
        max_layers=config.max_layers,
        flips=tuple(bool(f) for f in config.flips),
    )
    info["seconds_cv"] = time.perf_counter() - t0
    metrics = {"experiment": "figure4a", "config": config.to_dict(), "data": info, **res}

    fig, ax = plt.subplots(figsize=(4.5, 3.4))
    for flip in config.flips:
        ax.plot(
            res["layers"],
            np.array(res["accuracy"][f"flip_{bool(flip)}"]) * 100,
            "o-",
            label="with flipping" if flip else "without flipping",
        )
    ax.axhline(res["majority_baseline"] * 100, color="gray", ls=":", label="majority class")
    ax.set_xlabel("auto-context layer")
    ax.set_ylabel("accuracy (%)")
    ax.set_xticks(res["layers"])
    ax.set_title(f"prior accuracy, {len(info['days'])}-fold CV over days", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(workdir / "figure4a.png", dpi=120)
    plt.close(fig)

    if config.save_model:  # the forest of the paper's setting, on all frames (for pipelines)
        forest = crossval.make_forest(
            config.forest,
            flip=True,
            n_layers=config.final.n_layers,
            test_layer=config.final.test_layer,
        )
        forest.fit(table.features, table.labels, groups=table.frame)
        metrics["model"] = str(forest.save(workdir / "forest.skops"))
    write_json(workdir / "metrics.json", metrics)
    print(format_figure4a(metrics))
    return metrics


def format_figure4a(metrics: dict) -> str:
    """The printed Figure 4(a) table: accuracy per auto-context layer and flip setting."""
    d = metrics["data"]
    lines = [
        f"Figure 4(a): prior accuracy (%) vs auto-context layer, "
        f"{len(d['days'])}-fold leave-one-day-out CV",
        f"  {d['note']}",
        f"  {d['num_frames']} frames, {d['num_skeletons']} single-view skeletons, "
        f"{100 * d['positive_rate']:.1f}% positive; majority-class accuracy "
        f"{100 * metrics['majority_baseline']:.1f}%",
        "  layer  " + "  ".join(f"{k:>16s}" for k in metrics["accuracy"]),
    ]
    for i, layer in enumerate(metrics["layers"]):
        lines.append(
            f"  {layer:5d}  "
            + "  ".join(f"{100 * v[i]:16.1f}" for v in metrics["accuracy"].values())
        )
    return "\n".join(lines)


if __name__ == "__main__":
    cli.run_script(
        run_prior, "configs/prior.py", "outputs/prior", "where metrics.json and figures go"
    )
