"""Grid search of (lambda1, lambda2) on 50 frames by vmap, chosen by mean 3D error.

    python -m experiments.sweep_lambdas --config=configs/sweep_lambdas.py
    python -m experiments.sweep_lambdas --config=configs/sweep_lambdas.py:smoke
    python -m experiments.sweep_lambdas --config=configs/sweep_lambdas.py:surface \
        --workdir=outputs/sweep_lambdas_surface   # truth on the depth surface
"""

from __future__ import annotations

import ml_collections

from configs import SMOKE_SCHEDULE
from configs.multiview import data_config, source_config


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.data = data_config()
    source_config(c)
    c.seed = 1
    c.sweep_days = (1, 2, 3)  # the grid is chosen on training frames
    c.max_frames = 50  # the paper's 50 frames
    c.lambda1_values = tuple(0.5 * i for i in range(11))  # 0 .. 5
    c.lambda2_values = tuple(0.25 * i for i in range(11))  # 0 .. 2.5
    variants = (arg or "").split("_")
    if "surface" in variants:
        c.data.truth = "surface"
    if "chain" in variants:  # the real chain's skeletons on the corpus's fitting rigs
        c.init, c.scores = "pipeline", "detector"
        c.data.corpus = "outputs/corpus/corpus.json"
    if "smoke" in variants:
        c.max_frames = 2
        c.lambda1_values = (0.0, 2.0)
        c.lambda2_values = (0.0, 0.5)
        c.schedule = SMOKE_SCHEDULE
    if any(v not in ("", "smoke", "surface", "chain") for v in variants):
        raise ValueError(
            f"configs/sweep_lambdas.py: unknown variant {arg!r} (use 'smoke', "
            f"'surface' or 'surface_smoke')"
        )
    return c
