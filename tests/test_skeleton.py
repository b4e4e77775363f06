"""Tests of the skeleton definitions and the COCO-17 → MVOR-10 conversion."""

import numpy as np
import pytest

from mvpose_jax import skeleton as sk


def test_tree_is_rooted_at_neck_with_nine_edges():
    assert sk.PARENTS[sk.ROOT] == -1 and sk.ROOT == sk.JOINT_INDEX["neck"]
    assert (sk.PARENTS == -1).sum() == 1
    assert len(sk.TREE_EDGES) == 9
    for parent, child in sk.TREE_EDGES:
        assert sk.PARENTS[child] == parent
    # every joint reaches the root
    for j in range(sk.NUM_JOINTS):
        seen, k = set(), j
        while k != -1:
            assert k not in seen
            seen.add(k)
            k = sk.PARENTS[k]
    # edges are top-down: a parent appears before its children
    order = [sk.ROOT] + [c for _, c in sk.TREE_EDGES]
    assert sorted(order) == list(range(sk.NUM_JOINTS))
    for p, c in sk.TREE_EDGES:
        assert order.index(p) < order.index(c)


def test_draw_edges_contain_tree_edges_plus_hip_hip():
    draw = {frozenset(e) for e in sk.DRAW_EDGES}
    tree = {frozenset(e) for e in sk.TREE_EDGES}
    assert tree <= draw and draw - tree == {frozenset((sk.LHIP, sk.RHIP))}


def test_flip_is_an_involution_that_swaps_sides():
    assert np.array_equal(sk.FLIP_PERM[sk.FLIP_PERM], np.arange(sk.NUM_JOINTS))
    for left, right in sk.LR_PAIRS:
        assert sk.JOINT_NAMES[left].startswith("left_")
        assert sk.JOINT_NAMES[right] == sk.JOINT_NAMES[left].replace("left_", "right_")
        assert sk.FLIP_PERM[left] == right
    x = np.random.default_rng(0).normal(size=(4, sk.NUM_JOINTS, 3))
    f = sk.flip_keypoints(x)
    assert np.array_equal(f[:, sk.LSHO], x[:, sk.RSHO])
    assert np.array_equal(sk.flip_keypoints(f), x)
    with pytest.raises(ValueError, match="10 joints"):
        sk.flip_keypoints(np.zeros((9, 3)))


def _coco(**points):
    out = np.zeros((17, 3))
    for name, (x, y) in points.items():
        out[sk.COCO_NAMES.index(name)] = (x, y, 2)
    return out


def test_coco_head_rules_in_order():
    both_eyes = _coco(
        left_eye=(10, 20), right_eye=(14, 22), nose=(0, 0), left_ear=(5, 5), right_ear=(7, 7)
    )
    np.testing.assert_allclose(sk.coco17_to_mvor10(both_eyes)[sk.HEAD], (12, 21, 1))
    ears = _coco(left_ear=(2, 4), right_ear=(6, 8), nose=(100, 100), left_eye=(50, 50))
    np.testing.assert_allclose(sk.coco17_to_mvor10(ears)[sk.HEAD], (4, 6, 1))
    nose = _coco(nose=(3, 9), left_eye=(50, 50), right_ear=(70, 70))
    np.testing.assert_allclose(sk.coco17_to_mvor10(nose)[sk.HEAD], (3, 9, 1))
    one_eye = _coco(right_eye=(31, 32), left_ear=(1, 1))
    np.testing.assert_allclose(sk.coco17_to_mvor10(one_eye)[sk.HEAD], (31, 32, 1))
    both_single_eyes_missing_pair = _coco(left_eye=(1, 1), right_ear=(5, 5))
    np.testing.assert_allclose(
        sk.coco17_to_mvor10(both_single_eyes_missing_pair)[sk.HEAD], (1, 1, 1)
    )
    right_before_left = _coco(right_ear=(4, 4), left_ear=(0, 0))
    right_before_left[sk.COCO_NAMES.index("left_ear"), 2] = 0
    np.testing.assert_allclose(sk.coco17_to_mvor10(right_before_left)[sk.HEAD], (4, 4, 1))
    one_ear = _coco(left_ear=(8, 9))
    np.testing.assert_allclose(sk.coco17_to_mvor10(one_ear)[sk.HEAD], (8, 9, 1))
    assert sk.coco17_to_mvor10(np.zeros((17, 3)))[sk.HEAD, 2] == 0


def test_coco_neck_and_limbs():
    c = _coco(left_shoulder=(10, 10), right_shoulder=(20, 30), left_wrist=(1, 2), right_hip=(5, 6))
    m = sk.coco17_to_mvor10(c)
    np.testing.assert_allclose(m[sk.NECK], (15, 20, 1))
    np.testing.assert_allclose(m[sk.LSHO], (10, 10, 1))
    np.testing.assert_allclose(m[sk.LWRI], (1, 2, 1))
    np.testing.assert_allclose(m[sk.RHIP], (5, 6, 1))
    assert m[sk.LHIP, 2] == 0 and m[sk.RWRI, 2] == 0
    single = sk.coco17_to_mvor10(_coco(right_shoulder=(7, 8)))
    np.testing.assert_allclose(single[sk.NECK], (7, 8, 1))
    left_only = sk.coco17_to_mvor10(_coco(left_shoulder=(3, 4)))
    np.testing.assert_allclose(left_only[sk.NECK], (3, 4, 1))
    batch = sk.coco17_to_mvor10(np.stack([c, np.zeros((17, 3))]))
    assert batch.shape == (2, 10, 3) and batch[1, :, 2].sum() == 0
    with pytest.raises(ValueError, match="17, 3"):
        sk.coco17_to_mvor10(np.zeros((10, 3)))


def test_tree_depths():
    d = sk.tree_depths()
    assert d[sk.NECK] == 0 and d[sk.HEAD] == 1 and d[sk.LWRI] == 3 and d[sk.LHIP] == 2
