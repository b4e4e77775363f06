"""PackedForest (all trees walked at once) against scikit-learn's predict_proba, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.ensemble import RandomForestClassifier

from mvpose_jax.prior.forest import AutoContextForest, PackedForest, _positive_proba


def _data(seed, n=300, f=12, single_class=False):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, f))
    x[:, 3] = np.round(x[:, 3])  # ties at thresholds
    y = (x[:, 0] + 0.5 * x[:, 1] ** 2 + 0.3 * rng.normal(size=n) > 0.4).astype(int)
    if single_class:
        y[:] = 1
    return x, y, rng


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("depth, leaf, trees", [(None, 1, 7), (3, 5, 20), (8, 2, 1)])
def test_packed_equals_sklearn(seed, depth, leaf, trees):
    x, y, rng = _data(seed)
    rf = RandomForestClassifier(
        n_estimators=trees, max_depth=depth, min_samples_leaf=leaf, random_state=seed
    ).fit(x, y)
    test = np.concatenate([rng.normal(size=(50, x.shape[1])), x[:20]])
    test[:5, 3] = np.round(test[:5, 3])
    np.testing.assert_array_equal(PackedForest(rf).predict_proba(test), rf.predict_proba(test))
    assert PackedForest(rf).predict_proba(test[:0]).shape == (0, 2)


def test_packed_single_class_and_nan_fallback():
    x, y, _ = _data(0, single_class=True)
    rf = RandomForestClassifier(n_estimators=3, random_state=0).fit(x, y)
    packed = PackedForest(rf)
    np.testing.assert_array_equal(packed.predict_proba(x[:5]), rf.predict_proba(x[:5]))
    np.testing.assert_array_equal(_positive_proba(packed, x[:5]), np.ones(5))
    x2, y2, _ = _data(1)
    rf2 = RandomForestClassifier(n_estimators=4, random_state=0).fit(x2, y2)
    q = x2[:6].copy()
    q[2, 0] = np.nan  # handed to scikit-learn, which routes missing values itself
    np.testing.assert_array_equal(PackedForest(rf2).predict_proba(q), rf2.predict_proba(q))


def test_autocontext_layers_use_packed_forests_and_match_sklearn(tmp_path):
    x, y, rng = _data(2, n=200, f=176)
    model = AutoContextForest(n_layers=3, n_estimators=10, max_depth=None, seed=0)
    model.fit(x, y)
    test = rng.normal(size=(40, 176))
    got = model.predict_all_layers(test)
    context, want = None, []
    for rf in model.layers_:  # the layers chained through scikit-learn itself
        xl = test if context is None else np.concatenate([test, context[:, None]], axis=1)
        context = _positive_proba(rf, xl)
        want.append(context)
    np.testing.assert_array_equal(got, np.stack(want))
    path = model.save(tmp_path / "forest.skops")
    loaded = AutoContextForest.load(path)
    np.testing.assert_array_equal(loaded.predict_all_layers(test), got)
    model.fit(x[::-1], y[::-1])  # refitting rebuilds the packed layers
    assert model._packed is None
    np.testing.assert_array_equal(
        model.predict_all_layers(test)[0], _positive_proba(model.layers_[0], test)
    )
