"""Tests of the surface re-annotation of 3D joints (mvpose_jax/data/surface.py)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from mvpose_jax import geometry
from mvpose_jax.data.surface import surface_annotations, surface_joints
from mvpose_jax.skeleton import NUM_JOINTS


def _rig(num_views=1, width=64, height=48):
    cams = []
    for v in range(num_views):
        eye = np.array([400.0 * v, 0.0, 0.0])
        T = geometry.look_at(eye, eye + [0.0, 3000.0, 0.0])
        cams.append(
            geometry.make_camera(
                focal=(60.0, 60.0),
                principal=(width / 2, height / 2),
                cam_from_world=T,
                width=width,
                height=height,
            )
        )
    return geometry.make_rig(cams)


def test_joint_moves_onto_the_wall_it_lies_behind():
    rig = _rig()
    cam = rig.camera(0)
    p = np.array([[[100.0, 2050.0, 50.0]]])  # 2050 mm in front of the camera
    _, z = geometry.project(cam, jnp.asarray(p[0], jnp.float32))
    zc = float(z[0])
    depth = np.full((1, 48, 64), int(round(zc - 60)), np.uint16)  # the surface 6 cm nearer
    moved, count = surface_joints(p, np.ones((1, 1), bool), depth, rig)
    assert count[0, 0] == 1
    uv0, _ = geometry.project(cam, jnp.asarray(p[0], jnp.float32))
    uv1, z1 = geometry.project(cam, jnp.asarray(moved[0], jnp.float32))
    # On the joint's own ray (same sub-pixel position), at the surface's depth.
    np.testing.assert_allclose(np.asarray(uv1), np.asarray(uv0), atol=1e-2)
    np.testing.assert_allclose(float(z1[0]), round(zc - 60), atol=0.05)


@pytest.mark.parametrize(
    "offset, moves", [(-400, False), (-149, True), (49, True), (300, False), (None, False)]
)
def test_only_readings_on_the_bodys_own_surface_count(offset, moves):
    """An occluder far in front, the background behind, or no reading: the centre stays."""
    rig = _rig()
    p = np.array([[[0.0, 2500.0, 0.0]]])
    _, z = geometry.project(rig.camera(0), jnp.asarray(p[0], jnp.float32))
    value = 0 if offset is None else int(round(float(z[0]) + offset))
    depth = np.full((1, 48, 64), value, np.uint16)
    moved, count = surface_joints(p, np.ones((1, 1), bool), depth, rig)
    assert bool(count[0, 0]) == moves
    if not moves:
        np.testing.assert_array_equal(moved, p)


def test_views_are_averaged_and_invalid_joints_kept():
    rig = _rig(num_views=2)
    p = np.array([[[200.0, 2600.0, 0.0], [0.0, 0.0, 0.0]]])
    valid = np.array([[True, False]])
    depth = []
    for v in range(2):
        _, z = geometry.project(rig.camera(v), jnp.asarray(p[0, :1], jnp.float32))
        depth.append(np.full((48, 64), int(round(float(z[0]) - 50)), np.uint16))
    moved, count = surface_joints(p, valid, np.stack(depth), rig)
    assert count.tolist() == [[2, 0]]
    singles = [
        surface_joints(
            p[:, :1], valid[:, :1], np.stack([depth[v]]), geometry.make_rig([rig.camera(v)])
        )[0][0, 0]
        for v in range(2)
    ]
    np.testing.assert_allclose(moved[0, 0], np.mean(singles, axis=0), atol=0.05)
    np.testing.assert_array_equal(moved[0, 1], p[0, 1])


def test_bad_inputs():
    rig = _rig()
    ok = np.zeros((1, 48, 64), np.uint16)
    with pytest.raises(ValueError, match="joints must be"):
        surface_joints(np.zeros((2, 3)), np.ones((2,), bool), ok, rig)
    with pytest.raises(ValueError, match="depth must be"):
        surface_joints(np.zeros((1, 2, 3)), np.ones((1, 2), bool), np.zeros((2, 48, 64)), rig)
    with pytest.raises(ValueError, match="rig's"):
        surface_joints(np.zeros((1, 2, 3)), np.ones((1, 2), bool), np.zeros((1, 40, 64)), rig)
    with pytest.raises(ValueError, match=">= 0"):
        surface_joints(np.zeros((1, 2, 3)), np.ones((1, 2), bool), ok, rig, in_front_mm=-1)


def test_surface_annotations_of_a_synthetic_frame(tmp_path):
    from configs.synthetic import get_config as synth_config
    from experiments.datasets import with_truth
    from experiments.refine_inputs import gt_room
    from mvpose_jax.data.mvor import load_mvor
    from mvpose_jax.data.synthetic import generate_dataset

    cfg = synth_config("smoke")
    cfg.frames, cfg.days, cfg.seed = 1, 1, 0
    ds = load_mvor(generate_dataset(tmp_path, cfg, progress=False), root=tmp_path)
    before = [p.keypoints.copy() for p in ds.persons3d(ds.frame_ids[0])]
    surf = surface_annotations(ds)
    assert surf.frame_ids == ds.frame_ids
    frame = ds.frame(ds.frame_ids[0])
    gt, valid = gt_room(frame)
    moved, count = surface_joints(gt, valid, frame.depth, frame.rig)
    got, gvalid = gt_room(surf.frame(ds.frame_ids[0], load_images=False))
    np.testing.assert_array_equal(gvalid, valid)
    np.testing.assert_allclose(got[valid], moved[valid], atol=0.5)  # float32 frame changes
    assert count.sum() > 0  # some joints of the synthetic people are seen on their surface
    shift = np.linalg.norm(got - gt, axis=-1)[count > 0]
    assert np.all((shift > 0) & (shift < 300))
    # The source dataset is untouched; "centres" is the identity.
    for p, b in zip(ds.persons3d(ds.frame_ids[0]), before):
        np.testing.assert_array_equal(p.keypoints, b)
    import ml_collections

    assert with_truth(ds, ml_collections.ConfigDict(dict(truth="centres"))) is ds
    with pytest.raises(ValueError, match="data.truth"):
        with_truth(ds, ml_collections.ConfigDict(dict(truth="skin")))
    with pytest.raises(ValueError, match="image root"):
        surface_annotations(load_mvor(tmp_path / "annotations" / "mvor.json"))
    assert got.shape[1] == NUM_JOINTS
