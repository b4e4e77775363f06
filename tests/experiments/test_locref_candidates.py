"""experiments.locref_candidates: the finer views and the joint recall it reports."""

import numpy as np

from experiments import locref_candidates as lc
from mvpose_jax.detector import votes
from mvpose_jax.pictorial import PSConfig, toy
from mvpose_jax.pipeline import adapt
from mvpose_jax.pipeline.adapt import ViewData
from mvpose_jax.skeleton import NUM_JOINTS


def _view():
    view, uv = toy.one_person_view((30, 40))
    return ViewData(1, 0, 0, view), uv


def test_every_joint_of_a_clean_view_has_a_candidate_on_either_grid():
    view, _ = _view()
    cfg = PSConfig()
    recall, per_part = lc.joint_recall([view], adapt.view_candidates([view], cfg), 0.2)
    assert recall["all"] == 100.0 and per_part >= 1
    offsets = np.zeros((30, 40, NUM_JOINTS, 2), np.float32)
    (fine,) = lc.finer_views([view], [offsets], 2, 3.0)
    assert fine.train.scores.shape == (NUM_JOINTS, 60, 80)
    assert fine.train.limb_fields.shape == (9, 2, 60, 80)
    assert (
        lc.joint_recall([fine], adapt.view_candidates([fine], votes.fine_config(cfg, 2)), 0.2)[0][
            "all"
        ]
        == 100.0
    )
    # up = 0: the views as they are
    assert lc.finer_views([view], [offsets], 0, 3.0)[0] is view


def test_a_map_without_the_joint_lowers_its_recall():
    view, _ = _view()
    view.train.scores[9] = 0.0  # no right-wrist evidence: only the min_keep fallbacks
    recall, _ = lc.joint_recall([view], adapt.view_candidates([view], PSConfig(min_keep=0)), 0.2)
    assert recall["right_wrist"] == 0.0 and recall["head"] == 100.0
