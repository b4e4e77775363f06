"""Structured-SVM learning of the pictorial-structures model on tiny toy training sets."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mvpose_jax.ops.tree import tree_backtrack, tree_max_product
from mvpose_jax.pictorial import PSConfig, extract_candidates, init_params, potentials, toy
from mvpose_jax.pictorial.learning import (
    TrainView,
    assign_types,
    build_examples,
    fit,
    fit_mixtures,
    initial_params,
    loss_terms,
    margins,
    positive_coverage,
)
from mvpose_jax.skeleton import NUM_JOINTS, PARENTS, ROOT

CFG = PSConfig(num_types=2, num_candidates=8, max_people=3, num_roots=8)


def toy_views(seed, n=6):
    rng = np.random.default_rng(seed)
    cam = toy.toy_camera()
    views = []
    for i in range(n):
        k = i % 3
        people = [
            toy.toy_person(
                [rng.uniform(-900, 900), rng.uniform(-300, 0), rng.uniform(2600, 3400)], rng, 40.0
            )
            for _ in range(k)
        ]
        uv = (
            np.stack([toy.project_np(cam, p) for p in people])
            if k
            else np.zeros((0, NUM_JOINTS, 2))
        )
        scores = toy.score_maps(uv, (30, 40), clutter=2, rng=rng)
        kp = np.concatenate([uv, np.full(uv.shape[:2] + (1,), 2.0)], -1)
        if k:
            kp[0, 8, 2] = 0  # an unannotated wrist: latent in the positive
        views.append(TrainView(scores, toy.scene_depth(cam, people), cam, kp))
    return views


def test_mixtures_recover_offset_clusters():
    rng = np.random.default_rng(0)
    base = toy.project_np(toy.toy_camera(), toy.toy_person([0, 0, 3000]))
    kps = []
    for i in range(40):
        kp = base.copy()
        for c in toy_order()[1:]:  # second mode: every child moved by (+25, -10) px
            p = PARENTS[c]
            shift = np.array([25.0, -10.0]) * (i % 2)
            kp[c] = kp[p] + base[c] - base[p] + shift + rng.normal(scale=1.0, size=2)
        kps.append(np.concatenate([kp, np.full((NUM_JOINTS, 1), 2.0)], -1))
    kps = np.stack(kps)
    anchors, root_centres = fit_mixtures(kps, 2, seed=0)
    types = assign_types(kps, anchors, root_centres)
    for c in range(NUM_JOINTS):
        if PARENTS[c] < 0:
            continue
        off = kps[:, c, :2] - kps[:, PARENTS[c], :2]
        # the two anchors are the two cluster means, and types split the samples by mode
        for t in range(2):
            np.testing.assert_allclose(anchors[c, t], off[types[:, c] == t].mean(0), atol=1e-3)
        assert len(set(zip(types[:, c], np.arange(40) % 2))) == 2
    assert set(types[:, ROOT]) == {0, 1}
    kps[3, 2, 2] = 0
    assert assign_types(kps[3:4], anchors, root_centres)[0, 2] == -1
    with pytest.raises(ValueError, match="at least num_types"):
        fit_mixtures(kps[:1], 2)


def toy_order():
    order = [ROOT]
    for node in order:
        order += [c for c in range(NUM_JOINTS) if PARENTS[c] == node]
    return order


def test_subgradient_of_the_max_is_the_argmax_features():
    views = toy_views(1, n=6)
    rng = np.random.default_rng(0)
    params = initial_params(views, CFG)
    params = params.with_weights(
        {
            **params.weights(),  # random biases: no ties in the argmax
            "b_node": jnp.asarray(rng.normal(size=params.b_node.shape), jnp.float32),
            "b_edge": jnp.asarray(rng.normal(size=params.b_edge.shape), jnp.float32),
        }
    )
    v = views[1]
    cand = jax.jit(extract_candidates, static_argnames="config")(
        jnp.asarray(v.scores), jnp.asarray(v.depth, jnp.float32), v.camera, config=CFG
    )

    def best(weights):
        un, pw, mask = potentials(params.with_weights(weights), cand, CFG)
        return jnp.max(
            tree_max_product(un, pw, tuple(int(p) for p in PARENTS), state_mask=mask).root_scores
        )

    g = jax.jit(jax.grad(best))(params.weights())
    un, pw, mask = potentials(params, cand, CFG)
    res = tree_max_product(un, pw, tuple(int(p) for p in PARENTS), state_mask=mask)
    states = np.asarray(tree_backtrack(res, jnp.argmax(res.root_scores)))
    types = states % CFG.num_types
    onehot = np.zeros((NUM_JOINTS, CFG.num_types))
    onehot[np.arange(NUM_JOINTS), types] = 1
    np.testing.assert_allclose(np.asarray(g["b_node"]), onehot, atol=1e-6)
    edge = np.zeros((NUM_JOINTS, CFG.num_types, CFG.num_types))
    for c in range(NUM_JOINTS):
        if PARENTS[c] >= 0:
            edge[c, types[PARENTS[c]], types[c]] = 1
    np.testing.assert_allclose(np.asarray(g["b_edge"]), edge, atol=1e-6)


@pytest.mark.parametrize("positives", [pytest.param("annotated", marks=pytest.mark.slow), "latent"])
def test_learning_increases_the_margin(positives):
    views = toy_views(2)
    init = initial_params(views, CFG)
    pos, neg = build_examples(views, init, CFG, positives=positives)
    assert pos.weight.shape[0] == 6 and float(neg.weight.sum()) >= 2
    before = loss_terms(init, pos, neg, CFG, 8)
    m0 = margins(init, pos, neg, CFG)
    params, hist = fit(
        views, CFG, steps=40, learning_rate=0.05, batch_size=8, seed=0, positives=positives
    )
    after = loss_terms(params, pos, neg, CFG, 8)
    m1 = margins(params, pos, neg, CFG)
    assert params.trained and not init.trained
    assert np.all(m1["negative"] > 1.0) and np.all(m1["positive"] > 0.0)
    assert hist["num_positives"] == 6
    if positives == "annotated":
        assert sum(map(float, after)) < 0.5 * sum(map(float, before))
        assert m1["structured"].mean() > m0["structured"].mean()
        assert m1["structured"].min() > m0["structured"].min()
        assert hist["loss"][-1] < hist["loss"][0]
    else:  # the neutral start already separates this toy set; learning keeps it so
        assert sum(map(float, after)) <= sum(map(float, before)) + 1e-6
        assert m1["structured"].min() >= 0.0


def test_learning_rejects_bad_setups():
    views = toy_views(3, n=2)
    with pytest.raises(ValueError, match="argmax"):
        fit(views, dataclasses.replace(CFG, mode="argmax"))
    with pytest.raises(ValueError, match="no training views"):
        build_examples([], init_params(CFG), CFG)
    with pytest.raises(ValueError, match="no annotated person"):
        initial_params([views[0]], CFG)
    with pytest.raises(ValueError, match="at least num_types"):
        initial_params(views, CFG)  # a single annotated person for two mixture types
    bad = views[1].scores.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        TrainView(bad, views[1].depth, views[1].camera, views[1].keypoints)
    with pytest.raises(ValueError, match="does not match"):
        TrainView(views[1].scores, views[1].depth[:10], views[1].camera, views[1].keypoints)


def test_latent_positives_keep_the_detector_evidence():
    """With the annotation alone as the positive, candidates next to it carry their cell's
    peak score and zero loss, so the hinge pushes every appearance weight below zero; latent
    positives (the best candidate within the radius) keep them positive."""
    views = toy_views(4, n=12)
    kw = dict(steps=60, learning_rate=0.05, batch_size=16, seed=0)
    latent, _ = fit(views, CFG, positives="latent", **kw)
    annotated, _ = fit(views, CFG, positives="annotated", **kw)
    assert np.all(np.asarray(latent.alpha) > 0.5), np.asarray(latent.alpha)
    assert np.all(np.asarray(annotated.alpha) < np.asarray(latent.alpha))
    assert np.mean(np.asarray(annotated.alpha)) < 0.2
    with pytest.raises(ValueError, match="positives must be"):
        build_examples(views, latent, CFG, positives="truth")


def test_occluded_joints_can_be_latent():
    """occluded="latent" frees an occluded joint exactly as if it were unannotated (no anchor,
    no loss); "annotated" anchors it like a visible one."""
    views = toy_views(5, n=3)
    v = views[1]  # one person
    occ, unann = v.keypoints.copy(), v.keypoints.copy()
    occ[0, 3, 2], unann[0, 3, 2] = 1.0, 0.0
    as_occ = [TrainView(v.scores, v.depth, v.camera, occ)]
    as_unann = [TrainView(v.scores, v.depth, v.camera, unann)]
    init = initial_params(toy_views(5), CFG)
    free, _ = build_examples(as_occ, init, CFG, occluded="latent")
    ref, _ = build_examples(as_unann, init, CFG)
    anchored, _ = build_examples(as_occ, init, CFG, occluded="annotated")
    k, m = CFG.num_candidates, CFG.num_types  # states: (K detected + 1 annotated) x types
    mask = lambda ex: np.asarray(ex.gt_mask)[0, 3].reshape(k + 1, m)[:k]
    np.testing.assert_array_equal(mask(free), mask(ref))  # every detected candidate allowed
    assert mask(free).sum() > 0
    np.testing.assert_array_equal(np.asarray(free.delta)[0, 3], np.asarray(ref.delta)[0, 3])
    assert np.asarray(anchored.gt_mask)[0, 3].sum() < np.asarray(free.gt_mask)[0, 3].sum()
    assert np.asarray(anchored.delta)[0, 3].max() > 0 == np.asarray(free.delta)[0, 3].max()
    with pytest.raises(ValueError, match="occluded must be"):
        build_examples(as_occ, init, CFG, occluded="visible")


def test_min_alpha_bounds_the_appearance_weights():
    views = toy_views(4, n=12)
    kw = dict(steps=60, learning_rate=0.05, batch_size=16, seed=0, positives="annotated")
    free, _ = fit(views, CFG, **kw)
    projected, _ = fit(views, CFG, min_alpha=0.1, **kw)
    assert np.asarray(free.alpha).min() < 0.1, np.asarray(free.alpha)
    assert np.asarray(projected.alpha).min() >= 0.1


def test_positive_coverage_reads_what_the_positives_offer():
    views = toy_views(2)
    init = initial_params(views, CFG)
    pos, _ = build_examples(views, init, CFG)
    cov = positive_coverage(pos, CFG)
    assert sum(cov["joints"]) > 0 and len(cov["detected"]) == NUM_JOINTS
    # The toy maps peak at every annotated joint: each has a detected zero-loss candidate.
    for j, n in enumerate(cov["joints"]):
        if n:
            assert cov["detected"][j] == 1.0 and 0.0 <= cov["outscored"][j] < 1.0
    # Erase the maps around the annotations: nothing detected there; clutter outscores.
    blank = []
    for v in views:
        s = v.scores.copy()
        for kp in v.keypoints:
            for j in range(NUM_JOINTS):
                c, r = (kp[j, :2] * CFG.input_scale - CFG.offset) / CFG.stride
                r0, c0 = int(round(r)), int(round(c))
                s[j, max(r0 - 2, 0) : r0 + 3, max(c0 - 2, 0) : c0 + 3] = 0.0
        blank.append(TrainView(s, v.depth, v.camera, v.keypoints))
    pos_b, _ = build_examples(blank, init, CFG)
    cov_b = positive_coverage(pos_b, CFG)
    assert np.mean(cov_b["detected"]) < 0.5 * np.mean(cov["detected"])
    assert np.mean(cov_b["outscored"]) > np.mean(cov["outscored"])
