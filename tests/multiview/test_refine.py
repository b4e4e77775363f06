"""Tests of the multi-view refinement: brute force, NumPy reference, recovery, vmap, bad input."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mvpose_jax.multiview import energy as RE
from mvpose_jax.multiview import refine as R
from mvpose_jax.multiview import refine_reference as RR
from mvpose_jax.multiview import refine_toy as toy
from mvpose_jax.multiview import stages
from mvpose_jax.skeleton import (
    HEAD,
    LELB,
    LHIP,
    LSHO,
    LWRI,
    NECK,
    NUM_JOINTS,
    RHIP,
    RSHO,
    TREE_EDGES,
)

W, H, STRIDE = 320, 240, 8
CFG = R.EnergyConfig()
#: a cheap two-stage schedule (one traced body) for properties that do not depend on it.
SMALL = ((3, 150.0), (3, 50.0))
N4 = 4  # one batch size for most tests, so that they share one compilation


def _batch(x, valid=None):
    """Pads (n, J, 3) skeletons to N4 with copies of the last one."""
    x = np.asarray(x, np.float32)
    valid = np.ones(x.shape[:2], bool) if valid is None else np.asarray(valid, bool)
    pad = N4 - len(x)
    return (
        np.concatenate([x, np.repeat(x[-1:], pad, 0)]),
        np.concatenate([valid, np.repeat(valid[-1:], pad, 0)]),
    )


def _dt_bruteforce(f, a):
    """O(n^2) definition of the quadratic distance transform of one (h, w) map."""
    h, w = f.shape
    r, c = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    r, c = r.ravel(), c.ravel()
    cost = a * ((r[:, None] - r[None]) ** 2 + (c[:, None] - c[None]) ** 2)
    return (f.ravel()[None] - cost).max(1).reshape(h, w)


@pytest.fixture(scope="module")
def scene():
    sc = toy.make_toy_scene(2, seed=3, width=W, height=H, stride=STRIDE)
    conf = np.stack(
        [
            [_dt_bruteforce(sc.scores[v, j], CFG.dt_a[0]) for j in range(NUM_JOINTS)]
            for v in range(sc.rig.num_views)
        ]
    )
    maps = R.PreparedMaps(
        jnp.asarray(np.clip(conf, 0, 1), jnp.float32), jnp.asarray(sc.depth, jnp.float32)
    )
    mu = R.mean_part_lengths(sc.people)
    return sc, maps, mu


def _random_maps(seed, rig, h=H // STRIDE, w=W // STRIDE):
    rng = np.random.default_rng(seed)
    V = rig.num_views
    conf = rng.random((V, NUM_JOINTS, h, w)).astype(np.float32)
    depth = rng.uniform(1500, 5000, (V, H, W)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.3] = 0.0
    return R.PreparedMaps(jnp.asarray(conf), jnp.asarray(depth))


def _perturbed(gt, seed, sigma=100.0):
    rng = np.random.default_rng(seed)
    x = gt + rng.normal(0, sigma, gt.shape)
    x[[HEAD, NECK]] = gt[[HEAD, NECK]]
    return x


# ------------------------------------------------------------------ exactness


@pytest.mark.parametrize(
    "free,k",
    [((LSHO, LELB, LWRI), 3), ((LSHO, RSHO, LHIP, RHIP), 2), ((LSHO, LELB, LWRI, LHIP), 2)],
)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_stage_matches_bruteforce(scene, free, k, seed):
    """One stage's minimum equals the minimum of Eq. (2) over every label combination."""
    sc, _, mu = scene
    maps = _random_maps(seed, sc.rig)
    fixed = tuple(j for j in range(NUM_JOINTS) if j not in free)
    x0 = _perturbed(sc.people[0], seed, 60.0)
    lam = np.array([2.0, 0.5]) * (1 + seed)
    step = 40.0
    out = R.refine_batch(
        x0[None],
        np.ones((1, NUM_JOINTS), bool),
        maps,
        sc.rig,
        lam,
        part_lengths=mu,
        schedule=((k, step),),
        fixed=fixed,
    )
    disp = R.label_offsets(k, step)
    combos = np.array(list(itertools.product(range(k**3), repeat=len(free))))
    X = np.repeat(x0[None], len(combos), 0).astype(np.float32)
    for n, j in enumerate(free):
        X[:, j] += disp[combos[:, n]]
    e_all = np.asarray(jax.jit(jax.vmap(lambda x: R.energy(x, maps, sc.rig, lam, mu)))(X))
    best = e_all.min()
    np.testing.assert_allclose(float(out.stage_energies[0, 0]), best, rtol=1e-5, atol=1e-5)
    e_sol = float(R.energy(out.joints[0], maps, sc.rig, lam, mu))
    np.testing.assert_allclose(e_sol, best, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(out.joints[0])[list(fixed)], x0[list(fixed)], atol=1e-3)


@pytest.mark.parametrize("seed", [0, 1])
def test_full_schedule_matches_numpy_reference(scene, seed):
    """All four stages, 8 free joints: same joints and stage energies as the NumPy reference."""
    sc, maps, mu = scene
    x0 = _perturbed(sc.people[seed % 2], seed)
    lam = R.PAPER_LAMBDAS
    xb, vb = _batch(x0[None])
    out = jax.tree.map(lambda a: a[0], R.refine_batch(xb, vb, maps, sc.rig, lam, part_lengths=mu))
    Xn, es = RR.refine_np(
        x0,
        np.ones(NUM_JOINTS, bool),
        np.asarray(maps.conf),
        np.asarray(maps.depth),
        sc.rig,
        lam,
        mu,
        R.PAPER_SCHEDULE,
        CFG,
    )
    np.testing.assert_allclose(np.asarray(out.stage_energies), es, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(out.joints), Xn, atol=0.05)
    # The reported energy is Eq. (2) at the returned joints, in both implementations.
    e = RR.energy_np(
        np.asarray(out.joints), np.asarray(maps.conf), np.asarray(maps.depth), sc.rig, lam, mu, CFG
    )
    np.testing.assert_allclose(float(out.energy), e, rtol=1e-4, atol=1e-4)
    e_jax = float(R.energy(out.joints, maps, sc.rig, lam, mu))
    np.testing.assert_allclose(float(out.energy), e_jax, rtol=1e-5, atol=1e-5)
    # Stages never increase the energy (every cube contains the zero displacement).
    es_all = np.concatenate([[float(out.initial_energy)], np.asarray(out.stage_energies)])
    assert np.all(np.diff(es_all) <= 1e-4)


def test_energy_matches_numpy(scene):
    sc, maps, mu = scene
    for seed in range(3):
        x = _perturbed(sc.people[0], seed, 200.0)
        x[LWRI] = (1e5, 0.0, 100.0)  # outside every view
        for lam in (R.PAPER_LAMBDAS, (0.0, 1.0), (3.0, 0.0)):
            e = float(R.energy(x, maps, sc.rig, lam, mu))
            e_np = RR.energy_np(
                x, np.asarray(maps.conf), np.asarray(maps.depth), sc.rig, lam, mu, CFG
            )
            np.testing.assert_allclose(e, e_np, rtol=1e-5, atol=1e-5)


def test_conf_sampling_matches_ops_bilinear(scene):
    """Inside the image the confidence equals ops.bilinear_sample of the score map."""
    from mvpose_jax.ops.sampling import bilinear_sample

    sc, maps, _ = scene
    rng = np.random.default_rng(0)
    pts = sc.people[0][None] + rng.normal(0, 150, (50, NUM_JOINTS, 3))
    pts = np.moveaxis(pts, 1, 0).astype(np.float32)  # (J, 50, 3)
    conf_cost, _ = RE._unary_costs(jnp.asarray(pts), range(NUM_JOINTS), maps, sc.rig, CFG)
    expect = np.zeros(conf_cost.shape)
    for v in range(sc.rig.num_views):
        cam = sc.rig.camera(v)
        from mvpose_jax import geometry

        uv, z = geometry.project(cam, jnp.asarray(pts))
        cells = (np.asarray(uv) - CFG.offset) / CFG.stride
        cells = np.clip(cells, 0, [maps.conf.shape[3] - 1, maps.conf.shape[2] - 1])
        inside = np.asarray(geometry.in_image(cam, uv)) & (np.asarray(z) > CFG.near_mm)
        # All parts as channels of one (h, w, J) image; part j is channel j at its own points.
        val, ok = bilinear_sample(jnp.moveaxis(maps.conf[v], 0, -1), jnp.asarray(cells))
        assert bool(np.all(np.asarray(ok)))
        val = np.asarray(val)[np.arange(NUM_JOINTS), :, np.arange(NUM_JOINTS)]  # (J, 50)
        expect += 1.0 - np.where(inside, val, 0.0)
    np.testing.assert_allclose(np.asarray(conf_cost), expect, atol=1e-5)


# ------------------------------------------------------------------ behaviour


def test_displaced_skeleton_moves_back(scene):
    sc, maps, mu = scene
    gts = np.stack([sc.people[p] for p in (0, 1, 0, 1)])
    x0 = np.stack([_perturbed(g, 10 + n, 100.0) for n, g in enumerate(gts)])
    out = R.refine_batch(x0, np.ones((N4, NUM_JOINTS), bool), maps, sc.rig, part_lengths=mu)
    e0 = np.linalg.norm(x0 - gts, axis=-1)[:, 2:].mean(-1)
    e1 = np.linalg.norm(np.asarray(out.joints) - gts, axis=-1)[:, 2:].mean(-1)
    assert np.all(e1 < 0.6 * e0), (e0, e1)
    assert np.all(np.asarray(out.energy) < np.asarray(out.initial_energy))


@pytest.mark.slow  # its own compilation (~20 s CPU); run with -m slow
def test_polish_never_raises_energy(scene):
    sc, maps, mu = scene
    x0 = np.stack([_perturbed(sc.people[0], s, 80.0) for s in range(N4)])
    valid = np.ones((N4, NUM_JOINTS), bool)
    base = R.refine_batch(x0, valid, maps, sc.rig, part_lengths=mu, schedule=SMALL)
    pol = R.refine_batch(x0, valid, maps, sc.rig, part_lengths=mu, schedule=SMALL, polish_steps=10)
    np.testing.assert_allclose(np.asarray(pol.discrete_energy), np.asarray(base.energy), rtol=1e-6)
    assert np.all(np.asarray(pol.energy) <= np.asarray(base.energy) + 1e-6)
    e_direct = jax.vmap(lambda x: R.energy(x, maps, sc.rig, R.PAPER_LAMBDAS, mu))(pol.joints)
    np.testing.assert_allclose(np.asarray(pol.energy), np.asarray(e_direct), rtol=1e-4, atol=1e-4)
    kept = np.asarray(pol.polished)
    np.testing.assert_array_equal(np.asarray(pol.energy) < np.asarray(base.energy) - 1e-6, kept)
    unmoved = ~kept
    np.testing.assert_allclose(np.asarray(pol.joints)[unmoved], np.asarray(base.joints)[unmoved])
    np.testing.assert_allclose(
        np.asarray(pol.joints)[:, [HEAD, NECK]], x0[:, [HEAD, NECK]], atol=1e-3
    )


def test_vmap_and_batch_equal_loop(scene):
    # Random maps: the toy scene's flat regions (zero confidence, saturated depth) give exact
    # ties between labels, which summation order in different batch layouts may break apart.
    sc, _, mu = scene
    maps = _random_maps(5, sc.rig)
    x0 = np.stack([_perturbed(sc.people[s % 2], s) for s in range(4)])
    valid = np.ones((4, NUM_JOINTS), bool)  # a missing joint starts on its parent: ties
    lams = np.array([[2.0, 0.5], [1.0, 0.0], [0.5, 2.0], [2.0, 0.5]], np.float32)
    kw = dict(part_lengths=mu, schedule=SMALL)
    loop = [R.refine_prepared(x0[i], valid[i], maps, sc.rig, lams[i], **kw) for i in range(4)]
    batch = R.refine_batch(x0, valid, maps, sc.rig, lams, **kw)
    vm = jax.vmap(lambda x, v, l: R.refine_prepared(x, v, maps, sc.rig, l, **kw))(
        jnp.asarray(x0), jnp.asarray(valid), jnp.asarray(lams)
    )

    def same_solution(a, b, lam):
        # Equal joints, or (flat energy regions of the toy maps give exact ties that float
        # summation order may break differently) two minimisers of equal energy.
        if np.allclose(np.asarray(a), np.asarray(b), atol=1e-3):
            return True
        ea = float(R.energy(a, maps, sc.rig, lam, mu))
        eb = float(R.energy(b, maps, sc.rig, lam, mu))
        return abs(ea - eb) <= 1e-5 * max(1.0, abs(eb))

    for i in range(4):
        assert not np.allclose(np.asarray(loop[i].joints), x0[i], atol=1.0)
        # The single-skeleton path against the NumPy reference (a batch of one once
        # backtracked wrongly on CPU).
        Xn, _ = RR.refine_np(
            x0[i],
            valid[i],
            np.asarray(maps.conf),
            np.asarray(maps.depth),
            sc.rig,
            lams[i],
            mu,
            SMALL,
            CFG,
        )
        np.testing.assert_allclose(np.asarray(loop[i].joints), Xn, atol=0.05)
        for got in (batch, vm):
            assert same_solution(got.joints[i], loop[i].joints, lams[i]), i
            np.testing.assert_allclose(float(got.energy[i]), float(loop[i].energy), rtol=1e-5)
    grid = np.array([[2.0, 0.5], [1.0, 0.0], [0.5, 2.0]], np.float32)
    g = R.refine_grid(x0, valid, maps, sc.rig, grid, **kw)
    assert g.joints.shape == (3, N4, NUM_JOINTS, 3)
    for a in range(3):
        b = R.refine_batch(x0, valid, maps, sc.rig, grid[a], **kw)
        for i in range(N4):
            assert same_solution(g.joints[a, i], b.joints[i], grid[a]), (a, i)
        np.testing.assert_allclose(np.asarray(g.energy[a]), np.asarray(b.energy), rtol=1e-5)
    # The folded grid equals jax.vmap over the grid.
    vg = jax.vmap(lambda lam: R.refine_batch(x0, valid, maps, sc.rig, lam, **kw))(jnp.asarray(grid))
    for a in range(3):
        for i in range(N4):
            assert same_solution(g.joints[a, i], vg.joints[a, i], grid[a]), (a, i)
    np.testing.assert_allclose(np.asarray(g.energy), np.asarray(vg.energy), rtol=1e-5)


def test_no_recompilation_between_frames(scene):
    sc, maps, mu = scene
    xb, vb = _batch(sc.people)
    R.refine_batch(xb, vb, maps, sc.rig, part_lengths=mu, schedule=SMALL)
    size = R._refine_jit._cache_size()
    for seed in range(3):
        other = toy.make_toy_scene(2, seed=20 + seed, width=W, height=H, stride=STRIDE)
        m = R.PreparedMaps(jnp.asarray(other.scores), jnp.asarray(other.depth, jnp.float32))
        lam = (1.0 + seed, 0.5 * seed)
        xo, vo = _batch(other.people + 30.0)
        R.refine_batch(xo, vo, m, other.rig, lam, part_lengths=mu + seed, schedule=SMALL)
    assert R._refine_jit._cache_size() == size


def test_settings_travel_as_one_value(scene):
    # RefineSettings passed whole gives the keywords' result from the same compiled
    # program; changes on top replace its fields; new part lengths (data) do not recompile.
    sc, maps, mu = scene
    xb, vb = _batch(sc.people)
    a = R.refine_batch(xb, vb, maps, sc.rig, part_lengths=mu, schedule=SMALL)
    size = R._refine_jit._cache_size()
    settings = R.RefineSettings(part_lengths=mu, schedule=SMALL)
    b = R.refine_batch(xb, vb, maps, sc.rig, R.PAPER_LAMBDAS, settings)
    c = R.refine_batch(xb, vb, maps, sc.rig, R.PAPER_LAMBDAS, R.DEFAULT_SETTINGS, **vars(settings))
    d = R.refine_batch(xb, vb, maps, sc.rig, R.PAPER_LAMBDAS, settings.replace(part_lengths=mu + 1))
    assert R._refine_jit._cache_size() == size
    for other in (b, c):
        np.testing.assert_array_equal(np.asarray(a.joints), np.asarray(other.joints))
    assert np.asarray(d.energy).shape == np.asarray(a.energy).shape
    assert settings.replace() is settings and R.DEFAULT_SETTINGS.schedule == R.PAPER_SCHEDULE
    with pytest.raises(TypeError):
        R.refine_batch(xb, vb, maps, sc.rig, part_length=mu)


# ------------------------------------------------------------------ missing data, bad input


def test_missing_joints_initialised_from_parents(scene):
    sc, maps, mu = scene
    x0 = sc.people[0].copy()
    valid = np.ones(NUM_JOINTS, bool)
    valid[[LELB, LWRI, RHIP]] = False
    x0[LWRI] = np.nan
    X, init, _ = stages.initialise(jnp.asarray(x0[None]), jnp.asarray(valid[None]))
    X = np.asarray(X[0])
    np.testing.assert_allclose(X[LELB], x0[LSHO], atol=1e-3)
    np.testing.assert_allclose(X[LWRI], x0[LSHO], atol=1e-3)
    np.testing.assert_allclose(X[RHIP], x0[RSHO], atol=1e-3)
    np.testing.assert_array_equal(np.asarray(init[0]), ~valid)
    Xn, init_np = RR.initialise_np(x0, valid)
    np.testing.assert_allclose(X, Xn, atol=1e-3)
    xb, vb = _batch(x0[None], valid[None])
    out = jax.tree.map(
        lambda a: a[0], R.refine_batch(xb, vb, maps, sc.rig, part_lengths=mu, schedule=SMALL)
    )
    assert np.all(np.isfinite(np.asarray(out.joints)))
    np.testing.assert_array_equal(np.asarray(out.initialized), ~valid)
    # The missing elbow moves from its initialisation (the shoulder) towards the truth.
    gt = sc.people[0]
    assert np.linalg.norm(np.asarray(out.joints)[LELB] - gt[LELB]) < 0.7 * np.linalg.norm(
        gt[LSHO] - gt[LELB]
    )
    # Neck missing: mean of the shoulders; no shoulder: the head.
    v2 = np.ones(NUM_JOINTS, bool)
    v2[NECK] = False
    X2, _, _ = stages.initialise(jnp.asarray(x0[None]), jnp.asarray(v2[None]))
    np.testing.assert_allclose(np.asarray(X2[0, NECK]), x0[[LSHO, RSHO]].mean(0), atol=1e-3)
    v2[[LSHO, RSHO]] = False
    X3, _, _ = stages.initialise(jnp.asarray(x0[None]), jnp.asarray(v2[None]))
    np.testing.assert_allclose(np.asarray(X3[0, NECK]), x0[HEAD], atol=1e-3)


def test_skeleton_outside_every_view_unchanged(scene):
    sc, maps, mu = scene
    from mvpose_jax import geometry

    above = sc.people[0] + np.array([0.0, 0.0, 1e5])  # above the ceiling: behind every camera
    aside = sc.people[0] + np.array([0.0, -2e4, 0.0])
    x0 = np.stack([above, aside, sc.people[0], sc.people[0]])
    valid = np.ones((N4, NUM_JOINTS), bool)
    valid[3] = False  # no valid joint at all
    seen = np.zeros(N4, bool)
    for v in range(sc.rig.num_views):
        cam = sc.rig.camera(v)
        uv, z = geometry.project(cam, jnp.asarray(x0, jnp.float32))
        seen |= np.any(
            np.asarray(geometry.in_image(cam, uv)) & (np.asarray(z) > CFG.near_mm) & valid, axis=-1
        )
    assert not seen[0] and seen[2] and not seen[3]
    out = R.refine_batch(x0, valid, maps, sc.rig, part_lengths=mu, schedule=SMALL)
    np.testing.assert_array_equal(np.asarray(out.in_view), seen)
    keep = ~seen[:, None] & valid  # valid joints of unseen skeletons come back unchanged
    np.testing.assert_allclose(np.asarray(out.joints)[keep], x0[keep], rtol=1e-6)
    assert np.all(np.isfinite(np.asarray(out.energy)))
    assert np.all(np.isfinite(np.asarray(out.joints)))


def test_all_depth_missing_is_constant_term(scene):
    sc, maps, mu = scene
    empty = R.PreparedMaps(maps.conf, jnp.zeros_like(maps.depth))
    x0 = np.stack([_perturbed(sc.people[0], s) for s in range(N4)])
    valid = np.ones((N4, NUM_JOINTS), bool)
    a = R.refine_batch(x0, valid, empty, sc.rig, R.PAPER_LAMBDAS, part_lengths=mu, schedule=SMALL)
    b = R.refine_batch(x0, valid, maps, sc.rig, (2.0, 0.0), part_lengths=mu, schedule=SMALL)
    assert np.all(np.isfinite(np.asarray(a.energy)))
    np.testing.assert_allclose(np.asarray(a.joints), np.asarray(b.joints), atol=1e-3)
    # Every view of every joint costs tau.
    np.testing.assert_allclose(
        np.asarray(a.energy) - np.asarray(b.energy),
        0.5 * CFG.tau_m * sc.rig.num_views * NUM_JOINTS,
        rtol=1e-4,
    )


def test_bad_input_raises(scene):
    sc, maps, mu = scene
    x0 = sc.people[:1]
    valid = np.ones((1, NUM_JOINTS), bool)
    with pytest.raises(ValueError, match="lambdas must be finite and >= 0"):
        R.refine_batch(x0, valid, maps, sc.rig, (-1.0, 0.5), part_lengths=mu)
    with pytest.raises(ValueError, match="lambdas must be finite"):
        R.refine_batch(x0, valid, maps, sc.rig, (np.nan, 0.5), part_lengths=mu)
    with pytest.raises(ValueError, match="trailing axis of 2"):
        R.refine_batch(x0, valid, maps, sc.rig, (1.0, 0.5, 3.0), part_lengths=mu)
    bad = R.PreparedMaps(maps.conf[:, :9], maps.depth)
    with pytest.raises(ValueError, match="score maps must have shape"):
        R.refine_batch(x0, valid, bad, sc.rig, part_lengths=mu)
    with pytest.raises(ValueError, match="depth must have shape"):
        R.refine_batch(
            x0, valid, R.PreparedMaps(maps.conf, maps.depth[:, :10]), sc.rig, part_lengths=mu
        )
    with pytest.raises(ValueError, match="joints must be"):
        R.refine_batch(x0[:, :9], valid, maps, sc.rig, part_lengths=mu)
    with pytest.raises(ValueError, match="valid shape"):
        R.refine_batch(x0, valid[:, :9], maps, sc.rig, part_lengths=mu)
    with pytest.raises(ValueError, match="part_lengths must have shape"):
        R.refine_batch(x0, valid, maps, sc.rig, part_lengths=mu[:8])
    with pytest.raises(ValueError, match="schedule"):
        R.refine_batch(x0, valid, maps, sc.rig, part_lengths=mu, schedule=((0, 10.0),))
    with pytest.raises(ValueError, match="score maps must be"):
        R.prepare_maps(np.zeros((3, 9, 4, 4)), np.zeros((3, 32, 32)))
    with pytest.raises(ValueError, match="N = 0"):
        R.refine_batch(
            np.zeros((0, NUM_JOINTS, 3)),
            np.zeros((0, NUM_JOINTS), bool),
            maps,
            sc.rig,
            part_lengths=mu,
        )


def test_mean_part_lengths_oracle():
    from mvpose_jax.data.types import Person3D

    rng = np.random.default_rng(0)
    joints = rng.normal(0, 300, (6, NUM_JOINTS, 3))
    valid = rng.random((6, NUM_JOINTS)) > 0.2
    valid[0] = True
    got = R.mean_part_lengths(joints, valid)
    for e, (i, j) in enumerate(TREE_EDGES):
        ls = [
            np.linalg.norm(joints[n, i] - joints[n, j])
            for n in range(6)
            if valid[n, i] and valid[n, j]
        ]
        np.testing.assert_allclose(got[e], np.mean(ls), rtol=1e-5)
    people = [Person3D("f", n, joints[n], np.where(valid[n], 2, 0)) for n in range(6)]
    np.testing.assert_allclose(R.mean_part_lengths(people), got, rtol=1e-5)
    with pytest.raises(ValueError, match="never has both joints valid"):
        R.mean_part_lengths(joints, np.zeros((6, NUM_JOINTS), bool))
    with pytest.raises(ValueError, match="expected"):
        R.mean_part_lengths(joints[:, :5])


def test_prepare_maps_uses_distance_transform_and_median():
    rng = np.random.default_rng(0)
    scores = rng.random((2, NUM_JOINTS, 6, 7)).astype(np.float32) ** 4
    depth = rng.integers(0, 3000, (2, 20, 24)).astype(np.uint16)
    depth[rng.random(depth.shape) < 0.3] = 0
    cfg = R.EnergyConfig(dt_a=(0.3, 0.3))
    m = R.prepare_maps(scores, depth, cfg)
    for v in range(2):
        for j in range(NUM_JOINTS):
            np.testing.assert_allclose(
                np.asarray(m.conf[v, j]), _dt_bruteforce(scores[v, j], 0.3), atol=1e-5
            )
    d = depth.astype(np.float64)
    r = 3
    for v, y, x in [(0, 0, 0), (1, 10, 12), (0, 19, 23), (1, 5, 3)]:
        win = d[v, max(y - r, 0) : y + r + 1, max(x - r, 0) : x + r + 1]
        win = np.sort(win[win > 0])
        expect = win[(win.size - 1) // 2] if win.size else 0.0  # the lower median
        assert float(m.depth[v, y, x]) == pytest.approx(expect)


def test_prepare_maps_integer_and_float_depth_agree():
    """uint16 / int32 depth is median-filtered as integers; the maps equal the float path."""
    rng = np.random.default_rng(0)
    d = rng.integers(0, 5000, (3, 24, 32)).astype(np.uint16)
    d[rng.random(d.shape) < 0.4] = 0
    s = rng.random((3, NUM_JOINTS, 6, 8)).astype(np.float32)
    ref = R.prepare_maps(s, d.astype(np.float32))
    for depth in (d, d.astype(np.int32)):
        got = R.prepare_maps(s, depth)
        assert got.depth.dtype == jnp.float32
        np.testing.assert_array_equal(np.asarray(got.depth), np.asarray(ref.depth))
        np.testing.assert_array_equal(np.asarray(got.conf), np.asarray(ref.conf))
    neg = d.astype(np.int32)
    neg[0, 0, :5] = -7  # negative readings count as missing, as in the float path
    np.testing.assert_array_equal(
        np.asarray(R.prepare_maps(s, neg).depth),
        np.asarray(R.prepare_maps(s, neg.astype(np.float32)).depth),
    )
