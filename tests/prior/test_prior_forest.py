"""Auto-context random forests: out-of-fold context, determinism, persistence."""

import json

import numpy as np
import pytest
import skops.io as sio
from sklearn.ensemble import RandomForestClassifier
from sklearn.metrics import roc_auc_score

from mvpose_jax.prior import (
    NUM_FEATURES,
    AutoContextForest,
    flip_features,
    skeleton_features,
)
from mvpose_jax.prior.forest import _seed_for
from mvpose_jax.skeleton import HEAD, NUM_JOINTS


def _data(seed, n=120, noise_labels=False):
    rng = np.random.default_rng(seed)
    joints = rng.normal(size=(n, NUM_JOINTS, 3)) * 300 + [0, 0, 1200]
    valid = rng.random((n, NUM_JOINTS)) > 0.1
    valid[:, HEAD] = True
    scores = rng.normal(size=n)
    x = skeleton_features(joints, valid, scores)
    if noise_labels:
        y = rng.random(n) < 0.5
    else:  # a room-occupancy rule: heads above 1.2 m are people
        y = joints[:, HEAD, 2] > 1200
    return x, y


SMALL = dict(n_estimators=8, max_depth=6, n_folds=3)


@pytest.mark.parametrize("seed", [0, 1])
def test_context_is_out_of_fold(seed):
    x, y = _data(seed, n=90)
    m = AutoContextForest(n_layers=3, seed=seed, flip_augment=True, **SMALL).fit(x, y)
    n_aug = 2 * len(x)
    folds = m.fold_ids_
    assert folds.shape == (n_aug,)
    # a skeleton and its flipped copy always share a fold
    np.testing.assert_array_equal(folds[: len(x)], folds[len(x) :])
    xa = np.concatenate([x, flip_features(x)])
    ya = np.concatenate([y, y]).astype(int)
    context = None
    for layer in range(m.n_layers - 1):
        for k in range(m.n_folds):
            rows = m.fold_train_rows_[layer][k]
            assert not np.any(folds[rows] == k), "a fold model saw its own held-out rows"
            assert len(rows) == np.sum(folds != k)
        # independent recomputation of the context column from the held-out definition
        xl = xa if context is None else np.concatenate([xa, context[:, None]], axis=1)
        want = np.empty(n_aug)
        for k in range(m.n_folds):
            rf = RandomForestClassifier(
                n_estimators=8, max_depth=6, random_state=_seed_for(seed, layer, k)
            )
            rf.fit(xl[folds != k], ya[folds != k])
            want[folds == k] = rf.predict_proba(xl[folds == k])[:, list(rf.classes_).index(1)]
        np.testing.assert_allclose(m.train_context_[layer + 1], want)
        context = want


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_context_carries_no_training_labels(seed):
    """With labels that are pure noise, out-of-fold context is uninformative; in-fold is not."""
    x, y = _data(seed, n=200, noise_labels=True)
    m = AutoContextForest(
        n_layers=2, n_estimators=30, max_depth=10, n_folds=4, seed=seed, flip_augment=False
    ).fit(x, y)
    auc_oof = roc_auc_score(y, m.train_context_[1])
    auc_in_fold = roc_auc_score(y, m.layers_[0].predict_proba(x)[:, 1])
    assert auc_in_fold > 0.9  # what a leaking implementation would feed layer 2
    assert abs(auc_oof - 0.5) < 0.15


def test_groups_share_a_fold():
    x, y = _data(3, n=60)
    groups = np.repeat(np.arange(12), 5)
    m = AutoContextForest(n_layers=2, seed=0, flip_augment=False, **SMALL).fit(x, y, groups)
    for g in range(12):
        assert len(set(m.fold_ids_[groups == g])) == 1
    with pytest.raises(ValueError, match="groups cannot fill"):
        AutoContextForest(n_layers=2, n_folds=5, flip_augment=False).fit(x, y, np.arange(60) % 3)


def test_learns_and_is_deterministic():
    x, y = _data(0, n=240)
    xt, yt = _data(1, n=200)
    m1 = AutoContextForest(n_layers=2, seed=4, **SMALL).fit(x, y)
    m2 = AutoContextForest(n_layers=2, seed=4, **SMALL).fit(x, y)
    m3 = AutoContextForest(n_layers=2, seed=5, **SMALL).fit(x, y)
    p = m1.predict_all_layers(xt)
    assert p.shape == (2, len(xt))
    np.testing.assert_array_equal(p, m2.predict_all_layers(xt))
    assert not np.array_equal(p, m3.predict_all_layers(xt))
    assert np.mean((p[-1] > 0.5) == yt) > 0.85
    np.testing.assert_array_equal(m1.predict_proba(xt), p[1])
    np.testing.assert_array_equal(m1.predict_proba(xt, layer=1), p[0])
    assert m1.predict_proba(xt[:0]).shape == (0,)


def test_single_class_training_set():
    x, _ = _data(0, n=30)
    m = AutoContextForest(n_layers=2, flip_augment=False, **SMALL).fit(x, np.zeros(30, bool))
    np.testing.assert_array_equal(m.predict_proba(x), 0.0)


def test_bad_arguments():
    x, y = _data(0, n=30)
    with pytest.raises(ValueError, match="n_layers"):
        AutoContextForest(n_layers=0)
    with pytest.raises(ValueError, match="test_layer"):
        AutoContextForest(n_layers=2, test_layer=3)
    with pytest.raises(ValueError, match="flip_augment needs"):
        AutoContextForest(feature_names=["a", "b"], flip_augment=True)
    m = AutoContextForest(n_layers=2, **SMALL)
    with pytest.raises(ValueError, match="not fitted"):
        m.predict_proba(x)
    with pytest.raises(ValueError, match=rf"features must be \(N, {NUM_FEATURES}\)"):
        m.fit(x[:, :-1], y)
    with pytest.raises(ValueError, match="labels must be boolean"):
        m.fit(x, np.full(30, 2))
    bad = x.copy()
    bad[3, 0] = np.nan
    with pytest.raises(ValueError, match=r"non-finite features in rows \[3\]"):
        m.fit(bad, y)
    m.fit(x, y)
    with pytest.raises(ValueError, match="layer must be in"):
        m.predict_proba(x, layer=0)


def test_save_load_round_trip(tmp_path):
    x, y = _data(2, n=60)
    m = AutoContextForest(n_layers=3, seed=1, **SMALL).fit(x, y)
    path = m.save(tmp_path / "prior.skops")
    meta = json.loads((tmp_path / "prior.skops.json").read_text())
    assert meta["feature_layout"]["count"] == NUM_FEATURES
    loaded = AutoContextForest.load(path)
    assert loaded.hyperparameters() == m.hyperparameters()
    np.testing.assert_array_equal(loaded.predict_all_layers(x), m.predict_all_layers(x))


def test_load_refuses_other_layouts(tmp_path):
    x, y = _data(2, n=40)
    m = AutoContextForest(n_layers=2, **SMALL).fit(x, y)
    m.save(tmp_path / "a.skops")
    side = tmp_path / "a.skops.json"
    meta = json.loads(side.read_text())
    meta["feature_layout"]["names"][0] = "pos/head/w"
    side.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="another feature layout.*pos/head/w"):
        AutoContextForest.load(tmp_path / "a.skops")
    meta["feature_layout"]["version"] = 0
    side.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="another feature layout"):
        AutoContextForest.load(tmp_path / "a.skops")
    # a model of a five-column layout
    other = AutoContextForest(
        n_layers=1, flip_augment=False, feature_names=list("abcde"), **SMALL
    ).fit(x[:, :5], y)
    other.save(tmp_path / "b.skops")
    with pytest.raises(ValueError, match="5 features; expected version 1, 176 features"):
        AutoContextForest.load(tmp_path / "b.skops")
    assert AutoContextForest.load(tmp_path / "b.skops", feature_names=list("abcde")).is_fitted
    (tmp_path / "b.skops.json").unlink()
    with pytest.raises(ValueError, match="missing sidecar"):
        AutoContextForest.load(tmp_path / "b.skops")
    with pytest.raises(ValueError, match="no model file"):
        AutoContextForest.load(tmp_path / "nothing.skops")


class _Foreign:
    def __init__(self):
        self.value = 1


def test_load_refuses_untrusted_types(tmp_path):
    x, y = _data(2, n=40)
    m = AutoContextForest(n_layers=1, **SMALL).fit(x, y)
    m.save(tmp_path / "c.skops")
    sio.dump([_Foreign()], tmp_path / "c.skops")
    with pytest.raises(ValueError, match="untrusted types.*_Foreign"):
        AutoContextForest.load(tmp_path / "c.skops")
