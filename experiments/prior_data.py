"""The data of the prior experiments (Figure 4): a dataset's single-view skeletons, their
features and labels."""

from __future__ import annotations

import pathlib
import time

import numpy as np

from experiments.datasets import load_dataset
from mvpose_jax.prior import crossval
from mvpose_jax.prior.sources import collect_skeletons


def skeleton_source_note(config) -> str:
    """What produced the prior experiments' single-view skeletons (printed and saved)."""
    if config.skeletons == "gt_noisy":
        return (
            "skeletons: gt_noisy (annotated 2D skeletons perturbed by a simulated detector "
            "and back-projected with depth; NOT the paper's pictorial-structures input)"
        )
    return "skeletons: pictorial (shipped detector + single-view 3DPS)"


def prior_experiment_data(config, workdir):
    """(workdir, frames, skeleton table, data info) of the Figure 4 experiments: the
    dataset of ``config.data``, its single-view skeletons (``config.skeletons``) and their
    prior features and labels."""
    workdir = pathlib.Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    ds = load_dataset(config.data)
    frames = collect_skeletons(ds, config, progress=False)
    table = crossval.skeleton_table(frames)
    info = {
        "dataset": getattr(ds, "source", "?"),
        "num_frames": len(frames),
        "days": sorted(int(d) for d in np.unique(table.day)),
        "num_skeletons": len(table),
        "positive_rate": float(table.labels.mean()),
        "spurious_generated": int(table.spurious.sum()),
        "skeleton_source": config.skeletons,
        "note": skeleton_source_note(config),
        "seconds_data": time.perf_counter() - t0,
    }
    return workdir, frames, table, info
