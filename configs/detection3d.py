"""Figure 4(b): 3D clinician detection precision-recall after fusion, with/without the prior.

    python -m experiments.detection3d --config=configs/detection3d.py --workdir=outputs/detection3d
    python -m experiments.detection3d --config=configs/detection3d.py:smoke

Data and skeleton source as in configs/prior.py (shared ``base_config``). A fused skeleton
is a true positive when head and neck are both within ``eval.tp_mm`` of a ground-truth
person (30 cm in the paper).
"""

from __future__ import annotations

import ml_collections

from configs.prior import base_config, shrink_for_smoke


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    c = base_config()
    c.prior = ml_collections.ConfigDict()
    c.prior.n_layers = 4
    c.prior.test_layer = 4  # the paper uses the 4th layer's output
    c.prior.threshold = 0.5  # keep a skeleton when P(real) >= threshold
    c.fuse = ml_collections.ConfigDict()
    c.fuse.threshold_mm = 300.0  # T_s
    c.eval = ml_collections.ConfigDict()
    c.eval.tp_mm = 300.0
    if arg == "smoke":
        shrink_for_smoke(c)
        c.prior.n_layers = 2
        c.prior.test_layer = 2
    elif arg:
        raise ValueError(f"configs/detection3d.py: unknown variant {arg!r} (known: smoke)")
    return c
