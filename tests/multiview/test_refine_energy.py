"""The energy's settings beyond the paper: the distance transform's reach in image pixels, the
visibility depth term (free space, occlusion, missing depth), against the NumPy reference."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from mvpose_jax import geometry as geo
from mvpose_jax.multiview import refine as R
from mvpose_jax.multiview import refine_reference as RR
from mvpose_jax.multiview import refine_toy as toy
from mvpose_jax.skeleton import HEAD, NECK, NUM_JOINTS

W, H, STRIDE = 320, 240, 8
VIS = R.EnergyConfig(depth_mode="visibility", tau_m=0.3, depth_missing_m=0.05, occlusion_m=0.3)
CONFIGS = [
    R.EnergyConfig(),
    VIS,
    R.EnergyConfig(depth_mode="visibility", free_cap_m=0.5),
    R.EnergyConfig(joint_depth_mm=50.0),
]


@pytest.fixture(scope="module")
def scene():
    sc = toy.make_toy_scene(2, seed=3, width=W, height=H, stride=STRIDE)
    maps = R.prepare_maps(sc.scores, sc.depth, R.EnergyConfig(dt_reach_px=40.0))
    return sc, maps, R.mean_part_lengths(sc.people)


@pytest.mark.parametrize("config", CONFIGS, ids=["symmetric", "visibility", "free-cap", "offset"])
def test_energy_matches_numpy(scene, config):
    sc, maps, mu = scene
    rng = np.random.default_rng(0)
    for _ in range(3):
        x = sc.people[0] + rng.normal(0, 200, (NUM_JOINTS, 3))
        x[0] = (1e5, 0.0, 100.0)  # outside every view
        for lam in (R.PAPER_LAMBDAS, (0.0, 1.0)):
            e = float(R.energy(x, maps, sc.rig, lam, mu, config))
            e_np = RR.energy_np(
                x, np.asarray(maps.conf), np.asarray(maps.depth), sc.rig, lam, mu, config
            )
            np.testing.assert_allclose(e, e_np, rtol=1e-5, atol=1e-5)


def test_full_schedule_matches_numpy_reference_visibility(scene):
    sc, maps, mu = scene
    rng = np.random.default_rng(1)
    x0 = sc.people[1] + rng.normal(0, 100, (NUM_JOINTS, 3))
    x0[[HEAD, NECK]] = sc.people[1][[HEAD, NECK]]
    sched = ((3, 150.0), (5, 40.0), (3, 10.0))
    out = R.refine_batch(
        x0[None],
        np.ones((1, NUM_JOINTS), bool),
        maps,
        sc.rig,
        R.PAPER_LAMBDAS,
        part_lengths=mu,
        schedule=sched,
        config=VIS,
    )
    Xn, es = RR.refine_np(
        x0,
        np.ones(NUM_JOINTS, bool),
        np.asarray(maps.conf),
        np.asarray(maps.depth),
        sc.rig,
        R.PAPER_LAMBDAS,
        mu,
        sched,
        VIS,
    )
    np.testing.assert_allclose(np.asarray(out.stage_energies[0]), es, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(out.joints[0]), Xn, atol=0.05)


def test_reach_is_in_image_pixels_whatever_the_stride():
    """A lone peak of 1 loses confidence (d / reach)**2 at d image pixels, for any stride."""
    for stride in (8.0, 16.0, 20.0):
        cfg = R.EnergyConfig(stride=stride, dt_reach_px=60.0)
        scores = np.zeros((1, NUM_JOINTS, 9, 9), np.float32)
        scores[0, :, 4, 4] = 1.0
        m = R.prepare_maps(scores, np.zeros((1, 20, 20), np.uint16), cfg)
        d = stride * np.hypot(*np.meshgrid(np.arange(9) - 4, np.arange(9) - 4))
        np.testing.assert_allclose(
            np.asarray(m.conf[0, 0]), np.clip(1 - (d / 60.0) ** 2, 0, 1), atol=1e-5
        )


def _one_view():
    cam = geo.make_camera([500.0, 500.0], [31.5, 23.5], np.eye(4), width=64, height=48)
    return geo.make_rig([cam])


def _terms(z_point_mm, depth_mm, conf=0.8, config=VIS):
    rig = _one_view()
    maps = R.PreparedMaps(
        jnp.full((1, NUM_JOINTS, 6, 8), conf, jnp.float32),
        jnp.full((1, 48, 64), depth_mm, jnp.float32),
    )
    x = np.tile([[0.0, 0.0, z_point_mm]], (NUM_JOINTS, 1))
    t = R.energy_terms(x, maps, rig, config=config)
    return float(t["conf"][0]), float(t["depth"][0])


def test_visibility_depth_term_semantics():
    # in front of the surface (free space): the residual, not truncated at tau
    assert _terms(2400.0, 3000.0)[1] == pytest.approx(0.6, abs=1e-4)
    assert _terms(2400.0, 3000.0, config=R.EnergyConfig())[1] == pytest.approx(0.3, abs=1e-4)
    assert _terms(1500.0, 3000.0, config=CONFIGS[2])[1] == pytest.approx(0.5, abs=1e-4)
    # behind it: truncated at tau (it may be occluded) ...
    assert _terms(3600.0, 3000.0)[1] == pytest.approx(0.3, abs=1e-4)
    assert _terms(3100.0, 3000.0)[1] == pytest.approx(0.1, abs=1e-4)
    # ... and once occluded, the view gives no confidence evidence
    assert _terms(3100.0, 3000.0)[0] == pytest.approx(1 - 0.8, abs=1e-5)
    assert _terms(3400.0, 3000.0)[0] == pytest.approx(1.0, abs=1e-5)
    # a joint expected 5 cm behind the surface: measured from there
    offset = R.EnergyConfig(depth_mode="visibility", joint_depth_mm=50.0)
    assert _terms(3050.0, 3000.0, config=offset)[1] == pytest.approx(0.0, abs=1e-4)
    assert _terms(3000.0, 3000.0, config=offset)[1] == pytest.approx(0.05, abs=1e-4)
    # missing depth costs depth_missing_m and keeps the confidence
    c, d = _terms(3000.0, 0.0)
    assert d == pytest.approx(0.05) and c == pytest.approx(0.2, abs=1e-5)


def test_bad_energy_config():
    with pytest.raises(ValueError, match="depth_mode"):
        R.EnergyConfig(depth_mode="huber")
    with pytest.raises(ValueError, match="dt_reach_px"):
        R.EnergyConfig(dt_reach_px=-1.0)
    with pytest.raises(ValueError, match="occlusion_m"):
        R.EnergyConfig(occlusion_m=-0.1)
