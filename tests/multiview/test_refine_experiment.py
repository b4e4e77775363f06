"""Tests of the experiment inputs (perturbed ground truth, blob score maps) and the bench."""

from __future__ import annotations

import ml_collections
import numpy as np
import pytest

from mvpose_jax.multiview import refine_experiment as E
from mvpose_jax.multiview import refine_toy as toy
from mvpose_jax.skeleton import HEAD, NECK, NUM_JOINTS


def _cfg(**kw):
    c = ml_collections.ConfigDict(dict(
        support_share=(0.3, 0.43, 0.27), init_sigma_mm=(180.0, 150.0, 110.0),
        head_neck_sigma_mm=(40.0, 30.0, 25.0), blob_peak=0.95, blob_sigma_cells=1.0,
        blob_jitter_cells=0.0, blob_miss=0.0, clutter_blobs=0, init="perturbed_gt",
        scores="gt_blobs", max_people=4))
    c.update(kw)
    return c


def test_perturbed_init_noise_follows_support():
    rng = np.random.default_rng(0)
    gt = np.zeros((6000, NUM_JOINTS, 3))
    valid = np.ones((6000, NUM_JOINTS), bool)
    x, v, s = E.perturbed_init(gt, valid, rng, _cfg())
    share = np.bincount(s, minlength=4)[1:] / len(s)
    np.testing.assert_allclose(share, [0.3, 0.43, 0.27], atol=0.02)
    for k, (sig, sig_hn) in enumerate(zip((180, 150, 110), (40, 30, 25)), start=1):
        free = np.delete(x[s == k], [HEAD, NECK], axis=1)
        np.testing.assert_allclose(free.std(), sig, rtol=0.03)
        np.testing.assert_allclose(x[s == k][:, [HEAD, NECK]].std(), sig_hn, rtol=0.05)
    np.testing.assert_array_equal(v, valid)


def test_blob_scores_peak_at_projections():
    sc = toy.make_toy_scene(1, seed=2, width=320, height=240)
    valid = np.ones((1, NUM_JOINTS), bool)
    valid[0, 5] = False
    s = E.blob_scores(sc.rig, sc.people, valid, np.random.default_rng(0), _cfg())
    other = np.arange(NUM_JOINTS) != 5
    np.testing.assert_allclose(s[:, other], 0.95 * toy.render_scores(sc.rig, sc.people)[:, other],
                               atol=1e-5)
    assert np.all(s[:, 5] == 0)


def test_pad_and_unknown_sources():
    assert E.pad(np.ones((2, 3)), 4, 0.0).shape == (4, 3)
    with pytest.raises(ValueError, match="exceed max_people"):
        E.pad(np.ones((5, 3)), 4, 0.0)

    class Frame:
        persons3d = []

    assert E.frame_inputs(Frame(), np.random.default_rng(0), _cfg()) is None
