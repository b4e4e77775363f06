"""The shipped prior: the auto-context forest fitted on the shipped chain's skeletons.

    python -m experiments.fit_prior --config=configs/fit_prior.py

Runs the detector and single-view 3DPS of ``pipeline.models`` over the ``data.fit_split``
rigs of the corpus ``data.corpus`` (rendered by ``experiments/render_corpus.py``), fits the
forest of ``pipeline.prior.forest`` on their skeletons, measures it on the
``data.val_split`` rigs, and writes ``forest.skops`` and ``provenance.json`` into
``ship_dir`` (``mvpose_jax/assets/prior_rgbd``, what ``configs/pipeline.py`` loads by
default) and ``output``. Re-run it whenever the shipped detector or 3DPS parameters change.
Variant: ``:smoke`` (12 frames per split, a small forest, nothing shipped; seconds).
"""

from __future__ import annotations

import ml_collections

from configs.pipeline import get_config as pipeline_config


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    if arg not in (None, "", "smoke"):
        raise ValueError(f"configs/fit_prior.py: unknown variant {arg!r} (known: smoke)")
    smoke = arg == "smoke"
    c = ml_collections.ConfigDict()
    c.data = ml_collections.ConfigDict()
    c.data.corpus = "outputs/corpus/corpus.json"  # a corpus manifest (mvpose_jax.data.shards)
    c.data.fit_split = "fit"  # rigs the forest is fitted on (none trained the detector)
    c.data.val_split = "val"  # rigs it is measured on
    c.data.max_frames = 12 if smoke else 0  # frames per split (the first ones); 0 = all
    c.output = "outputs/fit_prior_smoke" if smoke else "outputs/fit_prior"
    c.ship_dir = "" if smoke else "mvpose_jax/assets/prior_rgbd"  # "" = write to output only

    # The chain whose skeletons the forest learns, and the forest and operating point the
    # pipeline uses it with (prior.forest: the paper's 4 layers of 100 trees of depth <= 10,
    # the same forest data.train_days fits; prior.layer, prior.threshold).
    c.pipeline = pipeline_config("smoke" if smoke else None)
    c.pipeline.models.prior = ""  # the forest being fitted
    c.pipeline.stages.refine = False  # single-view skeletons only
    c.pipeline.runner.progress = True
    return c
