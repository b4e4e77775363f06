"""The appearance pairwise term of 3DPS: limb-field line integrals, inference, learning."""

import dataclasses
import logging
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mvpose_jax.detector.targets import make_limb_targets
from mvpose_jax.pictorial import (
    PSConfig,
    detect,
    detect_views,
    extract_candidates,
    init_params,
    load_params,
    potentials,
    reference,
    save_params,
    toy,
)
from mvpose_jax.pictorial.learning import TrainView, fit
from mvpose_jax.pictorial.limbs import NUM_LIMBS, limb_scores
from mvpose_jax.skeleton import LELB, LWRI, NUM_JOINTS, PARENTS, TREE_EDGES

SMALL = PSConfig(num_types=2, num_candidates=6, threshold=-1e9, max_people=3, num_roots=8)
_limb_jit = jax.jit(limb_scores, static_argnames=("config",))


def _random_params(config, rng, limb_scale=1.0):
    m = config.num_types
    p = init_params(
        config,
        anchors=rng.normal(scale=15.0, size=(NUM_JOINTS, m, 2)),
        lengths=rng.uniform(0.1, 0.5, NUM_JOINTS),
        trained=True,
    )
    f = lambda x: jnp.asarray(x, jnp.float32)
    return dataclasses.replace(
        p,
        b_node=f(rng.normal(size=p.b_node.shape)),
        b_edge=f(rng.normal(size=p.b_edge.shape)),
        limb=f(limb_scale * rng.uniform(0.5, 2.0, NUM_JOINTS) * (PARENTS >= 0)),
    )


def _view(rng, cam, hw=(30, 40)):
    scores = (rng.uniform(size=(NUM_JOINTS,) + hw) ** 2).astype(np.float32)
    depth = rng.uniform(1500, 3500, size=(cam.height, cam.width))
    depth[rng.uniform(size=depth.shape) < 0.3] = 0
    fields = rng.normal(size=(NUM_LIMBS, 2) + hw).astype(np.float32)
    return scores, depth.astype(np.uint16), fields


@pytest.mark.parametrize("seed", range(3))
def test_line_integral_equals_a_numpy_loop(seed):
    rng = np.random.default_rng(seed)
    cam = toy.toy_camera()
    cfg = dataclasses.replace(SMALL, limb_samples=int(rng.integers(1, 12)), input_scale=1.0)
    scores, depth, fields = _view(rng, cam)
    cand = extract_candidates(jnp.asarray(scores), jnp.asarray(depth, jnp.float32), cam, cfg)
    got = np.asarray(_limb_jit(jnp.asarray(fields), cand, cfg))
    c = jax.device_get(cand)
    expected = reference.limb_scores(fields, {"uv": np.asarray(c.uv)}, cfg)
    assert got.shape == (NUM_JOINTS, cfg.num_candidates, cfg.num_candidates)
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-5)
    assert np.all(got[PARENTS < 0] == 0)


def test_line_integral_of_an_ideal_field_is_one_along_the_limb():
    cfg = PSConfig(num_candidates=2)
    hw = (30, 40)
    a, b = np.array([83.5, 91.5]), np.array([163.5, 131.5])
    kp = np.zeros((1, NUM_JOINTS, 3), np.float32)
    kp[0, LELB], kp[0, LWRI] = (*a, 2), (*b, 2)
    f = np.transpose(np.asarray(make_limb_targets(jnp.asarray(kp), hw, 8.0)[0]), (2, 3, 0, 1))
    uv = np.zeros((NUM_JOINTS, 2, 2), np.float32)
    uv[LELB] = [a, a]
    uv[LWRI] = [b, a + [0.0, 80.0]]  # along the limb; across it
    cand = extract_candidates(
        jnp.zeros((NUM_JOINTS,) + hw), jnp.zeros((240, 320)), toy.toy_camera(), cfg
    )
    cand = dataclasses.replace(cand, uv=jnp.asarray(uv))
    table = np.asarray(_limb_jit(jnp.asarray(f), cand, cfg))
    assert table[LWRI, 0, 0] == pytest.approx(1.0, abs=1e-5)
    assert abs(table[LWRI, 0, 1]) < 0.6
    # the reversed segment reads the field against its direction
    e = TREE_EDGES.index((LELB, LWRI))
    flipped = f.copy()
    flipped[e] *= -1
    assert np.asarray(_limb_jit(jnp.asarray(flipped), cand, cfg))[LWRI, 0, 0] == pytest.approx(-1)


@pytest.mark.parametrize("decoding", ["nms", "exclusive"])
def test_detect_with_the_limb_term_equals_the_numpy_reference(decoding):
    rng = np.random.default_rng(7)
    cam = toy.toy_camera()
    cfg = dataclasses.replace(SMALL, decoding=decoding)
    params = _random_params(cfg, rng, limb_scale=3.0)
    scores, depth, fields = _view(rng, cam)
    cand = extract_candidates(jnp.asarray(scores), jnp.asarray(depth, jnp.float32), cam, cfg)
    _, pw, _ = potentials(params, cand, cfg, _limb_jit(jnp.asarray(fields), cand, cfg))
    ref_cand = reference.candidates(scores, depth, cam.focal, cam.principal, cfg)
    _, rpw, _ = reference.potentials(params, ref_cand, cfg, fields)
    np.testing.assert_allclose(np.asarray(pw), rpw, rtol=1e-4, atol=1e-4)
    out = jax.device_get(detect(params, scores, depth, cam, config=cfg, limb_fields=fields))
    ref = reference.detect(params, scores, depth, cam.focal, cam.principal, cfg, fields)
    off = jax.device_get(detect(params, scores, depth, cam, config=cfg))
    np.testing.assert_array_equal(out.valid, ref["valid"])
    v = ref["valid"]
    assert v.sum() >= 2
    np.testing.assert_allclose(out.score[v], ref["score"][v], rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(out.uv[v], ref["uv"][v], atol=1e-3)
    np.testing.assert_array_equal(out.types[v], ref["types"][v])
    assert not np.allclose(out.score[v], off.score[v])
    views = jax.device_get(
        detect_views(
            params, scores[None], depth[None], toy_stack(cam), config=cfg, limb_fields=fields[None]
        )
    )
    np.testing.assert_allclose(views.score[0][v], out.score[v], rtol=1e-5, atol=1e-4)


def toy_stack(cam):
    return jax.tree.map(lambda x: jnp.asarray(x)[None], cam)


@pytest.mark.parametrize("decoding", ["nms", "exclusive"])
def test_weight_zero_and_old_parameter_files_give_todays_results(decoding, tmp_path, caplog):
    rng = np.random.default_rng(3)
    cam = toy.toy_camera()
    cfg = dataclasses.replace(SMALL, decoding=decoding)
    params = dataclasses.replace(_random_params(cfg, rng), limb=jnp.zeros(NUM_JOINTS))
    scores, depth, fields = _view(rng, cam)
    # a file written before the limb term: no "limb" array
    save_params(params, tmp_path)
    with np.load(tmp_path / "params.npz") as data:
        arrays = {k: data[k] for k in data.files if k != "limb"}
    os.remove(tmp_path / "params.npz")
    np.savez(tmp_path / "params.npz", **arrays)
    with caplog.at_level(logging.INFO):
        old, _ = load_params(tmp_path)
    assert "limb term is off" in caplog.text
    assert not old.limb_on and np.all(np.asarray(old.limb) == 0)
    today = jax.device_get(detect(params, scores, depth, cam, config=cfg))
    for p, f in ((old, None), (old, fields), (params, fields)):
        got = jax.device_get(detect(p, scores, depth, cam, config=cfg, limb_fields=f))
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(today)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def _neighbour_scene():
    """One person whose left wrist the geometry places at a neighbour's wrist.

    Returns (camera, scores, depth, fields, params, own wrist, neighbour's wrist): the
    wrist's anchor is the offset from the person's elbow to the neighbour's wrist, so the
    deformation term prefers it; the limb fields hold the person's limbs and the
    neighbour's forearm, which arrives from the side.
    """
    cam = toy.toy_camera()
    hw = (30, 40)
    uv_a = toy.project_np(cam, toy.toy_person([-150.0, -200.0, 3000.0]))
    own = uv_a[LWRI]
    other = own + np.array([40.0, -8.0])
    fake = np.repeat(other[None], NUM_JOINTS, 0)
    scores = toy.score_maps(uv_a[None], hw)
    scores[LWRI] = np.maximum(scores[LWRI], toy.score_maps(fake[None], hw)[LWRI])
    depth = toy.scene_depth(cam, [toy.toy_person([-150.0, -200.0, 3000.0])])
    kp = np.zeros((2, NUM_JOINTS, 3), np.float32)
    kp[0, :, :2], kp[0, :, 2] = uv_a, 2
    kp[1, LELB], kp[1, LWRI] = (*(other + [45.0, 0.0]), 2), (*other, 2)
    f = np.asarray(make_limb_targets(jnp.asarray(kp), hw, 8.0)[0])
    fields = np.transpose(f, (2, 3, 0, 1)).astype(np.float32)
    cfg = PSConfig(mode="2dps", num_types=1, num_candidates=6, max_people=1, threshold=-1e9)
    anchors = np.zeros((NUM_JOINTS, 1, 2), np.float32)
    for c in range(NUM_JOINTS):
        if PARENTS[c] >= 0:
            anchors[c, 0] = uv_a[c] - uv_a[PARENTS[c]]
    anchors[LWRI, 0] = other - uv_a[LELB]
    params = init_params(cfg, anchors=anchors, trained=True)
    return cam, scores, depth, fields, params, own, other


def test_the_field_picks_the_wrist_of_the_right_person():
    cam, scores, depth, fields, params, own, other = _neighbour_scene()
    geometry_only = jax.device_get(detect(params, scores, depth, cam, limb_fields=fields))
    np.testing.assert_allclose(geometry_only.uv[0, LWRI], other, atol=4.0)
    with_limbs = dataclasses.replace(params, limb=jnp.asarray(3.0 * (PARENTS >= 0), jnp.float32))
    for decoding in ("nms", "exclusive"):
        cfg = dataclasses.replace(params.config, decoding=decoding)
        out = jax.device_get(detect(with_limbs, scores, depth, cam, config=cfg, limb_fields=fields))
        np.testing.assert_allclose(out.uv[0, LWRI], own, atol=4.0)
    # without fields the weights have nothing to read: the geometry decides
    off = jax.device_get(detect(with_limbs, scores, depth, cam))
    np.testing.assert_allclose(off.uv[0, LWRI], other, atol=4.0)


def test_limb_fields_must_fit_the_score_maps():
    cam, scores, depth, fields, params, _, _ = _neighbour_scene()
    with pytest.raises(ValueError, match="limb_fields must be"):
        detect(params, scores, depth, cam, limb_fields=fields[:, :, :-1])
    bad = fields.copy()
    bad[0, 0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        detect(params, scores, depth, cam, limb_fields=bad)


def _learning_views(seed, n=6, with_fields=True):
    rng = np.random.default_rng(seed)
    cam = toy.toy_camera()
    views = []
    for i in range(n):
        people = [
            toy.toy_person([x + rng.uniform(-60, 60), rng.uniform(-300, 0), 3000.0], rng, 40.0)
            for x in (-260.0, 260.0)[: 1 + i % 2]
        ]
        uv = np.stack([toy.project_np(cam, p) for p in people])
        scores = toy.score_maps(uv, (30, 40), clutter=3, rng=rng)
        kp = np.concatenate([uv, np.full(uv.shape[:2] + (1,), 2.0)], -1)
        fields = toy.limb_fields(uv, (30, 40)) if with_fields else None
        views.append(TrainView(scores, toy.scene_depth(cam, people), cam, kp, fields))
    return views


def test_learning_moves_the_limb_weight_above_zero_only_with_fields():
    cfg = PSConfig(num_types=2, num_candidates=6, max_people=2, num_roots=8)
    kw = dict(steps=30, learning_rate=0.05, batch_size=8, seed=0, positives="annotated")
    learned, _ = fit(_learning_views(1), cfg, **kw)
    limb = np.asarray(learned.limb)[PARENTS >= 0]
    assert limb.mean() > 0.3 and np.sum(limb > 0.05) >= 7, limb
    plain, _ = fit(_learning_views(1, with_fields=False), cfg, **kw)
    assert np.all(np.asarray(plain.limb) == 0)
    mixed = _learning_views(1)
    mixed[0] = dataclasses.replace(mixed[0], limb_fields=None)
    with pytest.raises(ValueError, match="every view or on none"):
        fit(mixed, cfg, **kw)


def test_min_limb_bounds_the_learned_limb_weights():
    cfg = PSConfig(num_types=2, num_candidates=6, max_people=2, num_roots=8)
    views = _learning_views(2)
    # fields that point the wrong way: free weights learn to count against the limb
    flipped = [dataclasses.replace(v, limb_fields=-v.limb_fields) for v in views]
    kw = dict(steps=30, learning_rate=0.05, batch_size=8, seed=0, positives="annotated")
    free, _ = fit(flipped, cfg, **kw)
    assert np.min(np.asarray(free.limb)[PARENTS >= 0]) < -0.05
    bounded, _ = fit(flipped, cfg, min_limb=0.0, **kw)
    assert np.min(np.asarray(bounded.limb)) >= 0.0
