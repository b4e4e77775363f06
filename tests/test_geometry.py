"""Cameras, projection, frame transforms and distortion."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from mvpose_jax import geometry as geo

SETTINGS = settings(max_examples=25, deadline=None, derandomize=True)

#: MVOR's three calibrations' distortion coefficients (k1, k2, k3, p1, p2).
MVOR_DIST = (
    (0.2788, -1.2543, 6.459, -0.0, 0.0007),
    (0.0197, -0.0508, 0.3164, -0.0001, 0.0006),
    (0.0267, -1.6653, 13.3344, -0.0025, 0.0002),
)


def rotation(q) -> np.ndarray:
    q = np.asarray(q, np.float64)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rigid(q, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rotation(q)
    T[:3, 3] = t
    return T


quaternions = st.tuples(*[st.floats(-1, 1) for _ in range(4)]).filter(
    lambda q: np.linalg.norm(q) > 0.1
)
translations = st.tuples(*[st.floats(-5000, 5000) for _ in range(3)])
seeds = st.integers(0, 2**31 - 1)


def realistic_dist():
    return st.tuples(
        st.floats(-0.4, 0.4),
        st.floats(-0.3, 0.3),
        st.floats(-0.2, 0.2),
        st.floats(-2e-3, 2e-3),
        st.floats(-2e-3, 2e-3),
    )


def radially_invertible(dist, r2max: float) -> bool:
    """d(r * radial(r)) / dr stays clearly positive up to r2max: the model is invertible."""
    k1, k2, k3 = dist[:3]
    r2 = np.linspace(0, r2max, 200)
    return bool(np.all(1 + 3 * k1 * r2 + 5 * k2 * r2**2 + 7 * k3 * r2**3 > 0.3))


def camera(q, t, seed, dist=None, width=64, height=48) -> geo.Camera:
    rng = np.random.default_rng(seed)
    focal = rng.uniform(40, 80, 2)
    principal = [width / 2 + rng.uniform(-3, 3), height / 2 + rng.uniform(-3, 3)]
    return geo.make_camera(focal, principal, rigid(q, t), dist=dist, width=width, height=height)


# Jitted once here: every hypothesis example then reuses one compilation.
project_j = jax.jit(geo.project, static_argnames="distort")
backproject_j = jax.jit(geo.backproject, static_argnames="distort")
distort_j = jax.jit(geo.distort_normalized)
undistort_j = jax.jit(geo.undistort_normalized)
distort_pixels_j = jax.jit(geo.distort_pixels)
undistort_pixels_j = jax.jit(geo.undistort_pixels)
to_world_j = jax.jit(geo.camera_to_world)
to_camera_j = jax.jit(geo.world_to_camera)
ref_to_world_j = jax.jit(geo.ref_to_world)
world_to_ref_j = jax.jit(geo.world_to_ref)
invert_j = jax.jit(geo.invert_rigid)


@SETTINGS
@given(quaternions, translations, seeds)
def test_backproject_of_projection_is_identity(q, t, seed):
    cam = camera(q, t, seed)
    rng = np.random.default_rng(seed)
    X_cam = np.stack(
        [rng.uniform(-1500, 1500, 50), rng.uniform(-1500, 1500, 50), rng.uniform(500, 6000, 50)], -1
    )
    X_world = to_world_j(cam, jnp.asarray(X_cam, jnp.float32))
    uv, z = project_j(cam, X_world)
    back = backproject_j(cam, uv, z)
    np.testing.assert_allclose(np.asarray(back), X_cam, rtol=2e-4, atol=0.5)
    np.testing.assert_allclose(np.asarray(z), X_cam[:, 2], rtol=1e-4, atol=0.5)
    # Pinhole definition, u = fx X / Z + cx.
    f, c = np.asarray(cam.focal, np.float64), np.asarray(cam.principal, np.float64)
    np.testing.assert_allclose(np.asarray(uv), X_cam[:, :2] / X_cam[:, 2:] * f + c, atol=2e-2)


@SETTINGS
@given(quaternions, translations, seeds, realistic_dist())
def test_backproject_of_distorted_projection_is_identity(q, t, seed, dist):
    assume(radially_invertible(dist, 0.6))
    cam = camera(q, t, seed, dist=dist)
    rng = np.random.default_rng(seed)
    z = rng.uniform(500, 6000, 50)
    X_cam = np.stack([rng.uniform(-0.55, 0.55, 50) * z, rng.uniform(-0.4, 0.4, 50) * z, z], -1)
    X_world = to_world_j(cam, jnp.asarray(X_cam, jnp.float32))
    uv, zz = project_j(cam, X_world, distort=True)
    back = backproject_j(cam, uv, zz, distort=True)
    np.testing.assert_allclose(np.asarray(back), X_cam, rtol=5e-4, atol=1.0)
    # Distorted projection = distortion of the ideal projection.
    uv0, _ = project_j(cam, X_world)
    np.testing.assert_allclose(np.asarray(distort_pixels_j(cam, uv0)), np.asarray(uv), atol=1e-3)


@SETTINGS
@given(quaternions, translations, quaternions, translations, seeds)
def test_frame_transforms_round_trip(q, t, q2, t2, seed):
    cam = camera(q, t, seed)
    rng = np.random.default_rng(seed)
    X = jnp.asarray(rng.uniform(-4000, 4000, (20, 3)), jnp.float32)
    np.testing.assert_allclose(
        np.asarray(to_world_j(cam, to_camera_j(cam, X))), np.asarray(X), atol=0.05
    )
    T = rigid(q, t)
    np.testing.assert_allclose(
        np.asarray(invert_j(jnp.asarray(T, jnp.float32))), np.linalg.inv(T), rtol=1e-5, atol=1e-3
    )
    np.testing.assert_allclose(
        np.asarray(to_camera_j(cam, X)),
        np.asarray(X, np.float64) @ T[:3, :3].T + T[:3, 3],
        rtol=1e-5,
        atol=0.05,
    )
    rig = geo.make_rig([cam, camera(q2, t2, seed + 1)], world_from_ref=rigid(q2, t2))
    np.testing.assert_allclose(
        np.asarray(world_to_ref_j(rig, ref_to_world_j(rig, X))), np.asarray(X), atol=0.05
    )
    np.testing.assert_allclose(
        np.asarray(ref_to_world_j(rig, X)),
        np.asarray(X, np.float64) @ rotation(q2).T + np.asarray(t2),
        rtol=1e-5,
        atol=0.05,
    )
    np.testing.assert_allclose(np.asarray(cam.center), np.linalg.inv(T)[:3, 3], atol=0.05)


@SETTINGS
@given(realistic_dist(), seeds)
def test_undistortion_inverts_distortion(dist, seed):
    assume(radially_invertible(dist, 0.6))
    rng = np.random.default_rng(seed)
    xy = jnp.asarray(rng.uniform([-0.6, -0.45], [0.6, 0.45], (200, 2)), jnp.float32)
    d = jnp.asarray(dist, jnp.float32)
    back = undistort_j(d, distort_j(d, xy))
    np.testing.assert_allclose(np.asarray(back), np.asarray(xy), atol=2e-5)


@pytest.mark.parametrize("dist", MVOR_DIST)
def test_undistortion_with_mvor_coefficients(dist):
    """MVOR's sixth-order radial terms are strong; Newton's method still inverts them."""
    cam = geo.make_camera([538.6, 538.2], [315.8, 241.9], np.eye(4), dist=dist)
    vv, uu = np.mgrid[0:480:7, 0:640:7]
    uv = jnp.asarray(np.stack([uu, vv], -1).reshape(-1, 2), jnp.float32)
    back = distort_pixels_j(cam, undistort_pixels_j(cam, uv))
    np.testing.assert_allclose(np.asarray(back), np.asarray(uv), atol=2e-2)


def test_distortion_formula_against_definition():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.5, 0.5, (30, 2))
    k1, k2, k3, p1, p2 = dist = (0.1, -0.05, 0.02, 1e-3, -2e-3)
    x, y = xy.T
    r2 = x * x + y * y
    rad = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    ref = np.stack(
        [
            x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
            y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y,
        ],
        -1,
    )
    got = geo.distort_normalized(jnp.asarray(dist, jnp.float32), jnp.asarray(xy, jnp.float32))
    np.testing.assert_allclose(np.asarray(got), ref, atol=1e-6)


def test_depth_to_points_against_loop():
    rng = np.random.default_rng(1)
    cam = camera((1, 0.2, -0.1, 0.3), (10, 20, 30), 1, width=7, height=5)
    depth = rng.integers(0, 5000, (5, 7)).astype(np.uint16)
    depth[1, 2] = 0
    pts, valid = jax.jit(geo.depth_to_points)(cam, jnp.asarray(depth))
    (fx, fy), (cx, cy) = np.asarray(cam.focal), np.asarray(cam.principal)
    for v in range(5):
        for u in range(7):
            z = float(depth[v, u])
            np.testing.assert_allclose(
                np.asarray(pts[v, u]),
                [(u - cx) / fx * z, (v - cy) / fy * z, z],
                rtol=1e-5,
                atol=1e-3,
            )
            assert bool(valid[v, u]) == (z > 0)


def test_vmap_over_rig_cameras_matches_loop():
    cams = [camera((1, 0.1 * i, 0.2, -0.1), (100 * i, -50, 3000), i) for i in range(3)]
    rig = geo.make_rig(cams)
    X = jnp.asarray(np.random.default_rng(2).uniform(-500, 500, (11, 3)), jnp.float32)
    uv, z = jax.jit(jax.vmap(geo.project, in_axes=(0, None)))(rig.cameras, X)
    assert uv.shape == (3, 11, 2) and z.shape == (3, 11)
    for v in range(3):
        uv_v, z_v = geo.project(rig.camera(v), X)
        np.testing.assert_allclose(np.asarray(uv[v]), np.asarray(uv_v), rtol=1e-6, atol=1e-4)
        np.testing.assert_allclose(np.asarray(z[v]), np.asarray(z_v), rtol=1e-6)
    assert rig.num_views == 3 and rig.image_size == (48, 64)


def test_points_behind_camera_never_land_in_image():
    cam = camera((1, 0, 0, 0), (0, 0, 0), 0)
    uv, z = geo.project(cam, jnp.array([[0.0, 0.0, -100.0], [0.0, 0.0, 0.0]]))
    assert not np.any(np.asarray(geo.in_image(cam, uv)))
    assert np.all(np.asarray(z) <= 0)


def test_in_image_edges():
    cam = camera((1, 0, 0, 0), (0, 0, 0), 0, width=10, height=8)
    uv = jnp.array([[0.0, 0.0], [9.0, 7.0], [9.01, 3.0], [-0.01, 3.0], [4.0, 7.5], [1.0, 1.0]])
    assert np.asarray(geo.in_image(cam, uv)).tolist() == [True, True, False, False, False, True]
    assert np.asarray(geo.in_image(cam, uv, margin=1.0)).tolist() == [False] * 5 + [True]


def test_look_at():
    eye, target = np.array([1000.0, -2000.0, 2500.0]), np.array([100.0, 200.0, 0.0])
    T = geo.look_at(eye, target)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(T[:3, :3] @ eye + T[:3, 3], 0, atol=1e-9)
    tc = T[:3, :3] @ target + T[:3, 3]
    np.testing.assert_allclose(tc[:2], 0, atol=1e-9)
    assert tc[2] > 0
    above = T[:3, :3] @ (target + [0, 0, 100]) + T[:3, 3]
    assert above[1] < 0  # image y points down, away from "up"
    with pytest.raises(ValueError, match="coincide"):
        geo.look_at(eye, eye)


def test_undistort_image_resamples_to_pinhole():
    """A smooth pattern rendered through the distortion comes back as the ideal image."""
    cam = geo.make_camera(
        [60.0, 60.0], [31.5, 23.5], np.eye(4), dist=(-0.25, 0.08, 0, 1e-3, 0), width=64, height=48
    )
    pattern = lambda uv: 100 + 80 * np.sin(uv[..., 0] / 5.0) * np.cos(uv[..., 1] / 7.0)
    vv, uu = np.mgrid[0:48, 0:64].astype(np.float32)
    grid = jnp.asarray(np.stack([uu, vv], -1))
    distorted = pattern(np.asarray(undistort_pixels_j(cam, grid), np.float64))
    undistort_image_j = jax.jit(geo.undistort_image, static_argnames="order")
    out = undistort_image_j(cam, jnp.asarray(distorted, jnp.float32))
    src = np.asarray(distort_pixels_j(cam, grid))
    inside = (src[..., 0] > 1) & (src[..., 0] < 62) & (src[..., 1] > 1) & (src[..., 1] < 46)
    err = np.abs(np.asarray(out) - pattern(np.stack([uu, vv], -1)))[inside]
    assert inside.mean() > 0.8 and err.max() < 4.0 and err.mean() < 1.0
    # Nearest resampling of depth: only values of the input (or 0 outside) appear.
    depth = np.random.default_rng(0).integers(1, 60000, (48, 64)).astype(np.uint16)
    d_out = np.asarray(undistort_image_j(cam, jnp.asarray(depth), order=0))
    assert d_out.dtype == np.uint16
    assert set(np.unique(d_out)) <= set(np.unique(depth)) | {0}
    rgb = np.stack([depth % 256] * 3, -1).astype(np.uint8)
    assert undistort_image_j(cam, jnp.asarray(rgb)).shape == (48, 64, 3)
    # No distortion: the image comes back unchanged.
    plain = geo.make_camera([60.0, 60.0], [31.5, 23.5], np.eye(4), width=64, height=48)
    np.testing.assert_array_equal(np.asarray(undistort_image_j(plain, jnp.asarray(rgb))), rgb)


def test_bad_input():
    with pytest.raises(ValueError, match="focal lengths must be finite and > 0"):
        geo.make_camera([-1.0, 1.0], [0, 0], np.eye(4))
    with pytest.raises(ValueError, match="not invertible"):
        geo.make_camera([1.0, 1.0], [0, 0], np.diag([1.0, 1.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match="4x4"):
        geo.make_camera([1.0, 1.0], [0, 0], np.eye(3))
    with pytest.raises(ValueError, match="5 finite distortion"):
        geo.make_camera([1.0, 1.0], [0, 0], np.eye(4), dist=[0.1, 0.2])
    a = geo.make_camera([1.0, 1.0], [0, 0], np.eye(4), width=10, height=10)
    b = geo.make_camera([1.0, 1.0], [0, 0], np.eye(4), width=12, height=10)
    with pytest.raises(ValueError, match="different image sizes"):
        geo.make_rig([a, b])
    with pytest.raises(ValueError, match="no cameras"):
        geo.make_rig([])
    with pytest.raises(ValueError, match="points: expected a trailing axis of size 3"):
        jax.jit(geo.project)(a, jnp.zeros((4, 2)))
    with pytest.raises(ValueError, match="depth shape"):
        geo.backproject(a, jnp.zeros((4, 2)), jnp.zeros((5,)))
    with pytest.raises(ValueError, match=r"expected an \(H, W\) depth"):
        geo.depth_to_points(a, jnp.zeros((2, 10, 10)))
    with pytest.raises(ValueError, match=r"expected \(10, 10\)"):
        geo.undistort_image(a, jnp.zeros((9, 10)))
    with pytest.raises(ValueError, match=r"expected a \(4, 4\) transform"):
        geo.transform_points(jnp.eye(3), jnp.zeros((2, 3)))
