"""Virtual candidates (a state for a joint the detector does not see) and the rooted
loss-augmented decode of the structured SVM."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mvpose_jax.pictorial import PSConfig, detect, extract_candidates, init_params, toy
from mvpose_jax.pictorial.candidates import with_virtual
from mvpose_jax.pictorial.learning import (
    NEIGHBOURS,
    TrainView,
    build_examples,
    fit,
    initial_params,
    positive_terms,
)
from mvpose_jax.skeleton import JOINT_NAMES, NUM_JOINTS, PARENTS, ROOT

CFG = PSConfig(num_types=2, num_candidates=8, max_people=3, num_roots=8)
HIPS = [JOINT_NAMES.index("left_hip"), JOINT_NAMES.index("right_hip")]


def one_person(rng, hide=()):
    cam = toy.toy_camera()
    person = toy.toy_person([0.0, -200.0, 3000.0])
    uv = toy.project_np(cam, person)[None]
    scores = toy.score_maps(uv, (30, 40), clutter=0, rng=rng)
    scores[list(hide)] = 0.0  # parts the detector does not see
    return cam, uv[0], scores, toy.scene_depth(cam, [person])


def test_virtual_candidates_follow_their_parent_candidates():
    rng = np.random.default_rng(0)
    cam, _, scores, depth = one_person(rng)
    cfg = dataclasses.replace(CFG, virtual_candidates=3, virtual_score=0.1)
    cand = jax.device_get(extract_candidates(jnp.asarray(scores), jnp.asarray(depth), cam, cfg))
    anchors = rng.normal(scale=10.0, size=(NUM_JOINTS, cfg.num_types, 2)).astype(np.float32)
    out = jax.device_get(with_virtual(cand, jnp.asarray(anchors), cfg))
    k = cfg.num_candidates
    assert out.score.shape == (NUM_JOINTS, k + 3)
    for name in ("uv", "score", "depth", "xyz", "valid", "depth_valid"):
        np.testing.assert_array_equal(getattr(out, name)[:, :k], getattr(cand, name))
    for c in range(NUM_JOINTS):
        p = int(PARENTS[c])
        if p < 0:
            assert not out.valid[c, k:].any()
            continue
        np.testing.assert_array_equal(out.valid[c, k:], cand.valid[p, :3])
        want = cand.uv[p, :3] + anchors[c].mean(0)
        ok = cand.valid[p, :3]
        np.testing.assert_allclose(out.uv[c, k:][ok], want[ok], atol=1e-4)
    np.testing.assert_allclose(out.score[:, k:], 0.1)
    assert not out.depth_valid[:, k:].any() and not out.xyz[:, k:].any()
    assert with_virtual(cand, jnp.asarray(anchors), CFG) is cand  # V = 0: unchanged


def test_bad_virtual_settings_raise():
    with pytest.raises(ValueError, match="virtual_candidates"):
        PSConfig(num_candidates=4, virtual_candidates=5)
    with pytest.raises(ValueError, match="virtual_candidates"):
        PSConfig(virtual_candidates=-1)
    with pytest.raises(ValueError, match="virtual_score"):
        PSConfig(virtual_score=0.0)
    assert PSConfig(num_candidates=4, virtual_candidates=2).num_states == 6 * 3


def test_unseen_hips_sit_at_their_virtual_candidates():
    """With the hips' maps empty the skeleton takes virtual hips: at the shoulder plus the
    hip's mean anchor, without depth; every other joint as without virtual candidates."""
    rng = np.random.default_rng(1)
    cam, uv, scores, depth = one_person(rng, hide=HIPS)
    base = dataclasses.replace(CFG, threshold=-50.0, max_people=1, num_roots=1)
    params = init_params(base, trained=True)
    cfg = dataclasses.replace(base, virtual_candidates=4)
    params_v = dataclasses.replace(params, config=cfg)
    sk = jax.device_get(detect(params_v, scores, depth, cam))
    plain = jax.device_get(detect(params, scores, depth, cam))
    assert sk.valid[0]
    anchors = np.asarray(params.anchors)
    for h in HIPS:
        want = sk.uv[0, PARENTS[h]] + anchors[h].mean(0)
        np.testing.assert_allclose(sk.uv[0, h], want, atol=1e-3)
        assert not sk.joint_valid[0, h]
        np.testing.assert_allclose(sk.part_scores[0, h], cfg.virtual_score)
    seen = [j for j in range(NUM_JOINTS) if j not in HIPS]
    np.testing.assert_allclose(sk.uv[0, seen], uv[seen], atol=4.0)
    assert sk.joint_valid[0, seen].all()
    assert sk.score[0] > plain.score[0]  # the virtual hips cost less than any seen one


def toy_views(seed, n=4):
    """Views of two close people each (so each is the other's neighbour)."""
    rng = np.random.default_rng(seed)
    cam = toy.toy_camera()
    views = []
    for _ in range(n):
        people = [
            toy.toy_person([rng.uniform(-500, -300), -150, 3000], rng, 30.0),
            toy.toy_person([rng.uniform(300, 500), -150, 3000], rng, 30.0),
        ]
        uv = np.stack([toy.project_np(cam, p) for p in people])
        scores = toy.score_maps(uv, (30, 40), clutter=1, rng=rng)
        kp = np.concatenate([uv, np.full(uv.shape[:2] + (1,), 2.0)], -1)
        kp[1, HIPS[0], 2] = 0  # an unannotated hip: free in the positive
        views.append(TrainView(scores, toy.scene_depth(cam, people), cam, kp))
    return views


def test_rooted_decode_adds_configurations_with_the_own_root():
    views = toy_views(2)
    init = initial_params(views, CFG)
    excl, _ = build_examples(views, init, CFG)
    rooted, _ = build_examples(views, init, CFG, neighbours="rooted")
    assert excl.rooted_mask is None and rooted.rooted_mask is not None
    for name in ("gt_mask", "aug_mask", "delta"):
        np.testing.assert_array_equal(getattr(excl, name), getattr(rooted, name))
    rm, am = np.asarray(rooted.rooted_mask), np.asarray(rooted.aug_mask)
    delta = np.asarray(rooted.delta)
    # the root only at zero-loss states, and other people's candidates open to the rest
    assert not (rm[:, ROOT] & (delta[:, ROOT] > 0)).any() and rm[:, ROOT].any(1).all()
    others = [j for j in range(NUM_JOINTS) if j != ROOT]
    assert (rm[:, others] & ~am[:, others]).any()
    one = lambda ex, i: jax.tree.map(lambda x: None if x is None else x[i], ex)
    for i in range(rooted.weight.shape[0]):
        s_gt, s_aug = positive_terms(init, one(rooted, i), CFG)
        s_gt0, s_aug0 = positive_terms(init, one(excl, i), CFG)
        assert float(s_gt) == float(s_gt0) and float(s_aug) >= float(s_aug0)
    with pytest.raises(ValueError, match="neighbours must be"):
        build_examples(views, init, CFG, neighbours="all")
    assert NEIGHBOURS == ("excluded", "rooted")


def test_fit_with_virtual_candidates_and_the_rooted_decode():
    views = toy_views(3)
    cfg = dataclasses.replace(CFG, virtual_candidates=4)
    init = initial_params(views, cfg)
    pos, neg = build_examples(views, init, cfg, neighbours="rooted")
    k = cfg.num_candidates + 4
    assert pos.cand.score.shape[-1] == k + 1  # detected, virtual, then the annotation
    gt = np.asarray(pos.gt_mask).reshape(pos.gt_mask.shape[0], NUM_JOINTS, k + 1, -1)
    # the unannotated hip of the second person may sit at a virtual candidate
    assert gt[1, HIPS[0], cfg.num_candidates : k].any()
    params, hist = fit(views, cfg, steps=5, batch_size=4, neighbours="rooted")
    assert params.trained and np.isfinite(hist["loss"]).all()
