"""Room-frame skeleton features for the operating-room prior (paper Section 3.2)."""

from __future__ import annotations

import itertools

import numpy as np

from mvpose_jax.skeleton import FLIP_PERM, JOINT_NAMES, NUM_JOINTS

#: version of the feature layout; bump whenever the columns below change meaning.
FEATURE_VERSION = 1
#: the (a, b) joint pairs of the displacement block, a < b, in lexicographic order.
JOINT_PAIRS: tuple[tuple[int, int], ...] = tuple(itertools.combinations(range(NUM_JOINTS), 2))
_AXES = ("x", "y", "z")
#: name of the auto-context column appended by layers >= 2.
CONTEXT_FEATURE = "context/previous_layer_proba"


def _feature_names() -> tuple[str, ...]:
    names = [f"pos/{JOINT_NAMES[j]}/{a}" for j in range(NUM_JOINTS) for a in _AXES]
    names += [f"disp/{JOINT_NAMES[i]}->{JOINT_NAMES[j]}/{a}" for i, j in JOINT_PAIRS for a in _AXES]
    names += [f"valid/{JOINT_NAMES[j]}" for j in range(NUM_JOINTS)]
    names.append("score")
    return tuple(names)


#: the column names of :func:`skeleton_features`, in order.
FEATURE_NAMES: tuple[str, ...] = _feature_names()
NUM_FEATURES = len(FEATURE_NAMES)


def feature_layout() -> dict:
    """The feature layout as a JSON-able dict (stored beside saved models)."""
    return {"version": FEATURE_VERSION, "count": NUM_FEATURES, "names": list(FEATURE_NAMES)}


def _check_skeletons(joints_room, valid, scores, where: str):
    joints = np.asarray(joints_room, np.float64)
    valid = np.asarray(valid)
    scores = np.asarray(scores, np.float64)
    if joints.ndim != 3 or joints.shape[1:] != (NUM_JOINTS, 3):
        raise ValueError(f"{where}: joints_room must be (N, {NUM_JOINTS}, 3), got {joints.shape}")
    n = joints.shape[0]
    if valid.shape != (n, NUM_JOINTS):
        raise ValueError(f"{where}: valid must be ({n}, {NUM_JOINTS}), got {valid.shape}")
    if valid.dtype != bool:
        if not np.all(np.isin(valid, (0, 1))):
            raise ValueError(
                f"{where}: valid must be boolean (or 0/1), got values {np.unique(valid)[:5]}"
            )
        valid = valid.astype(bool)
    if scores.shape != (n,):
        raise ValueError(f"{where}: scores must be ({n},), got {scores.shape}")
    if not np.all(np.isfinite(scores)):
        bad = np.flatnonzero(~np.isfinite(scores))
        raise ValueError(f"{where}: non-finite scores at rows {bad[:10].tolist()}")
    bad = valid & ~np.all(np.isfinite(joints), axis=-1)
    if np.any(bad):
        rows, cols = np.nonzero(bad)
        raise ValueError(
            f"{where}: non-finite coordinates on valid joints, e.g. skeleton "
            f"{rows[0]} joint {JOINT_NAMES[cols[0]]} ({int(bad.sum())} in all); "
            "mark missing joints invalid instead"
        )
    return joints, valid, scores


def skeleton_features(joints_room, valid, scores) -> np.ndarray:
    """Features of N room-frame skeletons (layout in docs/prior_fusion.md).

    Args:
      joints_room: (N, J, 3) float, joint positions in the room frame, mm.
      valid: (N, J) bool, True where a joint has a 3D position.
      scores: (N,) float, the single-view detection scores.

    Returns:
      (N, F) float64 with F = :data:`NUM_FEATURES`; finite everywhere.

    Raises:
      ValueError: on wrong shapes, non-finite scores or non-finite valid joints.
    """
    joints, valid, scores = _check_skeletons(joints_room, valid, scores, "skeleton_features")
    n = joints.shape[0]
    pos = np.where(valid[..., None], joints, 0.0)
    a_idx = np.array([p[0] for p in JOINT_PAIRS])
    b_idx = np.array([p[1] for p in JOINT_PAIRS])
    pair_ok = valid[:, a_idx] & valid[:, b_idx]
    disp = np.where(pair_ok[..., None], pos[:, b_idx] - pos[:, a_idx], 0.0)
    return np.concatenate(
        [
            pos.reshape(n, NUM_JOINTS * 3),
            disp.reshape(n, len(JOINT_PAIRS) * 3),
            valid.astype(np.float64),
            scores[:, None],
        ],
        axis=1,
    )


def flip_skeletons(joints_room, valid):
    """Exchanges the left and right labels of skeletons (the paper's flip augmentation).

    The geometry is untouched: joint ``i`` of the result is joint ``FLIP_PERM[i]`` of the
    input, so a skeleton whose sides were detected the wrong way round becomes the one with
    the right labels.

    Args:
      joints_room: (N, J, 3) mm.
      valid: (N, J) bool.

    Returns:
      (joints (N, J, 3), valid (N, J)).
    """
    joints = np.asarray(joints_room)
    valid = np.asarray(valid)
    if joints.ndim != 3 or joints.shape[1:] != (NUM_JOINTS, 3) or valid.shape != joints.shape[:2]:
        raise ValueError(
            f"flip_skeletons: expected joints (N, {NUM_JOINTS}, 3) and valid "
            f"(N, {NUM_JOINTS}), got {joints.shape} and {valid.shape}"
        )
    return joints[:, FLIP_PERM], valid[:, FLIP_PERM]


def _flip_columns() -> tuple[np.ndarray, np.ndarray]:
    """Column map (src, sign) with flipped[:, k] = sign[k] * features[:, src[k]]."""
    index = {name: k for k, name in enumerate(FEATURE_NAMES)}
    src = np.zeros(NUM_FEATURES, np.int64)
    sign = np.ones(NUM_FEATURES)
    for k, name in enumerate(FEATURE_NAMES):
        parts = name.split("/")
        if parts[0] in ("pos", "valid"):
            j = JOINT_NAMES.index(parts[1])
            parts[1] = JOINT_NAMES[FLIP_PERM[j]]
        elif parts[0] == "disp":
            a, b = (JOINT_NAMES.index(s) for s in parts[1].split("->"))
            fa, fb = int(FLIP_PERM[a]), int(FLIP_PERM[b])
            if fa > fb:  # the pair is stored the other way round: X_a - X_b = -(X_b - X_a)
                fa, fb = fb, fa
                sign[k] = -1.0
            parts[1] = f"{JOINT_NAMES[fa]}->{JOINT_NAMES[fb]}"
        src[k] = index["/".join(parts)]
    return src, sign


_FLIP_SRC, _FLIP_SIGN = _flip_columns()


def flip_features(features) -> np.ndarray:
    """Features of the side-flipped skeletons, computed from the features directly.

    ``flip_features(skeleton_features(j, v, s)) == skeleton_features(*flip_skeletons(j, v), s)``.
    Extra trailing columns (an auto-context probability) are passed through unchanged.

    Args:
      features: (N, F') with F' >= :data:`NUM_FEATURES`, the first F columns in the layout
        of :func:`skeleton_features`.
    """
    features = np.asarray(features, np.float64)
    if features.ndim != 2 or features.shape[1] < NUM_FEATURES:
        raise ValueError(
            f"flip_features: expected (N, >= {NUM_FEATURES}) features, got {features.shape}"
        )
    out = features.copy()
    out[:, :NUM_FEATURES] = features[:, _FLIP_SRC] * _FLIP_SIGN
    return out
