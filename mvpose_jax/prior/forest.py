"""Auto-context random forests: the operating-room prior of paper Section 3.2."""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
import zipfile

import numpy as np
import skops.io as sio
from sklearn.ensemble import RandomForestClassifier

from mvpose_jax.prior.features import (
    CONTEXT_FEATURE,
    FEATURE_NAMES,
    FEATURE_VERSION,
    flip_features,
)

#: types outside skops' built-in safe set that a saved prior may contain.
TRUSTED_TYPES: tuple[str, ...] = ("sklearn.tree._tree.Tree",)
_FORMAT = "mvpose_jax.prior.AutoContextForest"
_FORMAT_VERSION = 1


def _seed_for(seed: int, layer: int, fold: int) -> int:
    """A distinct, reproducible scikit-learn random_state per (seed, layer, fold)."""
    return int(np.random.default_rng([seed, layer, fold + 1]).integers(2**31 - 1))


def _positive_proba(model, x: np.ndarray) -> np.ndarray:
    """P(label = 1) of a fitted forest (or its :class:`PackedForest`), also when it saw only
    one class."""
    proba = model.predict_proba(x)
    classes = list(model.classes_)
    if 1 in classes:
        return proba[:, classes.index(1)]
    return np.zeros(x.shape[0])


class PackedForest:
    """A fitted ``RandomForestClassifier``'s trees as arrays, all trees walked at once.

    ``predict_proba`` gives bit for bit what scikit-learn's gives (float32 features compared
    with float64 thresholds, each tree's leaf counts normalised, the trees' probabilities
    added in tree order and divided by their number), without scikit-learn's per-tree call
    overhead (docs/prior_fusion.md gives the times). Inputs with NaN are passed to
    scikit-learn (its trees route missing values themselves).
    """

    def __init__(self, model: RandomForestClassifier):
        trees = [e.tree_ for e in model.estimators_]
        if not trees or model.n_outputs_ != 1:
            raise ValueError("PackedForest: needs a fitted single-output forest")
        m = max(t.node_count for t in trees)
        n_t, n_c = len(trees), int(model.n_classes_)
        self.model = model
        self.classes_ = model.classes_
        self.feature = np.zeros((n_t, m), np.int64)
        self.threshold = np.zeros((n_t, m), np.float64)
        self.left = np.full((n_t, m), -1, np.int64)
        self.right = np.full((n_t, m), -1, np.int64)
        self.value = np.zeros((n_t, m, n_c), np.float64)
        for i, t in enumerate(trees):
            n = t.node_count
            leaf = t.children_left[:n] < 0
            self.feature[i, :n] = np.where(leaf, 0, t.feature[:n])
            self.threshold[i, :n] = t.threshold[:n]
            self.left[i, :n] = t.children_left[:n]
            self.right[i, :n] = t.children_right[:n]
            proba = np.array(t.value[:n, 0, :n_c], np.float64)
            norm = proba.sum(axis=1)[:, None]
            norm[norm == 0.0] = 1.0
            self.value[i, :n] = proba / norm
        self.depth = max(int(t.max_depth) for t in trees)

    def predict_proba(self, x: np.ndarray) -> np.ndarray:
        """(N, n_classes) class probabilities, equal to the forest's ``predict_proba``."""
        x = np.asarray(x)
        if np.isnan(x).any():
            return self.model.predict_proba(x)
        x = x.astype(np.float32).astype(np.float64)
        n_t = self.feature.shape[0]
        t = np.arange(n_t)[:, None]
        rows = np.arange(x.shape[0])[None, :]
        node = np.zeros((n_t, x.shape[0]), np.int64)
        for _ in range(self.depth):
            left = self.left[t, node]
            go_left = x[rows, self.feature[t, node]] <= self.threshold[t, node]
            node = np.where(left < 0, node, np.where(go_left, left, self.right[t, node]))
        proba = self.value[t, node]  # (T, N, C)
        out = np.zeros(proba.shape[1:])
        for i in range(n_t):  # tree order, as scikit-learn accumulates
            out += proba[i]
        out /= n_t
        return out


class AutoContextForest:
    """A multi-layer (auto-context) random-forest classifier of skeletons.

    Args:
      n_layers: number of forest layers (>= 1).
      n_estimators: trees per forest.
      max_depth: maximum tree depth.
      seed: seed of every random choice (fold assignment, forests); same seed, same model.
      flip_augment: add every training skeleton again with left and right exchanged.
      n_folds: folds for the out-of-fold context of layers >= 2.
      test_layer: the layer :meth:`predict_proba` uses by default (1-based; default: the
        last).
      feature_names: names of the input columns; defaults to the layout of
        :func:`mvpose_jax.prior.skeleton_features`. Flip augmentation needs that layout.
      min_samples_leaf: scikit-learn's leaf size.
      n_jobs: scikit-learn's parallelism per forest.
    """

    def __init__(
        self,
        n_layers: int = 4,
        n_estimators: int = 100,
        max_depth: int | None = 10,
        seed: int = 0,
        flip_augment: bool = True,
        *,
        n_folds: int = 5,
        test_layer: int | None = None,
        feature_names=FEATURE_NAMES,
        min_samples_leaf: int = 1,
        n_jobs: int = 1,
    ):
        if int(n_layers) < 1:
            raise ValueError(f"AutoContextForest: n_layers must be >= 1, got {n_layers}")
        if int(n_estimators) < 1:
            raise ValueError(f"AutoContextForest: n_estimators must be >= 1, got {n_estimators}")
        if max_depth is not None and int(max_depth) < 1:
            raise ValueError(f"AutoContextForest: max_depth must be >= 1 or None, got {max_depth}")
        if int(n_folds) < 2:
            raise ValueError(f"AutoContextForest: n_folds must be >= 2, got {n_folds}")
        test_layer = int(n_layers) if test_layer is None else int(test_layer)
        if not 1 <= test_layer <= int(n_layers):
            raise ValueError(
                f"AutoContextForest: test_layer must be in [1, {n_layers}], got {test_layer}"
            )
        feature_names = tuple(str(s) for s in feature_names)
        if len(set(feature_names)) != len(feature_names) or not feature_names:
            raise ValueError("AutoContextForest: feature_names must be non-empty and unique")
        if flip_augment and feature_names != FEATURE_NAMES:
            raise ValueError(
                "AutoContextForest: flip_augment needs the skeleton_features "
                "layout (feature_names=FEATURE_NAMES)"
            )
        self.n_layers = int(n_layers)
        self.n_estimators = int(n_estimators)
        self.max_depth = None if max_depth is None else int(max_depth)
        self.seed = int(seed)
        self.flip_augment = bool(flip_augment)
        self.n_folds = int(n_folds)
        self.test_layer = test_layer
        self.feature_names = feature_names
        self.min_samples_leaf = int(min_samples_leaf)
        self.n_jobs = int(n_jobs)
        self.layers_: list[RandomForestClassifier] = []
        self._packed: list[PackedForest] | None = None

    # ------------------------------------------------------------------ helpers
    @property
    def num_features(self) -> int:
        return len(self.feature_names)

    @property
    def is_fitted(self) -> bool:
        return len(self.layers_) == self.n_layers

    def hyperparameters(self) -> dict:
        return {
            "n_layers": self.n_layers,
            "n_estimators": self.n_estimators,
            "max_depth": self.max_depth,
            "seed": self.seed,
            "flip_augment": self.flip_augment,
            "n_folds": self.n_folds,
            "test_layer": self.test_layer,
            "min_samples_leaf": self.min_samples_leaf,
        }

    def feature_layout(self) -> dict:
        return {
            "version": FEATURE_VERSION,
            "count": self.num_features,
            "names": list(self.feature_names),
            "context": CONTEXT_FEATURE,
        }

    def _forest(self, layer: int, fold: int) -> RandomForestClassifier:
        return RandomForestClassifier(
            n_estimators=self.n_estimators,
            max_depth=self.max_depth,
            min_samples_leaf=self.min_samples_leaf,
            n_jobs=self.n_jobs,
            random_state=_seed_for(self.seed, layer, fold),
        )

    def _check_features(self, features, where: str) -> np.ndarray:
        x = np.asarray(features, np.float64)
        if x.ndim != 2 or x.shape[1] != self.num_features:
            raise ValueError(
                f"AutoContextForest.{where}: features must be (N, "
                f"{self.num_features}) in the model's layout, got {x.shape}"
            )
        if not np.all(np.isfinite(x)):
            rows = np.flatnonzero(~np.all(np.isfinite(x), axis=1))
            raise ValueError(
                f"AutoContextForest.{where}: non-finite features in rows {rows[:10].tolist()}"
            )
        return x

    @staticmethod
    def _with_context(x: np.ndarray, context: np.ndarray | None) -> np.ndarray:
        return x if context is None else np.concatenate([x, context[:, None]], axis=1)

    def _assign_folds(self, groups: np.ndarray) -> np.ndarray:
        uniq = np.unique(groups)
        if uniq.size < self.n_folds and self.n_layers > 1:
            raise ValueError(
                f"AutoContextForest.fit: {uniq.size} groups cannot fill "
                f"{self.n_folds} folds for out-of-fold context"
            )
        order = np.random.default_rng([self.seed, 7919]).permutation(uniq.size)
        fold_of_group = np.empty(uniq.size, np.int64)
        fold_of_group[order] = np.arange(uniq.size) % self.n_folds
        return fold_of_group[np.searchsorted(uniq, groups)]

    # ------------------------------------------------------------------ training
    def fit(self, features, labels, groups=None) -> AutoContextForest:
        """Fits all layers.

        Args:
          features: (N, F) training features in the model's layout.
          labels: (N,) bool or 0/1: True for a real (correctly placed) skeleton.
          groups: optional (N,) ints; samples of one group share a fold (for example all
            detections of one frame, so that near-duplicates do not leak across folds).
            Default: every sample its own group.

        Returns:
          self.
        """
        x = self._check_features(features, "fit")
        y = np.asarray(labels)
        if y.shape != (x.shape[0],):
            raise ValueError(
                f"AutoContextForest.fit: labels must be ({x.shape[0]},), got {y.shape}"
            )
        if not np.all(np.isin(y, (0, 1))):
            raise ValueError("AutoContextForest.fit: labels must be boolean or 0/1")
        y = y.astype(np.int64)
        if x.shape[0] < 2:
            raise ValueError(f"AutoContextForest.fit: need at least 2 samples, got {x.shape[0]}")
        g = np.arange(x.shape[0]) if groups is None else np.asarray(groups)
        if g.shape != (x.shape[0],):
            raise ValueError(
                f"AutoContextForest.fit: groups must be ({x.shape[0]},), got {g.shape}"
            )
        if self.flip_augment:
            x = np.concatenate([x, flip_features(x)])
            y = np.concatenate([y, y])
            g = np.concatenate([g, g])
        folds = self._assign_folds(g)
        self.fold_ids_ = folds
        self.fold_train_rows_: list[list[np.ndarray]] = []
        self.train_context_: list[np.ndarray | None] = [None]
        self.layers_ = []
        self._packed = None
        context = None
        for layer in range(self.n_layers):
            xl = self._with_context(x, context)
            self.layers_.append(self._forest(layer, -1).fit(xl, y))
            if layer == self.n_layers - 1:
                break
            oof = np.empty(x.shape[0])
            rows_per_fold = []
            for k in range(self.n_folds):
                held = folds == k
                train_rows = np.flatnonzero(~held)
                rows_per_fold.append(train_rows)
                model = self._forest(layer, k).fit(xl[train_rows], y[train_rows])
                oof[held] = _positive_proba(model, xl[held])
            self.fold_train_rows_.append(rows_per_fold)
            self.train_context_.append(oof)
            context = oof
        return self

    # ------------------------------------------------------------------ inference
    def predict_all_layers(self, features) -> np.ndarray:
        """(n_layers, N) probabilities of every layer for N skeletons."""
        if not self.is_fitted:
            raise ValueError("AutoContextForest: the model is not fitted")
        x = self._check_features(features, "predict_all_layers")
        out = np.empty((self.n_layers, x.shape[0]))
        if self._packed is None:  # reset by fit and load
            self._packed = [PackedForest(m) for m in self.layers_]
        context = None
        for layer, model in enumerate(self._packed):
            if x.shape[0]:
                context = _positive_proba(model, self._with_context(x, context))
            else:
                context = np.zeros(0)
            out[layer] = context
        return out

    def predict_proba(self, features, layer: int | None = None) -> np.ndarray:
        """Probability that each skeleton is real.

        Args:
          features: (N, F) features in the model's layout.
          layer: 1-based layer whose output to return; default ``test_layer``.

        Returns:
          (N,) float in [0, 1].
        """
        layer = self.test_layer if layer is None else int(layer)
        if not 1 <= layer <= self.n_layers:
            raise ValueError(
                f"AutoContextForest.predict_proba: layer must be in [1, "
                f"{self.n_layers}], got {layer}"
            )
        return self.predict_all_layers(features)[layer - 1]

    def digest(self) -> str:
        """SHA-256 of the fitted trees (structure, thresholds, leaf values): equal for equal
        forests whatever process built or loaded them (a pickle is not: it differs between
        two loads of the same file)."""
        if not self.is_fitted:
            raise ValueError("AutoContextForest.digest: the model is not fitted")
        h = hashlib.sha256()
        for layer in self.layers_:
            h.update(np.asarray(layer.classes_).tobytes())
            for est in layer.estimators_:
                t = est.tree_
                for a in (t.children_left, t.children_right, t.feature, t.threshold, t.value):
                    h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()

    # ------------------------------------------------------------------ persistence
    @staticmethod
    def _sidecar(path: pathlib.Path) -> pathlib.Path:
        return path.with_name(path.name + ".json")

    def save(self, path) -> pathlib.Path:
        """Writes ``path`` (skops) and ``path.json`` (hyper-parameters, feature layout).

        The skops archive is deflate-compressed: most of an uncompressed one is its JSON
        schema, which compresses well (sizes in docs/prior_fusion.md).
        """
        if not self.is_fitted:
            raise ValueError("AutoContextForest.save: the model is not fitted")
        path = pathlib.Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {
            "format": _FORMAT,
            "format_version": _FORMAT_VERSION,
            "hyperparameters": self.hyperparameters(),
            "feature_layout": self.feature_layout(),
        }
        for target, write in (
            (
                path,
                lambda p: sio.dump(
                    list(self.layers_), p, compression=zipfile.ZIP_DEFLATED, compresslevel=9
                ),
            ),
            (self._sidecar(path), lambda p: p.write_text(json.dumps(meta, indent=1))),
        ):
            tmp = target.with_name(target.name + ".tmp")
            write(tmp)
            os.replace(tmp, target)
        return path

    @classmethod
    def load(cls, path, feature_names=FEATURE_NAMES) -> AutoContextForest:
        """Loads a model written by :meth:`save`.

        Args:
          path: the skops file; its sidecar ``path.json`` must be beside it.
          feature_names: the feature layout the caller will feed; a model saved with any
            other layout (names, count or version) is refused.

        Raises:
          ValueError: missing sidecar, foreign format, other feature layout, or a file with
            types outside :data:`TRUSTED_TYPES`.
        """
        path = pathlib.Path(path)
        side = cls._sidecar(path)
        if not path.is_file():
            raise ValueError(f"AutoContextForest.load: no model file {path}")
        if not side.is_file():
            raise ValueError(f"AutoContextForest.load: missing sidecar {side} (feature layout)")
        meta = json.loads(side.read_text())
        if meta.get("format") != _FORMAT or meta.get("format_version") != _FORMAT_VERSION:
            raise ValueError(
                f"AutoContextForest.load: {side} is not a {_FORMAT} v"
                f"{_FORMAT_VERSION} sidecar (got {meta.get('format')!r} v"
                f"{meta.get('format_version')!r})"
            )
        layout = meta["feature_layout"]
        expected = [str(s) for s in feature_names]
        if (
            layout.get("version") != FEATURE_VERSION
            or layout.get("count") != len(expected)
            or layout.get("names") != expected
        ):
            diff = [f"{a!r} != {b!r}" for a, b in zip(layout.get("names", []), expected) if a != b][
                :3
            ]
            raise ValueError(
                f"AutoContextForest.load: {path} was saved with another feature layout "
                f"(version {layout.get('version')}, {layout.get('count')} features; expected "
                f"version {FEATURE_VERSION}, {len(expected)} features"
                + (f"; first differences: {', '.join(diff)}" if diff else "")
                + ")"
            )
        untrusted = sio.get_untrusted_types(file=path)
        foreign = sorted(set(untrusted) - set(TRUSTED_TYPES))
        if foreign:
            raise ValueError(
                f"AutoContextForest.load: {path} contains untrusted types "
                f"{foreign}; refusing to load"
            )
        layers = sio.load(path, trusted=list(TRUSTED_TYPES))
        hp = meta["hyperparameters"]
        model = cls(
            hp["n_layers"],
            hp["n_estimators"],
            hp["max_depth"],
            hp["seed"],
            hp["flip_augment"],
            n_folds=hp["n_folds"],
            test_layer=hp["test_layer"],
            feature_names=expected,
            min_samples_leaf=hp["min_samples_leaf"],
        )
        if (
            not isinstance(layers, list)
            or len(layers) != model.n_layers
            or not all(isinstance(m, RandomForestClassifier) for m in layers)
        ):
            raise ValueError(
                f"AutoContextForest.load: {path} does not hold {model.n_layers} random forests"
            )
        for i, m in enumerate(layers):
            want = model.num_features + (1 if i else 0)
            if m.n_features_in_ != want:
                raise ValueError(
                    f"AutoContextForest.load: layer {i + 1} of {path} expects "
                    f"{m.n_features_in_} features, the layout gives {want}"
                )
        model.layers_ = layers
        model._packed = None
        return model
