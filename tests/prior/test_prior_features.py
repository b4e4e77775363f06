"""Skeleton features and labels of the operating-room prior."""

import itertools

import numpy as np
import pytest

from mvpose_jax.prior import (
    FEATURE_NAMES,
    NUM_FEATURES,
    feature_layout,
    flip_features,
    flip_skeletons,
    label_skeletons,
    skeleton_features,
)
from mvpose_jax.skeleton import FLIP_PERM, HEAD, JOINT_NAMES, LSHO, NECK, NUM_JOINTS, RSHO


def _skeletons(seed, n=7):
    rng = np.random.default_rng(seed)
    joints = rng.normal(size=(n, NUM_JOINTS, 3)) * 400 + [0, 0, 1500]
    valid = rng.random((n, NUM_JOINTS)) > 0.25
    scores = rng.normal(size=n)
    return joints, valid, scores


def _features_by_definition(joints, valid, score):
    """Column by column from the names: the brute-force oracle."""
    names = {n: i for i, n in enumerate(JOINT_NAMES)}
    axis = {"x": 0, "y": 1, "z": 2}
    row = []
    for name in FEATURE_NAMES:
        parts = name.split("/")
        if parts[0] == "pos":
            j = names[parts[1]]
            row.append(joints[j, axis[parts[2]]] if valid[j] else 0.0)
        elif parts[0] == "disp":
            a, b = (names[s] for s in parts[1].split("->"))
            ok = valid[a] and valid[b]
            row.append(joints[b, axis[parts[2]]] - joints[a, axis[parts[2]]] if ok else 0.0)
        elif parts[0] == "valid":
            row.append(float(valid[names[parts[1]]]))
        else:
            row.append(score)
    return np.array(row)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_features_match_definition(seed):
    joints, valid, scores = _skeletons(seed)
    f = skeleton_features(joints, valid, scores)
    assert f.shape == (joints.shape[0], NUM_FEATURES)
    assert NUM_FEATURES == NUM_JOINTS * 3 + 45 * 3 + NUM_JOINTS + 1
    for n in range(joints.shape[0]):
        np.testing.assert_allclose(f[n], _features_by_definition(joints[n], valid[n], scores[n]))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_features_invariant_to_skeleton_order(seed):
    joints, valid, scores = _skeletons(seed, n=9)
    perm = np.random.default_rng(seed + 10).permutation(9)
    f = skeleton_features(joints, valid, scores)
    fp = skeleton_features(joints[perm], valid[perm], scores[perm])
    np.testing.assert_array_equal(fp, f[perm])
    # A row depends on its skeleton only, not on the company it is computed in.
    for n in range(3):
        np.testing.assert_array_equal(
            skeleton_features(joints[n : n + 1], valid[n : n + 1], scores[n : n + 1])[0], f[n]
        )


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_flip_features_equals_features_of_flipped_skeletons(seed):
    joints, valid, scores = _skeletons(seed)
    fj, fv = flip_skeletons(joints, valid)
    np.testing.assert_array_equal(fj[:, 2], joints[:, 3])
    np.testing.assert_array_equal(fv, valid[:, FLIP_PERM])
    f = skeleton_features(joints, valid, scores)
    np.testing.assert_allclose(flip_features(f), skeleton_features(fj, fv, scores))
    np.testing.assert_allclose(flip_features(flip_features(f)), f)
    # extra trailing columns (auto-context) pass through
    ext = np.concatenate([f, np.arange(len(f))[:, None]], axis=1)
    np.testing.assert_allclose(flip_features(ext)[:, -1], np.arange(len(f)))


def test_missing_joints_fill_and_nan_free():
    joints, valid, scores = _skeletons(5, n=4)
    joints[~valid] = np.nan  # coordinates of invalid joints are never read
    valid[0] = False
    f = skeleton_features(joints, valid, scores)
    assert np.all(np.isfinite(f))
    assert np.all(f[0, :-1] == 0.0) and f[0, -1] == scores[0]
    empty = skeleton_features(
        np.zeros((0, NUM_JOINTS, 3)), np.zeros((0, NUM_JOINTS), bool), np.zeros(0)
    )
    assert empty.shape == (0, NUM_FEATURES)


def test_feature_layout_names_unique():
    layout = feature_layout()
    assert layout["count"] == NUM_FEATURES == len(set(layout["names"]))
    pairs = {n.split("/")[1] for n in FEATURE_NAMES if n.startswith("disp/")}
    assert len(pairs) == len(list(itertools.combinations(range(NUM_JOINTS), 2)))


def test_features_bad_input():
    joints, valid, scores = _skeletons(0, n=3)
    with pytest.raises(ValueError, match=r"joints_room must be \(N, 10, 3\)"):
        skeleton_features(joints[:, :9], valid[:, :9], scores)
    with pytest.raises(ValueError, match="valid must be"):
        skeleton_features(joints, valid[:2], scores)
    with pytest.raises(ValueError, match="scores must be"):
        skeleton_features(joints, valid, scores[:2])
    bad = joints.copy()
    valid[1, 4] = True
    bad[1, 4, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite coordinates on valid joints.*skeleton 1"):
        skeleton_features(bad, valid, scores)
    with pytest.raises(ValueError, match="non-finite scores"):
        skeleton_features(joints, valid, np.array([0.0, np.inf, 1.0]))
    with pytest.raises(ValueError, match="expected"):
        flip_features(np.zeros((2, 5)))


# ---------------------------------------------------------------------------------- labels
def _gt_person(rng):
    kp = np.zeros((NUM_JOINTS, 3))
    kp[:, :2] = rng.uniform(100, 400, size=(NUM_JOINTS, 2))
    kp[:, 2] = 2
    box = np.array([*kp[:, :2].min(0), *(kp[:, :2].max(0) - kp[:, :2].min(0))])
    return kp, box


def _label_brute(uv, pv, gts, boxes, thresh, side_agnostic):
    out = []
    for n in range(uv.shape[0]):
        pos = False
        for kp, box in zip(gts, boxes):
            r = thresh * max(box[2], box[3])

            def ok(j, gj, n=n, kp=kp, r=r):
                return bool(pv[n, j] and kp[gj, 2] > 0 and np.hypot(*(uv[n, j] - kp[gj, :2])) < r)

            hn = ok(HEAD, HEAD) and ok(NECK, NECK)
            sh = ok(LSHO, LSHO) and ok(RSHO, RSHO)
            if side_agnostic:
                sh = sh or (ok(LSHO, RSHO) and ok(RSHO, LSHO))
            pos = pos or (hn and sh)
        out.append(pos)
    return np.array(out, bool)


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("side_agnostic", [True, False])
def test_labels_match_brute_force(seed, side_agnostic):
    rng = np.random.default_rng(seed)
    gts, boxes = zip(*[_gt_person(rng) for _ in range(3)])
    gts, boxes = np.stack(gts), np.stack(boxes)
    gts[0, NECK, 2] = 0  # an unannotated neck: person 0 can never give a positive
    n = 40
    src = rng.integers(0, 3, n)
    uv = (
        gts[src, :, :2]
        + rng.normal(size=(n, NUM_JOINTS, 2)) * rng.choice([5, 40, 120], n)[:, None, None]
    )
    swap = rng.random(n) < 0.3
    uv[swap, LSHO], uv[swap, RSHO] = uv[swap, RSHO].copy(), uv[swap, LSHO].copy()
    pv = rng.random((n, NUM_JOINTS)) > 0.1
    got = label_skeletons(uv, pv, gts, boxes, side_agnostic=side_agnostic)
    want = _label_brute(uv, pv, gts, boxes, 0.2, side_agnostic)
    np.testing.assert_array_equal(got, want)
    assert 0 < want.sum() < n


def test_labels_edge_cases():
    rng = np.random.default_rng(0)
    kp, box = _gt_person(rng)
    uv = kp[None, :, :2].copy()
    pv = np.ones((1, NUM_JOINTS), bool)
    assert label_skeletons(uv, pv, kp[None], box[None])[0]
    assert not label_skeletons(uv, pv, np.zeros((0, NUM_JOINTS, 3)), np.zeros((0, 4)))[0]
    pv[0, HEAD] = False
    assert not label_skeletons(uv, pv, kp[None], box[None])[0]
    assert label_skeletons(
        np.zeros((0, NUM_JOINTS, 2)), np.zeros((0, NUM_JOINTS), bool), kp[None], box[None]
    ).shape == (0,)
    with pytest.raises(ValueError, match="boxes"):
        label_skeletons(uv, pv, kp[None], np.zeros((2, 4)))
    with pytest.raises(ValueError, match="thresh"):
        label_skeletons(uv, pv, kp[None], box[None], thresh=0)
    with pytest.raises(ValueError, match="pred_uv"):
        label_skeletons(uv[:, :3], pv, kp[None], box[None])
