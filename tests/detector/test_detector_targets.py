"""Targets on hand-made cases and a brute-force oracle, negative-sampling counts, the loss."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tolerances import gamma

from mvpose_jax.detector.targets import (
    LOCREF_STDEV,
    batch_targets,
    detector_loss,
    make_targets,
    sample_negatives,
)
from mvpose_jax.skeleton import NUM_JOINTS


def _brute_targets(kp, h, w, radius):
    t = np.zeros((h, w, NUM_JOINTS))
    for r in range(h):
        for c in range(w):
            centre = np.array([8 * c + 3.5, 8 * r + 3.5])
            for p in range(kp.shape[0]):
                for j in range(NUM_JOINTS):
                    if kp[p, j, 2] > 0 and np.linalg.norm(kp[p, j, :2] - centre) <= radius:
                        t[r, c, j] = 1
    return t


def test_hand_made_single_joint():
    kp = np.zeros((1, NUM_JOINTS, 3), np.float32)
    kp[0, 1] = (19.5, 11.5, 2)  # exactly on the centre of cell (r=1, c=2)
    t, loc = make_targets(jnp.asarray(kp), (4, 5), radius=8.0)
    t = np.asarray(t)
    expected = np.zeros((4, 5))
    expected[1, 2] = 1  # neighbours are 8 px away: inside a radius of 8
    expected[0, 2] = expected[2, 2] = expected[1, 1] = expected[1, 3] = 1
    np.testing.assert_array_equal(t[..., 1], expected)
    assert t[..., [0, *range(2, NUM_JOINTS)]].sum() == 0
    np.testing.assert_allclose(np.asarray(loc)[1, 2, 1], [0, 0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(loc)[1, 3, 1], [-8 / LOCREF_STDEV, 0], rtol=1e-6)


def test_invisible_and_padded_persons_are_ignored():
    kp = np.zeros((3, NUM_JOINTS, 3), np.float32)
    kp[0, :, :2] = 20.0
    kp[0, :, 2] = 0  # annotated coordinates but not visible/annotated
    t, _ = make_targets(jnp.asarray(kp), (6, 6), 15.0)
    assert float(jnp.sum(t)) == 0


@pytest.mark.parametrize("seed", range(5))
def test_targets_match_brute_force(seed):
    rng = np.random.default_rng(seed)
    kp = np.zeros((3, NUM_JOINTS, 3), np.float32)
    kp[..., 0] = rng.uniform(-10, 80, (3, NUM_JOINTS))
    kp[..., 1] = rng.uniform(-10, 60, (3, NUM_JOINTS))
    kp[..., 2] = rng.integers(0, 3, (3, NUM_JOINTS))
    radius = float(rng.uniform(5, 20))
    t, loc = make_targets(jnp.asarray(kp), (7, 9), radius)
    np.testing.assert_array_equal(np.asarray(t), _brute_targets(kp, 7, 9, radius))
    # the refinement target points at the nearest visible joint of that part
    r, c, j = 3, 4, int(rng.integers(NUM_JOINTS))
    vis = kp[:, j, 2] > 0
    if vis.any():
        centre = np.array([8 * c + 3.5, 8 * r + 3.5])
        d = np.where(vis, np.linalg.norm(kp[:, j, :2] - centre, axis=-1), np.inf)
        np.testing.assert_allclose(
            np.asarray(loc)[r, c, j] * LOCREF_STDEV,
            kp[np.argmin(d), j, :2] - centre,
            rtol=1e-5,
            atol=1e-4,
        )


def test_batch_targets_is_per_image():
    rng = np.random.default_rng(0)
    kp = rng.uniform(0, 60, (2, 2, NUM_JOINTS, 3)).astype(np.float32)
    t, _ = batch_targets(jnp.asarray(kp), (8, 8), 15.0)
    for b in range(2):
        np.testing.assert_array_equal(np.asarray(t[b]), _brute_targets(kp[b], 8, 8, 15.0))


@pytest.mark.parametrize("seed", range(4))
def test_negative_counts(seed):
    rng = np.random.default_rng(seed)
    t = (rng.uniform(size=(3, 6, 7, NUM_JOINTS)) < rng.uniform(0.02, 0.5)).astype(np.float32)
    t[0, :, :, 0] = 0  # no positives: no negatives
    t[1, :, :, 1] = 1  # all positive: none to sample
    t[2, :, :, 2] = 0
    t[2, :3, :, 2] = 1  # 21 positives > 21 negatives / 3: all negatives kept
    w = np.asarray(sample_negatives(jax.random.key(seed), jnp.asarray(t), 3.0))
    assert set(np.unique(w)) <= {0.0, 1.0}
    assert np.all(w[t == 1] == 1)  # every positive enters the loss
    npos = t.sum((1, 2))
    nneg = 42 - npos
    nsel_neg = (w * (1 - t)).sum((1, 2))
    np.testing.assert_array_equal(nsel_neg, np.minimum(np.floor(3 * npos), nneg))
    assert nsel_neg[0, 0] == 0 and nsel_neg[1, 1] == 0 and nsel_neg[2, 2] == 21


def test_negative_sampling_follows_the_key():
    t = np.zeros((1, 16, 16, NUM_JOINTS), np.float32)
    t[0, 5:7, 5:7] = 1
    a = np.asarray(sample_negatives(jax.random.key(0), jnp.asarray(t)))
    b = np.asarray(sample_negatives(jax.random.key(0), jnp.asarray(t)))
    c = np.asarray(sample_negatives(jax.random.key(1), jnp.asarray(t)))
    np.testing.assert_array_equal(a, b)
    assert np.any(a != c)
    # uniform: over many keys every negative cell gets picked with about the same frequency
    keys = jax.random.split(jax.random.key(2), 200)
    picks = jax.vmap(lambda k: sample_negatives(k, jnp.asarray(t))[0, ..., 0])(keys)
    freq = np.asarray(picks).mean(0)
    neg = t[0, ..., 0] == 0
    np.testing.assert_allclose(freq[neg].mean(), 12 / 252, rtol=1e-6)
    assert freq[neg].max() < 0.16 and freq[neg].min() >= 0.0


@pytest.mark.parametrize("seed", range(3))
def test_loss_matches_numpy(seed):
    rng = np.random.default_rng(seed)
    logits = rng.normal(size=(2, 4, 5, NUM_JOINTS)).astype(np.float32) * 3
    t = (rng.uniform(size=logits.shape) < 0.2).astype(np.float32)
    w = ((rng.uniform(size=logits.shape) < 0.5) | (t > 0)).astype(np.float32)
    loss, m = detector_loss({"logits": jnp.asarray(logits)}, jnp.asarray(t), None, jnp.asarray(w))
    p = 1 / (1 + np.exp(-logits.astype(np.float64)))
    ce = -(t * np.log(p) + (1 - t) * np.log(1 - p))
    # float32 mean of logits.size terms >= 0 against float64: the sum's gamma(n) relative,
    # plus a few rounded steps per term (log-sigmoid: XLA's exp / log1p within a few ulps
    # each, weighting, the final division), counted as 16 operations
    rtol = gamma(logits.size + 16)
    np.testing.assert_allclose(float(loss), (ce * w).sum() / w.sum(), rtol=rtol)
    assert float(m["n_pos"]) == t.sum() and float(m["n_sel"]) == w.sum()
    # with location refinement: + weight * Huber on positives
    loc = rng.normal(size=(*logits.shape, 2)).astype(np.float32)
    loc_t = rng.normal(size=loc.shape).astype(np.float32)
    loss2, m2 = detector_loss(
        {"logits": jnp.asarray(logits), "locref": jnp.asarray(loc)},
        jnp.asarray(t),
        jnp.asarray(loc_t),
        jnp.asarray(w),
        0.5,
    )
    d = np.abs(loc - loc_t)
    hub = np.where(d <= 1, 0.5 * d**2, d - 0.5).sum(-1)
    np.testing.assert_allclose(float(m2["locref"]), (hub * t).sum() / t.sum(), rtol=rtol)
    # both sides are float32 evaluations of the same non-negative sums
    np.testing.assert_allclose(float(loss2), float(loss) + 0.5 * float(m2["locref"]), rtol=2 * rtol)


def test_loss_and_target_errors():
    with pytest.raises(ValueError, match="must match"):
        detector_loss(
            {"logits": jnp.zeros((1, 4, 4, NUM_JOINTS))},
            jnp.zeros((1, 4, 5, NUM_JOINTS)),
            None,
            jnp.zeros((1, 4, 5, NUM_JOINTS)),
        )
    with pytest.raises(ValueError, match=r"\(P, J, 3\)"):
        make_targets(jnp.zeros((NUM_JOINTS, 3)), (4, 4))
    with pytest.raises(ValueError, match=r"\(B, h, w, J\)"):
        sample_negatives(jax.random.key(0), jnp.zeros((4, 4, NUM_JOINTS)))
