"""Tests of the refinement's re-association stage: hypotheses, exactness, the off switch."""

from __future__ import annotations

import itertools
import pathlib

import jax.numpy as jnp
import numpy as np
import pytest
from golden_inputs import golden_inputs

from mvpose_jax import geometry
from mvpose_jax.multiview import associate as A
from mvpose_jax.multiview import refine as R
from mvpose_jax.multiview import refine_reference as RR
from mvpose_jax.multiview import refine_toy as toy
from mvpose_jax.multiview import stages
from mvpose_jax.skeleton import HEAD, LWRI, NECK, NUM_JOINTS, RELB, RWRI

GOLDEN = pathlib.Path(__file__).parent / "data" / "refine_cube_golden.npz"
SMALL = ((3, 150.0), (3, 50.0))
ON = A.AssociationSettings(hypotheses=6, peaks=4, min_score=0.2)


# ------------------------------------------------------------------ the off switch


def test_association_off_is_bit_identical_to_the_cube_only_solver():
    gold = np.load(GOLDEN)
    grid = np.array([[0.5, 0.25], [2.0, 0.5]], np.float32)
    for name, (x, v, maps, rig, lam, mu, sched, cfg) in golden_inputs().items():
        s = R.RefineSettings(part_lengths=mu, schedule=sched, config=cfg, association=None)
        r = R.refine_batch(x, v, maps, rig, lam, s)
        np.testing.assert_array_equal(np.asarray(r.joints), gold[f"{name}_joints"])
        np.testing.assert_array_equal(np.asarray(r.energy), gold[f"{name}_energy"])
        np.testing.assert_array_equal(np.asarray(r.stage_energies), gold[f"{name}_stage_energies"])
        assert not np.asarray(r.associated).any()
        g = R.refine_grid(x, v, maps, rig, grid, s)
        np.testing.assert_array_equal(np.asarray(g.joints), gold[f"{name}_grid_joints"])


# ------------------------------------------------------------------ exactness


def test_dense_forest_min_sum_equals_bruteforce():
    rng = np.random.default_rng(0)
    parents = (-1, 0, 1, 0, -1, 4)
    n, L, B = len(parents), 4, 3
    U = rng.random((n, L, B)).astype(np.float32)
    U[2, 3] = np.inf  # a padded label
    pairs = [None if p < 0 else rng.random((L, L, B)).astype(np.float32) for p in parents]
    emin, lab = stages.dense_forest_min_sum(
        jnp.asarray(U), [None if t is None else jnp.asarray(t) for t in pairs], parents
    )
    for b in range(B):
        best, arg = np.inf, None
        for states in itertools.product(range(L), repeat=n):
            e = sum(U[i, s, b] for i, s in enumerate(states))
            e += sum(pairs[c][states[p], states[c], b] for c, p in enumerate(parents) if p >= 0)
            if e < best:
                best, arg = e, states
        assert float(emin[b]) == pytest.approx(best, rel=1e-5)
        assert tuple(np.asarray(lab[:, b]).tolist()) == arg


@pytest.fixture(scope="module")
def scene():
    sc = toy.make_toy_scene(3, seed=2, width=320, height=240, stride=8)
    maps = R.prepare_maps(sc.scores, sc.depth)
    return sc, maps, R.mean_part_lengths(sc.people)


def _displaced(people, seed, gross=True):
    rng = np.random.default_rng(seed)
    x = people + rng.normal(0, 90.0, people.shape)
    x[:, [HEAD, NECK]] = people[:, [HEAD, NECK]]
    if gross:
        x[0, LWRI] += (650.0, -200.0, 0.0)
        x[-1, RELB] += (0.0, 600.0, 150.0)
    return x.astype(np.float32)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_solver_equals_numpy_reference_on_union_labels(scene, seed):
    sc, maps, mu = scene
    x = _displaced(sc.people, seed)
    v = np.ones(x.shape[:2], bool)
    v[1, RWRI] = seed != 1  # a missing joint in one problem
    s = R.RefineSettings(part_lengths=mu, schedule=SMALL, association=ON)
    res = R.refine_batch(x, v, maps, sc.rig, (2.0, 0.5), s)
    hyp = np.asarray(R.association_labels(x, v, maps, sc.rig, s))
    assert hyp.shape == (len(x), NUM_JOINTS, ON.hypotheses, 3)
    assert np.isnan(hyp[:, [HEAD, NECK]]).all()
    conf, depth = np.asarray(maps.conf), np.asarray(maps.depth)
    for i in range(len(x)):
        Xn, en = RR.refine_np(
            x[i],
            v[i],
            conf,
            depth,
            sc.rig,
            (2.0, 0.5),
            mu,
            SMALL,
            R.EnergyConfig(),
            hypotheses=hyp[i],
        )
        np.testing.assert_allclose(np.asarray(res.joints[i]), Xn, atol=0.02)
        np.testing.assert_allclose(np.asarray(res.stage_energies[i]), en, rtol=2e-5)


def test_association_stage_energy_is_eq2_and_never_above_the_cube_stage(scene):
    sc, maps, mu = scene
    x = _displaced(sc.people, 4)
    v = np.ones(x.shape[:2], bool)
    one = R.RefineSettings(part_lengths=mu, schedule=SMALL[:1])
    cube = R.refine_batch(x, v, maps, sc.rig, (2.0, 0.5), one)
    union = R.refine_batch(x, v, maps, sc.rig, (2.0, 0.5), one.replace(association=ON))
    # The union holds the cube: its exact minimum is never higher.
    assert np.all(
        np.asarray(union.stage_energies[:, 0]) <= np.asarray(cube.stage_energies[:, 0]) + 1e-5
    )
    for i in range(len(x)):
        e = R.energy(union.joints[i], maps, sc.rig, (2.0, 0.5), mu)
        assert float(union.energy[i]) == pytest.approx(float(e), rel=1e-5)


def test_association_recovers_gross_joints_on_the_toy_scene(scene):
    sc, maps, mu = scene
    x = _displaced(sc.people, 5)
    v = np.ones(x.shape[:2], bool)
    s = R.RefineSettings(part_lengths=mu, schedule=SMALL)
    off = R.refine_batch(x, v, maps, sc.rig, (2.0, 0.5), s)
    on = R.refine_batch(x, v, maps, sc.rig, (2.0, 0.5), s.replace(association=ON))
    err = lambda J, p, j: float(np.linalg.norm(np.asarray(J)[p, j] - sc.people[p, j]))
    assert err(off.joints, 0, LWRI) > 300 and err(on.joints, 0, LWRI) < 100
    assert err(on.joints, 2, RELB) < 100
    assert bool(on.associated[0, LWRI])
    assert float(on.energy[0]) < float(off.energy[0])


def test_grid_and_vmap_with_association_equal_loops(scene):
    sc, maps, mu = scene
    x = _displaced(sc.people, 6)[:2]
    v = np.ones(x.shape[:2], bool)
    s = R.RefineSettings(part_lengths=mu, schedule=SMALL, association=ON)
    grid = np.array([[2.0, 0.5], [0.5, 0.25], [1.0, 0.0]], np.float32)
    g = R.refine_grid(x, v, maps, sc.rig, grid, s)
    for n, lam in enumerate(grid):
        r = R.refine_batch(x, v, maps, sc.rig, lam, s)
        np.testing.assert_allclose(np.asarray(g.joints[n]), np.asarray(r.joints), atol=1e-3)
        np.testing.assert_array_equal(np.asarray(g.associated[n]), np.asarray(r.associated))
    one = R.refine_prepared(x[1], v[1], maps, sc.rig, (2.0, 0.5), s)
    r = R.refine_batch(x, v, maps, sc.rig, (2.0, 0.5), s)
    np.testing.assert_allclose(np.asarray(one.joints), np.asarray(r.joints[1]), atol=1e-3)


# ------------------------------------------------------------------ hypotheses


def _two_view_rig(width=160, height=120):
    cams = []
    for eye in ((-1500.0, -2500.0, 2500.0), (1800.0, -2200.0, 2400.0), (0.0, 2500.0, 2600.0)):
        T = geometry.look_at(eye, (0.0, 0.0, 1000.0))
        cams.append(
            geometry.make_camera((150.0, 150.0), (80.0, 60.0), T, width=width, height=height)
        )
    return geometry.make_rig(cams)


def _peak_maps(rig, point, part, views, depth_views=()):
    """Stride-1 confidence maps with one peak of ``part`` at the point's pixel in ``views``;
    depth: the point's camera depth over the images of ``depth_views``, else none."""
    H, W = rig.image_size
    conf = np.zeros((rig.num_views, NUM_JOINTS, H, W), np.float32)
    depth = np.zeros((rig.num_views, H, W), np.float32)
    pix = []
    for v in range(rig.num_views):
        uv, z = geometry.project(rig.camera(v), jnp.asarray(point, jnp.float32))
        uv = np.round(np.asarray(uv)).astype(int)
        pix.append(uv)
        if v in views:
            conf[v, part, uv[1], uv[0]] = 0.9
        if v in depth_views:
            depth[v] = float(z)
    return R.PreparedMaps(jnp.asarray(conf), jnp.asarray(depth)), pix


CFG1 = R.EnergyConfig(stride=1.0, offset=0.0)


def test_two_view_candidates_triangulate_to_the_point():
    rig = _two_view_rig()
    P = np.array([120.0, -80.0, 1100.0])
    maps, _ = _peak_maps(rig, P, LWRI, views=(0, 1))
    pool = A.hypothesis_pool(maps, rig, (LWRI,), CFG1, A.AssociationSettings(peaks=2))
    pts, keep, kind = np.asarray(pool.points[0]), np.asarray(pool.keep[0]), np.asarray(pool.kind)
    assert keep.sum() == 1  # no depth: no lift; one pair of peaks
    assert kind[keep][0] == 1
    # Pixel rounding moves each ray by < 1 px (about 20 mm at 3.5 m, f = 150).
    assert np.linalg.norm(pts[keep][0] - P) < 30.0


def test_a_peak_with_depth_lifts_to_the_point():
    rig = _two_view_rig()
    P = np.array([-200.0, 150.0, 900.0])
    maps, pix = _peak_maps(rig, P, RELB, views=(2,), depth_views=(2,))
    pool = A.hypothesis_pool(
        maps, rig, (RELB,), CFG1, A.AssociationSettings(peaks=2, triangulate=False)
    )
    keep = np.asarray(pool.keep[0])
    assert keep.sum() == 1
    lifted = np.asarray(pool.points[0])[keep][0]
    cam = rig.camera(2)
    z = float(geometry.project(cam, jnp.asarray(P, jnp.float32))[1])
    want = geometry.camera_to_world(
        cam, geometry.backproject(cam, jnp.asarray(pix[2], jnp.float32), jnp.asarray(z))
    )
    np.testing.assert_allclose(lifted, np.asarray(want), atol=1.0)
    assert np.linalg.norm(lifted - P) < 30.0


def _pool(points, score):
    points = jnp.asarray(points, jnp.float32)[None]
    score = jnp.asarray(score, jnp.float32)[None]
    return A.HypothesisPool(
        points, score, jnp.isfinite(score), jnp.zeros(points.shape[1], jnp.int32)
    )


def test_selection_radius_ranking_and_padding():
    anchor = np.array([0.0, 0.0, 1000.0])
    pts = anchor + np.array([[100.0, 0, 0], [0, 400.0, 0], [900.0, 0, 0], [0, 0, -300.0]])
    pool = _pool(pts, [1.0, 2.5, 3.0, -np.inf])  # the last is not kept
    anchors = jnp.asarray(anchor, jnp.float32)[None, :, None]  # (Jf=1, 3, B=1)
    sel, ok = A.select_hypotheses(pool, anchors, jnp.asarray([500.0]), 4)
    sel, ok = np.asarray(sel[0, :, :, 0]), np.asarray(ok[0, :, 0])
    np.testing.assert_array_equal(ok, [True, True, False, False])  # radius and padding
    np.testing.assert_allclose(sel[0], pts[1])  # best score first
    np.testing.assert_allclose(sel[1], pts[0])
    np.testing.assert_allclose(sel[2:], np.repeat(anchor[None], 2, 0))  # padding at the anchor


def test_nms_keeps_the_better_of_two_close_points():
    pts = jnp.asarray([[[0.0, 0, 0], [30.0, 0, 0], [500.0, 0, 0]]])
    keep = A._nms(pts, jnp.asarray([[1.0, 2.0, 0.5]]), 80.0)
    np.testing.assert_array_equal(np.asarray(keep[0]), [False, True, True])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_nms_equals_the_point_by_point_greedy_loop(seed):
    """Crowded random points (long suppression chains), ties and invalid points: the
    vectorised fixed point keeps exactly what the sequential greedy loop keeps."""
    rng = np.random.default_rng(seed)
    pts = rng.uniform(0, 400, (3, 60, 3)).astype(np.float32)
    score = rng.integers(0, 20, (3, 60)).astype(np.float32)  # many ties
    score[rng.random((3, 60)) < 0.2] = -np.inf
    got = np.asarray(A._nms(jnp.asarray(pts), jnp.asarray(score), 80.0))
    for j in range(3):
        order = sorted(range(60), key=lambda i: (-score[j, i], i))
        kept = []
        for i in order:
            if np.isfinite(score[j, i]) and all(
                np.sum((pts[j, i] - pts[j, q]) ** 2) >= 80.0**2 for q in kept
            ):
                kept.append(i)
        np.testing.assert_array_equal(got[j], np.isin(np.arange(60), kept))


def test_anchor_structure_chains_to_the_neck():
    mu = np.arange(1.0, 10.0, dtype=np.float32) * 100
    anchors, lengths = A.anchor_structure(R.FIXED_JOINTS, (LWRI,), mu)
    # left wrist: neck-lsho (edge 1), lsho-lelb (5), lelb-lwri (7)
    assert anchors.tolist() == [NECK]
    assert float(lengths[0]) == pytest.approx(mu[1] + mu[5] + mu[7])


def test_settings_and_config_errors():
    assert A.from_config({}) is None
    assert A.from_config(dict(enabled=False, hypotheses=4)) is None
    assert A.from_config(dict(enabled=True, hypotheses=4.0)).hypotheses == 4
    with pytest.raises(ValueError, match="unknown settings"):
        A.from_config(dict(enabled=True, hypothesis=4))
    with pytest.raises(ValueError, match="hypotheses"):
        A.AssociationSettings(hypotheses=0)
    with pytest.raises(ValueError, match="min_score"):
        A.AssociationSettings(min_score=1.5)
    with pytest.raises(ValueError, match="radius_factor"):
        A.AssociationSettings(radius_factor=-1.0)
    sc = toy.make_toy_scene(1, seed=0, width=160, height=120)
    maps = R.prepare_maps(sc.scores, sc.depth)
    x = sc.people.astype(np.float32)
    with pytest.raises(ValueError, match="association must be None"):
        R.refine_batch(x, np.ones(x.shape[:2], bool), maps, sc.rig, association=dict(on=True))
    with pytest.raises(ValueError, match="settings.association is None"):
        R.association_labels(x, np.ones(x.shape[:2], bool), maps, sc.rig, R.DEFAULT_SETTINGS)
