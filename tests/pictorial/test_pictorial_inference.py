"""Single-view pictorial structures: exactness, decoding, multi-person behaviour, bad input."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mvpose_jax.ops.tree import tree_backtrack, tree_max_product
from mvpose_jax.pictorial import (
    PSConfig,
    argmax_params,
    configuration_score,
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
from mvpose_jax.pictorial.candidates import depth_at
from mvpose_jax.skeleton import NUM_JOINTS, PARENTS, ROOT

PARENTS_T = tuple(int(p) for p in PARENTS)
TINY = PSConfig(
    num_types=2,
    num_candidates=2,
    min_keep=1,
    min_score=0.35,
    threshold=float("-inf"),
    median_size=3,
    search_size=5,
    search_step=2,
    max_people=4,
    num_roots=8,
)
SMALL = PSConfig(num_types=2, num_candidates=10, threshold=-15.0, max_people=4, num_roots=16)


def random_params(config, rng, trained=True):
    m = config.num_types
    p = init_params(
        config,
        anchors=rng.normal(scale=15.0, size=(NUM_JOINTS, m, 2)),
        lengths=rng.uniform(0.1, 0.5, NUM_JOINTS),
        trained=trained,
    )
    f = lambda x: jnp.asarray(x, jnp.float32)
    return dataclasses.replace(
        p,
        alpha=f(rng.uniform(0.5, 1.5, NUM_JOINTS)),
        w=f(
            np.asarray(p.w)
            + rng.normal(scale=0.5, size=p.w.shape) * (PARENTS >= 0)[:, None, None, None]
        ),
        b_node=f(rng.normal(size=p.b_node.shape)),
        b_edge=f(rng.normal(size=p.b_edge.shape)),
    )


def random_view(rng, cam, hw, hole_frac=0.3):
    scores = (rng.uniform(size=(NUM_JOINTS,) + hw) ** 2).astype(np.float32)
    depth = rng.uniform(1500, 3500, size=(cam.height, cam.width))
    depth[rng.uniform(size=depth.shape) < hole_frac] = 0
    return scores, depth.astype(np.uint16)


def brute_force_root_max(unaries, pairwise, mask):
    """Max over all S**J configurations, per root state, by explicit enumeration."""
    nj, s = unaries.shape
    u = np.where(mask, unaries, -np.inf)
    configs = np.indices((s,) * nj, dtype=np.int8).reshape(nj, -1)
    total = np.zeros(configs.shape[1])
    for j in range(nj):
        total += u[j, configs[j]]
        if PARENTS[j] >= 0:
            total += pairwise[j, configs[PARENTS[j]], configs[j]]
    best = np.full(s, -np.inf)
    np.maximum.at(best, configs[ROOT], total)
    return best


@pytest.mark.parametrize("mode", ["3dps", "2dps"])
@pytest.mark.parametrize("seed", range(4))
def test_max_marginals_equal_brute_force(seed, mode):
    rng = np.random.default_rng(seed)
    cfg = dataclasses.replace(TINY, mode=mode)
    cam = toy.toy_camera(40, 32, focal=50.0)
    scores, depth = random_view(rng, cam, (4, 5), hole_frac=0.6 if seed % 2 else 0.2)
    params = random_params(cfg, rng)
    cand = extract_candidates(jnp.asarray(scores), jnp.asarray(depth, jnp.float32), cam, cfg)
    un, pw, mask = potentials(params, cand, cfg)
    # the JAX potentials equal the NumPy reference's
    ref_cand = reference.candidates(scores, depth, cam.focal, cam.principal, cfg)
    run, rpw, rmask = reference.potentials(params, ref_cand, cfg)
    np.testing.assert_array_equal(np.asarray(mask), rmask)
    np.testing.assert_allclose(np.asarray(un), run, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(pw), rpw, rtol=1e-4, atol=1e-4)
    # exact max-marginals at the root
    result = tree_max_product(un, pw, PARENTS_T, state_mask=mask)
    brute = brute_force_root_max(run, rpw, rmask)
    got = np.asarray(result.root_scores)
    np.testing.assert_array_equal(np.isfinite(got), np.isfinite(brute))
    fin = np.isfinite(brute)
    np.testing.assert_allclose(got[fin], brute[fin], rtol=1e-4, atol=1e-3)
    # each decoded configuration scores its max-marginal, recomputed term by term
    m = cfg.num_types
    for r in np.flatnonzero(fin):
        states = np.asarray(tree_backtrack(result, jnp.int32(r)))
        total, _ = configuration_score(params, jax.device_get(cand), states // m, states % m, cfg)
        assert total == pytest.approx(brute[r], rel=1e-4, abs=1e-3)


@pytest.mark.parametrize("virtual", [0, 4])
@pytest.mark.parametrize("decoding", ["nms", "exclusive"])
@pytest.mark.parametrize("seed", range(3))
def test_detect_equals_numpy_reference(seed, decoding, virtual):
    rng = np.random.default_rng(10 + seed)
    cam = toy.toy_camera()
    cfg = dataclasses.replace(
        SMALL, threshold=-1e9, decoding=decoding, virtual_candidates=virtual, virtual_score=0.1
    )
    params = random_params(cfg, rng)
    scores, depth = random_view(rng, cam, (30, 40))
    out = jax.device_get(detect(params, scores, depth, cam, config=cfg))
    ref = reference.detect(params, scores, depth, cam.focal, cam.principal, cfg)
    np.testing.assert_array_equal(out.valid, ref["valid"])
    v = ref["valid"]
    assert v.sum() >= 2
    np.testing.assert_allclose(out.score[v], ref["score"][v], rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(out.uv[v], ref["uv"][v], atol=1e-3)
    np.testing.assert_allclose(out.xyz_cam[v], ref["xyz_cam"][v], rtol=1e-4, atol=1e-2)
    np.testing.assert_array_equal(out.types[v], ref["types"][v])
    np.testing.assert_array_equal(out.joint_valid[v], ref["joint_valid"][v])
    np.testing.assert_allclose(out.part_scores[v], ref["part_scores"][v], atol=1e-5)
    assert np.all(np.diff(out.score[v]) <= 1e-5)


def _shared_candidates(sk) -> int:
    """Pairs of valid skeletons that put some joint on the same candidate pixel."""
    uv = np.asarray(sk.uv)[np.asarray(sk.valid)]
    same = np.all(np.abs(uv[:, None] - uv[None, :]) < 1e-6, axis=-1).any(-1)
    return int(np.triu(same, 1).sum())


def test_exclusive_decoding_gives_every_candidate_to_one_skeleton():
    """With "nms" decoding random models reuse candidates across skeletons (a wrist shared
    by neighbours); with "exclusive" decoding no two skeletons share one, the first
    skeleton is the same (the model's best configuration) and scores do not increase."""
    shared_nms = 0
    for seed in range(4):
        rng = np.random.default_rng(40 + seed)
        cam = toy.toy_camera()
        cfg = dataclasses.replace(SMALL, threshold=-1e9, nms_overlap=1.0)
        params = random_params(cfg, rng)
        scores, depth = random_view(rng, cam, (30, 40))
        nms = jax.device_get(detect(params, scores, depth, cam, config=cfg))
        exc = jax.device_get(
            detect(
                params, scores, depth, cam, config=dataclasses.replace(cfg, decoding="exclusive")
            )
        )
        shared_nms += _shared_candidates(nms)
        assert exc.num_valid == cfg.max_people
        assert _shared_candidates(exc) == 0
        np.testing.assert_allclose(exc.uv[0], nms.uv[0], atol=1e-4)
        assert exc.score[0] == pytest.approx(float(nms.score[0]), rel=1e-5)
        assert np.all(np.diff(exc.score) <= 1e-5)
    assert shared_nms > 0


def test_bad_decoding_is_rejected():
    with pytest.raises(ValueError, match="decoding"):
        PSConfig(decoding="greedy")


def test_depth_at_is_masked_median_with_fallback():
    rng = np.random.default_rng(3)
    depth = rng.uniform(1000, 2000, size=(40, 50))
    depth[rng.uniform(size=depth.shape) < 0.5] = 0
    depth[5:25, 5:25] = 0  # a hole larger than the 7x7 window
    cfg = PSConfig(search_size=31, search_step=3)
    uv = np.array([[30.2, 30.7], [15.0, 15.0], [0.0, 0.0], [49.0, 39.0], [10.0, 12.0]])
    got = np.asarray(depth_at(jnp.asarray(depth, jnp.float32), jnp.asarray(uv, jnp.float32), cfg))
    for (u, v), g in zip(uv, got):
        pu, pv = int(round(u)), int(round(v))
        win = depth[max(pv - 3, 0) : pv + 4, max(pu - 3, 0) : pu + 4]
        if np.any(win > 0):
            assert g == pytest.approx(np.median(win[win > 0]), rel=1e-5)
        else:
            r = np.arange(-15, 16, 3)
            ys, xs = pv + r, pu + r
            sub = depth[np.ix_(ys[(ys >= 0) & (ys < 40)], xs[(xs >= 0) & (xs < 50)])]
            assert g == pytest.approx(np.median(sub[sub > 0]) if np.any(sub > 0) else 0.0, rel=1e-5)
    assert np.all(np.isclose(got, reference.depth_at(depth, uv, cfg), rtol=1e-5))
    empty = np.asarray(depth_at(jnp.zeros((40, 50)), jnp.asarray(uv, jnp.float32), cfg))
    np.testing.assert_array_equal(empty, 0.0)


def two_people_scene(rng, clutter=2):
    cam = toy.toy_camera()
    people = [toy.toy_person([-750, -250, 3000]), toy.toy_person([700, -150, 3300])]
    uv = np.stack([toy.project_np(cam, p) for p in people])
    scores = toy.score_maps(uv, (30, 40), clutter=clutter, rng=rng)
    depth = toy.scene_depth(cam, people)
    return cam, people, uv, scores, depth


@pytest.mark.parametrize("seed", range(2))
def test_two_separated_people_give_two_skeletons(seed):
    rng = np.random.default_rng(seed)
    cam, people, uv, scores, depth = two_people_scene(rng)
    params = init_params(SMALL, trained=True)
    out = jax.device_get(detect(params, scores, depth, cam))
    assert out.num_valid == 2
    found = out.uv[out.valid]
    for person_uv, person_xyz in zip(uv, people):
        err = np.linalg.norm(found - person_uv[None], axis=-1).mean(axis=1)
        i = int(np.argmin(err))
        assert err[i] < 3.0
        assert np.all(out.joint_valid[out.valid][i])
        err3 = np.linalg.norm(out.xyz_cam[out.valid][i] - person_xyz, axis=-1)
        assert np.median(err3) < 80.0  # mm; depth of the toy body discs


@pytest.mark.parametrize("seed", range(2))
def test_no_person_gives_no_skeleton(seed):
    rng = np.random.default_rng(seed)
    cam = toy.toy_camera()
    scores = toy.score_maps(np.zeros((0, NUM_JOINTS, 2)), (30, 40), clutter=2, rng=rng)
    depth = toy.scene_depth(cam, [])
    out = detect(init_params(SMALL, trained=True), scores, depth, cam)
    assert out.num_valid == 0
    zero = detect(
        init_params(SMALL, trained=True), np.zeros_like(scores), np.zeros_like(depth), cam
    )
    assert zero.num_valid == 0


def test_detect_views_matches_per_view_and_empty_frames():
    rng = np.random.default_rng(5)
    cam, _, _, scores, depth = two_people_scene(rng)
    empty_scores = np.zeros_like(scores)
    params = init_params(SMALL, trained=True)
    cams = jax.tree.map(lambda x: jnp.stack([x, x]), cam)
    out, vm = (
        jax.device_get(
            detect_views(
                params,
                np.stack([scores, empty_scores]),
                np.stack([depth, depth]),
                cams,
                batching=batching,
            )
        )
        for batching in ("map", "vmap")
    )
    one = jax.device_get(detect(params, scores, depth, cam))
    assert out.valid.shape == (2, SMALL.max_people)
    np.testing.assert_array_equal(out.valid[0], one.valid)
    np.testing.assert_allclose(out.uv[0], one.uv, atol=1e-4)
    assert not out.valid[1].any()
    for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(vm)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-4)
    none = detect_views(
        params,
        np.zeros((0,) + scores.shape, np.float32),
        np.zeros((0,) + depth.shape),
        jax.tree.map(lambda x: x[:0], cams),
    )
    assert none.uv.shape == (0, SMALL.max_people, NUM_JOINTS, 2) and none.valid.shape == (0, 4)


def test_argmax_baseline_is_per_part_maximum():
    rng = np.random.default_rng(7)
    cam = toy.toy_camera()
    scores, depth = random_view(rng, cam, (30, 40))
    params = argmax_params(PSConfig(num_candidates=8))
    out = jax.device_get(detect(params, scores, depth, cam))
    assert out.num_valid == 1
    flat = scores.reshape(NUM_JOINTS, -1)
    best = np.argmax(flat, axis=1)
    assert np.allclose(out.part_scores[0], flat[np.arange(NUM_JOINTS), best])


def test_bad_input_raises():
    rng = np.random.default_rng(0)
    cam = toy.toy_camera()
    scores, depth = random_view(rng, cam, (30, 40))
    params = init_params(SMALL, trained=True)
    with pytest.raises(ValueError, match="untrained"):
        detect(init_params(SMALL), scores, depth, cam)
    with pytest.raises(ValueError, match="do not fit"):
        detect(params, scores[:, :20], depth, cam)
    with pytest.raises(ValueError, match="camera"):
        detect(params, scores, depth[:200], cam)
    bad = scores.copy()
    bad[3, 2, 2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        detect(params, bad, depth, cam)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        detect(params, scores * 3, depth, cam)
    bad = scores.copy()
    bad[0, 0, 0] = np.inf
    with pytest.raises(ValueError, match="NaN/inf"):
        detect(params, bad, depth, cam)
    for value in (np.nan, np.inf, -1.0):
        bad_depth = depth.astype(np.float32)
        bad_depth[10, 10] = value
        with pytest.raises(ValueError, match="depth must be finite"):
            detect(params, scores, bad_depth, cam)
    with pytest.raises(ValueError, match="depth must be finite"):
        detect(params, scores, depth.astype(np.int32) - 1, cam)
    with pytest.raises(ValueError, match="scores must be"):
        detect(params, scores[:9], depth, cam)
    with pytest.raises(ValueError, match="structure"):
        detect(params, scores, depth, cam, config=dataclasses.replace(SMALL, num_types=3))
    with pytest.raises(ValueError, match="unknown keys"):
        detect(params, scores, depth, cam, config={"num_candidate": 3})
    with pytest.raises(ValueError, match="mode"):
        PSConfig(mode="4dps")


def test_device_array_inputs_are_checked_and_equal_host_inputs():
    """JAX arrays give the same skeletons as host arrays, and bad values in them the same
    errors."""
    rng = np.random.default_rng(3)
    cam = toy.toy_camera()
    scores, depth = random_view(rng, cam, (30, 40))
    params = init_params(SMALL, trained=True)
    host = jax.device_get(detect(params, scores, depth, cam))
    dev = jax.device_get(detect(params, jnp.asarray(scores), jnp.asarray(depth), cam))
    for a, b in zip(jax.tree.leaves(host), jax.tree.leaves(dev)):
        np.testing.assert_array_equal(a, b)
    cams = jax.tree.map(lambda x: np.stack([x] * 2), cam)
    views = detect_views(
        params, jnp.asarray(np.stack([scores] * 2)), jnp.asarray(np.stack([depth] * 2)), cams
    )
    np.testing.assert_array_equal(np.asarray(views.valid[1]), host.valid)
    bad = scores.copy()
    bad[1, 3, 4] = np.nan
    with pytest.raises(ValueError, match="1 NaN/inf"):
        detect(params, jnp.asarray(bad), jnp.asarray(depth), cam)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        detect_views(
            params,
            jnp.asarray(np.stack([scores * 3] * 2)),
            jnp.asarray(np.stack([depth] * 2)),
            cams,
        )
    bad_depth = depth.astype(np.float32)
    bad_depth[5, 5] = -2.0
    with pytest.raises(ValueError, match="depth must be finite"):
        detect(params, scores, jnp.asarray(bad_depth), cam)


def test_save_load_roundtrip(tmp_path):
    rng = np.random.default_rng(2)
    params = random_params(SMALL, rng)
    save_params(params, tmp_path / "ps", metadata={"trained_on": "test"})
    loaded, meta = load_params(tmp_path / "ps")
    assert meta == {"trained_on": "test"} and loaded.config == SMALL and loaded.trained
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(loaded)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="params.npz"):
        load_params(tmp_path / "nothing")


def test_repeated_calls_do_not_retrace():
    from mvpose_jax.ops._tracing import trace_counts

    rng = np.random.default_rng(4)
    cam = toy.toy_camera()
    params = init_params(SMALL, trained=True)
    scores, depth = random_view(rng, cam, (30, 40))
    detect(params, scores, depth, cam)
    before = trace_counts()["pictorial.detect"]
    for seed in range(3):
        scores, depth = random_view(np.random.default_rng(seed), cam, (30, 40))
        detect(params, scores, depth, cam)
    assert trace_counts()["pictorial.detect"] == before
    detect(params, scores[:, :29], depth, cam)  # a new shape traces once more
    assert trace_counts()["pictorial.detect"] == before + 1
