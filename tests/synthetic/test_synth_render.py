"""Ray caster and shader against analytic and brute-force oracles."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mvpose_jax.data.synthetic import primitives as PR
from mvpose_jax.data.synthetic import render as R
from mvpose_jax.data.synthetic import shade as SH
from mvpose_jax.geometry import Camera, look_at, make_camera, make_rig

W, H = 64, 48


def _rig(rng, cam_from_world=None, views=1):
    cams = []
    for _ in range(views):
        f = rng.uniform(50, 80)
        pp = np.array([(W - 1) / 2, (H - 1) / 2]) + rng.uniform(-3, 3, 2)
        T = np.eye(4) if cam_from_world is None else cam_from_world
        cams.append(make_camera([f, f * rng.uniform(0.98, 1.02)], pp, T, width=W, height=H))
    return make_rig(cams)


def _rays(rig, v=0):
    cam = rig.camera(v)
    f = np.asarray(cam.focal, np.float64)
    c = np.asarray(cam.principal, np.float64)
    vv, uu = np.meshgrid(
        np.arange(H, dtype=np.float64), np.arange(W, dtype=np.float64), indexing="ij"
    )
    return np.stack([(uu - c[0]) / f[0], (vv - c[1]) / f[1], np.ones_like(uu)], -1)


def _inside(prims: PR.Primitives, k: int, p: np.ndarray) -> np.ndarray:
    """Brute-force membership of camera-frame (= room-frame here) points p (..., 3)."""
    q = (p - prims.center[k]) @ prims.rotation[k] / prims.scale[k]
    if prims.kind[k] == PR.BOX:
        return np.all(np.abs(q) <= 1.0, axis=-1)
    L = prims.half_length[k]
    qz = np.clip(q[..., 2], -L, L)
    return (q[..., 0] ** 2 + q[..., 1] ** 2 + (q[..., 2] - qz) ** 2) <= 1.0


def _march(prims: PR.Primitives, d: np.ndarray, t_max: float, steps: int = 1500):
    """First-hit depth and id by dense marching + bisection (the O(steps) oracle)."""
    shape = d.shape[:-1]
    best = np.full(shape, np.inf)
    ids = np.full(shape, -1)
    ts = np.linspace(1.0, t_max, steps)
    for k in range(len(prims)):
        inside = np.stack([_inside(prims, k, d * t) for t in ts], 0)  # (steps, ...)
        anyin = inside.any(0)
        first = np.argmax(inside, 0)
        lo = np.where(first > 0, ts[np.maximum(first - 1, 0)], 0.5)
        hi = ts[first]
        for _ in range(40):
            mid = (lo + hi) / 2
            m = _inside(prims, k, d * mid[..., None])
            hi = np.where(m, mid, hi)
            lo = np.where(m, lo, mid)
        t = np.where(anyin, hi, np.inf)
        closer = t < best
        best = np.where(closer, t, best)
        ids = np.where(closer, k, ids)
    return best, ids


@pytest.mark.parametrize("seed", range(4))
def test_sphere_depth_is_analytic(seed):
    rng = np.random.default_rng(seed)
    rig = _rig(rng)
    c = np.array([rng.uniform(-300, 300), rng.uniform(-200, 200), rng.uniform(1500, 3000)])
    r = rng.uniform(200, 600)
    prims = PR.stack_primitives([PR.ellipsoid(c, np.eye(3), [r, r, r])])
    g = R.cast(PR.Scene(prims), rig)
    d = _rays(rig)
    dc = d @ c
    dd = (d * d).sum(-1)
    disc = dc**2 - dd * (c @ c - r * r)
    z = (dc - np.sqrt(np.maximum(disc, 0))) / dd
    depth = np.asarray(g.depth)[0]
    sure = np.abs(disc) > 1e-3 * dd * r * r
    hit = disc >= 0
    assert np.array_equal((depth > 0)[sure], hit[sure])
    ok = hit & sure
    assert ok.sum() > 20
    np.testing.assert_allclose(depth[ok], z[ok], atol=0.1)
    assert np.all(np.asarray(g.prim)[0][ok] == 0)
    assert np.all(np.asarray(g.prim)[0][~hit & sure] == -1)


@pytest.mark.parametrize("seed", range(3))
def test_plane_and_tilted_plane(seed):
    rng = np.random.default_rng(seed)
    rig = _rig(rng)
    dist = rng.uniform(1000, 4000)
    # A huge box whose front face is the plane z = dist.
    prims = PR.stack_primitives([PR.box([0, 0, dist + 500], np.eye(3), [1e5, 1e5, 500])])
    depth = np.asarray(R.cast(PR.Scene(prims), rig).depth)[0]
    np.testing.assert_allclose(depth, dist, atol=0.07)
    # Tilted about the x axis: the plane n . p = n . p0 with n the box's local z axis.
    a = np.deg2rad(rng.uniform(-40, 40))
    rot = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    p0 = np.array([0, 0, dist])
    n = rot[:, 2]
    prims = PR.stack_primitives([PR.box(p0 + n * 500, rot, [1e5, 1e5, 500])])
    depth = np.asarray(R.cast(PR.Scene(prims), rig).depth)[0]
    d = _rays(rig)
    z = (n @ p0) / (d @ n)
    np.testing.assert_allclose(depth, z, rtol=2e-5, atol=0.1)


@pytest.mark.parametrize("seed", range(3))
def test_random_primitives_match_ray_marching(seed):
    rng = np.random.default_rng(100 + seed)
    rig = _rig(rng)
    items = []
    for k in range(5):
        c = np.array([rng.uniform(-500, 500), rng.uniform(-400, 400), rng.uniform(1500, 2500)])
        rot = PR.frame_from_axis(rng.normal(size=3))
        kind = k % 3
        if kind == 0:
            items.append(PR.capsule(c - rot[:, 2] * 200, c + rot[:, 2] * 200, rng.uniform(60, 150)))
        elif kind == 1:
            items.append(PR.ellipsoid(c, rot, rng.uniform(80, 250, 3)))
        else:
            items.append(PR.box(c, rot, rng.uniform(60, 250, 3)))
    prims = PR.stack_primitives(items)
    g = R.cast(PR.Scene(prims), rig)
    d = _rays(rig)[::3, ::3]
    t, ids = _march(prims, d, 4000.0)
    depth = np.asarray(g.depth)[0][::3, ::3]
    prim = np.asarray(g.prim)[0][::3, ::3]
    hit = np.isfinite(t)
    # Rays grazing a silhouette may differ between the oracle's step and the exact solver.
    agree = (depth > 0) == hit
    assert agree.mean() > 0.97
    both = hit & (depth > 0)
    close = np.abs(depth[both] - t[both]) < 0.5
    assert close.mean() > 0.97
    assert (prim[both] == ids[both])[close].mean() > 0.99


def test_occlusion_order_and_tile_independence():
    rng = np.random.default_rng(7)
    rig = _rig(rng)
    near = PR.ellipsoid([0, 0, 1500], np.eye(3), [300, 300, 300])
    far = PR.box([100, 0, 2500], np.eye(3), [800, 600, 200])
    a = R.cast(PR.Scene(PR.stack_primitives([near, far])), rig)
    b = R.cast(PR.Scene(PR.stack_primitives([far, near])), rig, tile=8)
    c = R.cast(PR.Scene(PR.stack_primitives([near, far])), rig, tile=4)
    pa, pb = np.asarray(a.prim)[0], np.asarray(b.prim)[0]
    centre = (
        int(round(float(rig.cameras.principal[0, 1]))),
        int(round(float(rig.cameras.principal[0, 0]))),
    )
    assert pa[centre] == 0 and pb[centre] == 1  # the sphere is in front at the centre
    assert np.array_equal(np.where(pa >= 0, 1 - pa, -1), pb)
    np.testing.assert_array_equal(np.asarray(a.depth), np.asarray(b.depth))
    np.testing.assert_array_equal(np.asarray(a.depth), np.asarray(c.depth))
    np.testing.assert_array_equal(np.asarray(a.prim), np.asarray(c.prim))
    assert abs(float(np.asarray(a.depth)[0][centre]) - 1200.0) < 0.1


def test_room_shell_depth_and_faces():
    rng = np.random.default_rng(3)
    eye = np.array([500.0, -800.0, 1500.0])
    rig = _rig(rng, look_at(eye, [0, 0, -1000.0]))
    lo, hi = np.array([-3000.0, -2500.0, -1000.0]), np.array([3500.0, 3000.0, 2000.0])
    room = PR.Room(lo, hi, np.full((6, 3), 0.5), np.zeros((6, 2)))
    g = R.cast(PR.Scene(PR.Primitives.empty(), room), rig)
    cam = rig.camera(0)
    rt = np.asarray(cam.cam_from_world, np.float64)[:3, :3].T
    dw = _rays(rig) @ rt.T
    t = np.full(dw.shape[:-1], np.inf)
    face = np.zeros(dw.shape[:-1], int)
    codes = {(2, True): 1, (2, False): 0, (0, True): 3, (0, False): 2, (1, True): 5, (1, False): 4}
    for ax in range(3):
        tk = np.where(
            dw[..., ax] > 0, (hi[ax] - eye[ax]) / dw[..., ax], (lo[ax] - eye[ax]) / dw[..., ax]
        )
        better = tk < t
        t = np.where(better, tk, t)
        for pos in (True, False):
            face = np.where(better & ((dw[..., ax] > 0) == pos), codes[(ax, pos)], face)
    np.testing.assert_allclose(np.asarray(g.depth)[0], t, rtol=1e-5, atol=0.1)
    assert (np.asarray(g.room_face)[0] == face).mean() > 0.99
    assert np.all(np.asarray(g.prim) == -1)
    assert (face == 0).mean() > 0.3  # looking down: mostly floor


def test_shade_sphere_normals_and_ids():
    rng = np.random.default_rng(11)
    rig = _rig(rng)
    c = np.array([50.0, -30.0, 2000.0])
    r = 400.0
    prims = PR.stack_primitives(
        [PR.ellipsoid(c, np.eye(3), [r, r, r])], instance=3, part=5, albedo=(0.2, 0.4, 0.6)
    )
    scene = PR.Scene(prims)
    g = R.cast(scene, rig)
    light = SH.Lighting(
        ambient=0.3, positions=np.array([[0.0, 0.0, 0.0]]), intensities=np.array([0.5])
    )
    s = SH.shade(g, scene, rig, light)
    depth = np.asarray(g.depth)[0]
    hit = depth > 0
    p = _rays(rig) * depth[..., None]
    n_ref = (p - c) / r
    n = np.asarray(s.normal)[0]
    np.testing.assert_allclose(n[hit], n_ref[hit], atol=2e-3)
    assert np.all(np.asarray(s.instance)[0][hit] == 3)
    assert np.all(np.asarray(s.instance)[0][~hit] == -1)
    assert np.all(np.asarray(s.part)[0][hit] == 5)
    cos_ref = -(n_ref * _rays(rig)).sum(-1) / np.linalg.norm(_rays(rig), axis=-1)
    np.testing.assert_allclose(np.asarray(s.cos_view)[0][hit], cos_ref[hit], atol=2e-3)
    col = np.asarray(s.color)[0]
    assert np.all(col[~hit] == 0)
    # Blue channel / red channel = albedo ratio (untextured, white light).
    np.testing.assert_allclose(col[hit][:, 2] / col[hit][:, 0], 3.0, rtol=1e-4)


def test_bad_input():
    rng = np.random.default_rng(0)
    rig = _rig(rng, look_at([0, 0, -1500.0], [0, 1000, -1500.0]))
    room = PR.Room(
        np.array([-3000.0, -3000.0, -1000.0]),
        np.array([3000.0, 3000.0, 2000.0]),
        np.full((6, 3), 0.5),
        np.zeros((6, 2)),
    )
    with pytest.raises(ValueError, match="below the floor"):
        R.cast(PR.Scene(PR.Primitives.empty(), room), rig)
    bad = make_rig([make_camera([60, 60], [31.5, 23.5], np.eye(4), width=W, height=H)])
    nan_t = bad.cameras.cam_from_world.at[0, 0, 3].set(np.nan)
    cam = dataclasses.replace(bad.cameras, cam_from_world=nan_t)
    with pytest.raises(ValueError, match="non-finite"):
        R.cast(PR.Scene(PR.Primitives.empty()), dataclasses.replace(bad, cameras=cam))
    prims = PR.stack_primitives([PR.ellipsoid([0, 0, np.nan], np.eye(3), [1, 1, 1])])
    with pytest.raises(ValueError, match="center: non-finite"):
        R.cast(PR.Scene(prims), bad)
    prims = PR.stack_primitives([PR.ellipsoid([0, 0, 1000], np.eye(3), [1, -1, 1])])
    with pytest.raises(ValueError, match="non-positive scale"):
        R.cast(PR.Scene(prims), bad)
    many = PR.stack_primitives([PR.ellipsoid([0, 0, 1000], np.eye(3), [1, 1, 1])] * 600)
    with pytest.raises(ValueError, match="at most"):
        R.cast(PR.Scene(many), bad)
    with pytest.raises(ValueError, match="tile"):
        R.cast(PR.Scene(PR.Primitives.empty()), bad, tile=0)
    assert isinstance(bad.cameras, Camera)


def test_depth_gradient_normals_match_analytic_inside_surfaces():
    import functools

    import jax

    rng = np.random.default_rng(12)
    rig = _rig(rng)
    c = np.array([0.0, 0.0, 2000.0])
    prims = PR.stack_primitives(
        [
            PR.ellipsoid(c, np.eye(3), [700, 700, 700]),
            PR.box([0, 0, 3500], np.eye(3), [5000, 5000, 100]),
        ]
    )
    scene = PR.Scene(prims)
    g = R.cast(scene, rig)
    light = SH.Lighting(
        ambient=0.3, positions=np.array([[0.0, 0.0, 0.0]]), intensities=np.array([0.5])
    )
    args = (g.depth, g.prim, g.room_face) + SH.shade_inputs(scene, rig, light)
    fast = jax.jit(functools.partial(SH._surface, exact_normals=False))(*args)
    exact = SH._surface(*args)
    depth = np.asarray(g.depth)[0]
    # Interior pixels: the 3x3 neighbourhood hits the same primitive.
    prim = np.asarray(g.prim)[0]
    same = np.ones_like(prim, bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            same &= np.roll(np.roll(prim, dy, 0), dx, 1) == prim
    same[[0, -1]] = False
    same[:, [0, -1]] = False
    inner = same & (depth > 0)
    assert inner.sum() > 500
    cos_fast = np.asarray(fast[2])[0]
    cos_exact = np.asarray(exact[2])[0]
    np.testing.assert_allclose(cos_fast[inner], cos_exact[inner], atol=0.05)
    assert np.median(np.abs(cos_fast[inner] - cos_exact[inner])) < 0.005
