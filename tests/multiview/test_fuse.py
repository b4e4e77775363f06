"""Cross-view fusion (paper Section 3.3.1) on hand-made and random scenes."""

import itertools

import numpy as np
import pytest

from mvpose_jax.data.types import Skeleton3D
from mvpose_jax.multiview.fuse import fuse, fuse_with_stats
from mvpose_jax.skeleton import FLIP_PERM, HEAD, LSHO, LWRI, NECK, NUM_JOINTS, RSHO

# a standing person facing +y, room frame (z up), mm
TEMPLATE = np.array(
    [
        [0, 0, 1700],
        [0, 0, 1500],
        [-200, 0, 1450],
        [200, 0, 1450],
        [-150, 0, 1000],
        [150, 0, 1000],
        [-250, 0, 1200],
        [250, 0, 1200],
        [-250, 100, 950],
        [250, 100, 950],
    ],
    np.float64,
)


def person(offset=(0, 0, 0), noise=0.0, rng=None, flip=False, score=1.0, valid=None, view=None):
    j = TEMPLATE + np.asarray(offset, np.float64)
    if noise:
        j = j + rng.normal(size=j.shape) * noise
    v = np.ones(NUM_JOINTS, bool) if valid is None else np.asarray(valid, bool)
    if flip:
        j, v = j[FLIP_PERM], v[FLIP_PERM]
    return Skeleton3D(j, v, score, () if view is None else (view,))


def test_two_views_of_one_person_merge():
    rng = np.random.default_rng(0)
    a = person((1000, 500, 0), 20, rng)
    b = person((1000, 500, 0), 20, rng)
    out, stats = fuse_with_stats([[a], [b]])
    assert len(out) == 1 and stats.num_merges == 1
    f = out[0]
    assert f.views == (0, 1) and f.num_support == 2 and f.members == ((0, 0), (1, 0))
    np.testing.assert_allclose(f.joints, (a.joints + b.joints) / 2)
    assert f.valid.all() and np.all(f.joint_support == 2)


def test_close_heads_far_necks_stay_apart():
    a = person((0, 0, 0))
    bj = TEMPLATE.copy()
    bj[HEAD] = a.joints[HEAD] + [200, 0, 0]  # heads 20 cm apart
    bj[NECK] = a.joints[NECK] + [0, 450, 0]  # necks 45 cm apart (leaning over)
    b = Skeleton3D(bj, np.ones(NUM_JOINTS, bool), 1.0)
    out = fuse([[a], [b]])
    assert len(out) == 2 and all(f.num_support == 1 for f in out)
    # and at heads 20 cm, necks 20 cm, they do merge
    bj[NECK] = a.joints[NECK] + [200, 0, 0]
    assert len(fuse([[a], [Skeleton3D(bj, np.ones(NUM_JOINTS, bool), 1.0)]])) == 1
    # the threshold is strict and configurable
    assert (
        len(fuse([[a], [Skeleton3D(bj, np.ones(NUM_JOINTS, bool), 1.0)]], threshold_mm=200.0)) == 2
    )


def test_three_view_person_gets_support_three():
    rng = np.random.default_rng(1)
    views = [[person((500, 0, 0), 30, rng)] for _ in range(3)]
    views[1].append(person((-1500, 800, 0), 30, rng))  # a second person seen by view 1 only
    out = fuse(views)
    assert [f.num_support for f in out] == [3, 1]
    assert out[0].views == (0, 1, 2) and out[1].views == (1,)
    np.testing.assert_allclose(out[0].joints, np.mean([v[0].joints for v in views], axis=0))


def test_same_view_skeletons_never_merge():
    out = fuse([[person(), person((10, 0, 0))], []])
    assert len(out) == 2


def test_closest_pair_merges_first():
    p = person((0, 0, 0))
    near = person((50, 0, 0))
    far = person((150, 0, 0))
    out = fuse([[p], [far, near]])
    merged = [f for f in out if f.num_support == 2]
    assert len(out) == 2 and merged[0].members == ((0, 0), (1, 1))


def test_majority_vote_on_sides():
    rng = np.random.default_rng(2)
    views = [
        [person((0, 0, 0), 10, rng, flip=f, score=s)]
        for f, s in ((False, 1.0), (True, 5.0), (False, 2.0))
    ]
    f = fuse(views)[0]
    assert f.num_support == 3 and f.flipped == (False, True, False)
    # the majority's left shoulder is the template's left shoulder
    assert np.linalg.norm(f.joints[LSHO] - TEMPLATE[LSHO]) < 60
    unflipped = [views[0][0].joints, views[1][0].joints[FLIP_PERM], views[2][0].joints]
    np.testing.assert_allclose(f.joints, np.mean(unflipped, axis=0))


@pytest.mark.parametrize("flip_confident", [False, True])
def test_two_way_disagreement_follows_most_confident(flip_confident):
    a = person((0, 0, 0), score=1.0, flip=False)
    b = person((0, 30, 0), score=3.0 if flip_confident else 0.5, flip=True)
    f = fuse([[a], [b]])[0]
    assert f.num_support == 2
    if flip_confident:  # b (labels exchanged w.r.t. the template) wins
        assert f.flipped == (True, False)
        assert np.linalg.norm(f.joints[LSHO] - TEMPLATE[RSHO]) < 50
    else:
        assert f.flipped == (False, True)
        assert np.linalg.norm(f.joints[LSHO] - TEMPLATE[LSHO]) < 50
    # either way, the same physical joints were averaged together
    j = f.joints if not flip_confident else f.joints[FLIP_PERM]
    np.testing.assert_allclose(j, TEMPLATE + [0, 15, 0])


def test_missing_joints_are_handled():
    va = np.ones(NUM_JOINTS, bool)
    va[LWRI] = False
    a = person((0, 0, 0), valid=va)
    a.joints[LWRI] = np.nan  # never read
    b = person((0, 40, 0))
    vc = np.ones(NUM_JOINTS, bool)
    vc[NECK] = False
    c = person((0, 0, 0), valid=vc)
    out, stats = fuse_with_stats([[a], [b], [c]])
    assert stats.num_without_head_or_neck == 1
    full = [f for f in out if f.num_support == 2][0]
    np.testing.assert_allclose(full.joints[LWRI], b.joints[LWRI])
    assert full.joint_support[LWRI] == 1 and full.joint_support[HEAD] == 2
    single = [f for f in out if f.num_support == 1][0]
    assert not single.valid[NECK] and np.all(single.joints[NECK] == 0)
    # a shoulder missing on one side still associates by the other shoulder
    vs = np.ones(NUM_JOINTS, bool)
    vs[RSHO] = False
    d = person((0, 0, 0), valid=vs, flip=True)  # its only shoulder is labelled right
    f = fuse([[person((0, 0, 0), score=2.0)], [d]])[0]
    assert f.flipped == (False, True)
    np.testing.assert_allclose(f.joints, TEMPLATE)


def _scene(seed, n_people=4, n_views=3):
    rng = np.random.default_rng(seed)
    centres = []
    while len(centres) < n_people:
        c = rng.uniform([-2500, -2500, 0], [2500, 2500, 0])
        if all(np.linalg.norm(c - d) > 700 for d in centres):
            centres.append(c)
    views = []
    for _v in range(n_views):
        sk = [
            person(c, 40, rng, flip=rng.random() < 0.3, score=float(rng.random()))
            for c in centres
            if rng.random() < 0.8
        ]
        sk.append(
            person(
                rng.uniform([-3000, -3000, -500], [3000, 3000, 500]),
                40,
                rng,
                score=float(rng.random()),
            )
        )
        rng.shuffle(sk)
        views.append(sk)
    return views


def _canonical(out, view_map, index_map):
    result = {}
    for f in out:
        members = tuple(sorted((view_map[v], index_map[v][i]) for v, i in f.members))
        result[members] = f
    return result


@pytest.mark.parametrize("seed", range(6))
def test_independent_of_view_and_skeleton_order(seed):
    views = _scene(seed)
    ref = fuse(views)
    rng = np.random.default_rng(100 + seed)
    for _ in range(3):
        vperm = rng.permutation(len(views))
        iperms = [rng.permutation(len(views[v])) for v in vperm]
        shuffled = [[views[v][i] for i in ip] for v, ip in zip(vperm, iperms)]
        out = fuse(shuffled)
        view_map = {new: int(old) for new, old in enumerate(vperm)}
        index_map = {new: {k: int(i) for k, i in enumerate(ip)} for new, ip in enumerate(iperms)}
        a = _canonical(
            ref,
            {v: v for v in range(3)},
            {v: {i: i for i in range(len(views[v]))} for v in range(3)},
        )
        b = _canonical(out, view_map, index_map)
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_allclose(a[k].joints, b[k].joints, atol=1e-9)
            np.testing.assert_array_equal(a[k].valid, b[k].valid)
            assert a[k].score == b[k].score
            assert tuple(sorted(view_map[v] for v in b[k].views)) == a[k].views


@pytest.mark.parametrize("seed", range(4))
def test_fused_people_match_truth(seed):
    """Every merged cluster holds skeletons of one person only; people seen twice merge."""
    views = _scene(seed, n_people=5)
    for f in fuse(views):
        heads = np.array([views[v][i].joints[HEAD] for v, i in f.members])
        assert np.max(np.linalg.norm(heads - heads[0], axis=1)) < 400
        assert len({v for v, _ in f.members}) == len(f.members)


def test_pairs_are_exhaustive_brute_force():
    """No two output skeletons of disjoint views remain mergeable (termination condition)."""
    for seed in range(5):
        out = fuse(_scene(seed, n_people=6))
        for a, b in itertools.combinations(out, 2):
            if set(a.views) & set(b.views):
                continue
            dh = np.linalg.norm(a.joints[HEAD] - b.joints[HEAD])
            dn = np.linalg.norm(a.joints[NECK] - b.joints[NECK])
            assert not (dh < 300 and dn < 300)


def test_bad_input():
    ok = person()
    metres = Skeleton3D(TEMPLATE / 1000.0, np.ones(NUM_JOINTS, bool), 1.0)
    with pytest.raises(ValueError, match="view 1 skeleton 0.*look like metres"):
        fuse([[ok], [metres]])
    nan = person()
    nan.joints[3, 1] = np.nan
    with pytest.raises(
        ValueError,
        match="view 0 skeleton 1: non-finite coordinates on valid joints \\['right_shoulder'\\]",
    ):
        fuse([[ok, nan]])
    with pytest.raises(ValueError, match="non-finite score"):
        fuse([[Skeleton3D(TEMPLATE, np.ones(NUM_JOINTS, bool), float("nan"))]])
    with pytest.raises(ValueError, match=r"joints must be \(10, 3\)"):
        fuse([[Skeleton3D(TEMPLATE[:5], np.ones(5, bool), 1.0)]])
    with pytest.raises(ValueError, match="threshold_mm=0.3 looks like metres"):
        fuse([[ok]], threshold_mm=0.3)
    with pytest.raises(ValueError, match="listed under view 0 but its views are"):
        fuse([[person(view=2)]])
    with pytest.raises(ValueError, match="view 0 must be a list"):
        fuse([ok])
    with pytest.raises(ValueError, match="room_bounds_mm"):
        fuse([[ok]], room_bounds_mm=((0, 0, 0), (0, 1, 1)))


def test_empty_and_dropped_are_counted():
    assert fuse([]) == [] and fuse([[], [], []]) == []
    none_valid = Skeleton3D(np.full((NUM_JOINTS, 3), np.nan), np.zeros(NUM_JOINTS, bool), 1.0)
    camera_frame = person((0, 0, 9000))  # e.g. left in a camera frame, 9 m up
    out, stats = fuse_with_stats(
        [[person(), none_valid], [], [camera_frame, person((5, 5, 0))]],
        room_bounds_mm=((-4000, -4000, -500), (4000, 4000, 3000)),
    )
    assert stats.num_input == 4 and stats.num_empty_views == 1
    assert stats.num_dropped_no_joints == 1 and stats.num_dropped_out_of_bounds == 1
    assert len(out) == 1 and out[0].views == (0, 2) and stats.num_output == 1


def test_robust_fusion_outvotes_a_disagreeing_view():
    rng = np.random.default_rng(0)
    base = np.array([[0.0, 0, 1700], [0, 0, 1500], [-200, 0, 1450], [200, 0, 1450]])
    body = np.concatenate([base, rng.normal(0, 200, (6, 3)) + [0, 0, 1000]])
    views = []
    for v in range(3):
        j = body + rng.normal(0, 20, body.shape)
        if v == 2:
            j[LWRI] += (900.0, 0, 0)  # one view took a neighbour's wrist
        views.append([Skeleton3D(j, np.ones(10, bool), 1.0, (v,))])
    plain = fuse(views)[0]
    robust = fuse(views, robust_mm=300.0)[0]
    assert np.linalg.norm(plain.joints[LWRI] - body[LWRI]) > 250
    assert np.linalg.norm(robust.joints[LWRI] - body[LWRI]) < 50
    assert robust.joint_support[LWRI] == 2
    # Two views that disagree: the higher joint score is kept.
    js = np.ones(10)
    js[LWRI] = 0.9
    two = [
        [Skeleton3D(views[1][0].joints, np.ones(10, bool), 1.0, (0,), joint_scores=js * 0.5)],
        [Skeleton3D(views[2][0].joints, np.ones(10, bool), 1.0, (1,), joint_scores=js)],
    ]
    kept = fuse(two, robust_mm=300.0)[0]
    np.testing.assert_allclose(kept.joints[LWRI], views[2][0].joints[LWRI])
    with pytest.raises(ValueError, match="robust_mm"):
        fuse(views, robust_mm=0.3)
