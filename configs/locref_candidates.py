"""Candidates from the location-refinement head, measured on the validation rigs.

    python -m experiments.locref_candidates --config=configs/locref_candidates.py \
        --workdir=outputs/locref_candidates

Table 1's corpus (its fit and val rigs), pictorial settings and structured-SVM fit
(configs/single_view.py:corpus); each variant ``(up, sigma)`` replaces the RGB-D detector's
stride-8 part maps by :func:`mvpose_jax.detector.votes.vote_maps` on a grid ``up`` times
finer (``up`` = 0: the maps as they are).
"""

from __future__ import annotations

from configs import single_view


def get_config(arg: str | None = None):
    if arg not in (None, ""):
        raise ValueError(f"configs/locref_candidates.py: unknown variant {arg!r}")
    c = single_view.get_config("corpus")
    c.detector = c.detectors.rgbd
    c.variants = ((0, 0.0), (2, 3.0), (4, 3.0))
    return c
