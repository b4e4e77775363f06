"""Body model, pose sampler and scene sampler."""

from __future__ import annotations

import json

import numpy as np
import pytest

from configs.synthetic import get_config
from mvpose_jax.data.synthetic import body as B
from mvpose_jax.data.synthetic import poses as P
from mvpose_jax.data.synthetic import primitives as PR
from mvpose_jax.data.synthetic import scene as S
from mvpose_jax.data.synthetic.cameras import sample_rig
from mvpose_jax.skeleton import (
    HEAD,
    LELB,
    LHIP,
    LSHO,
    LWRI,
    NECK,
    NUM_JOINTS,
    RELB,
    RHIP,
    RSHO,
    RWRI,
)


def _angle(a, b):
    c = np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b)
    return np.rad2deg(np.arccos(np.clip(c, -1, 1)))


@pytest.mark.parametrize("kind", P.POSE_KINDS)
def test_pose_kinematics(kind):
    for seed in range(6):
        rng = np.random.default_rng(seed)
        params = P.sample_pose(rng, kind)
        h = rng.uniform(1550, 1950)
        floor = -1000.0
        sk = P.pose_skeleton(
            params,
            height=h,
            position=rng.uniform(-500, 500, 2),
            yaw_deg=rng.uniform(-180, 180),
            floor_z=floor,
        )
        j, legs = sk.joints, sk.legs
        assert np.all(np.isfinite(j)) and j.shape == (NUM_JOINTS, 3)
        for a, b, frac in (
            (LSHO, LELB, 0.186),
            (RSHO, RELB, 0.186),
            (LELB, LWRI, 0.146),
            (RELB, RWRI, 0.146),
            (NECK, HEAD, 0.06),
        ):
            np.testing.assert_allclose(np.linalg.norm(j[a] - j[b]), frac * h, rtol=1e-6)
        hip_c = (j[LHIP] + j[RHIP]) / 2
        np.testing.assert_allclose(np.linalg.norm(j[NECK] - hip_c), 0.31 * h, rtol=1e-6)
        # Elbow angles respect the limits: the angle between upper arm and forearm.
        for s, e, w, arm in (
            (LSHO, LELB, LWRI, params.left_arm),
            (RSHO, RELB, RWRI, params.right_arm),
        ):
            bend = _angle(j[e] - j[s], j[w] - j[e])
            assert P.LIMITS["elbow_flex"][0] - 1e-6 <= bend <= P.LIMITS["elbow_flex"][1] + 1e-6
            assert abs(bend - arm[2]) < 1e-3
        # Feet on the floor, thigh and shin keep their lengths.
        np.testing.assert_allclose(legs[2:, 2], floor + 0.039 * h, atol=1e-6)
        for hip, knee, ank in ((j[LHIP], legs[0], legs[2]), (j[RHIP], legs[1], legs[3])):
            assert np.linalg.norm(hip - knee) == pytest.approx(0.245 * h, rel=2e-3)
            assert np.linalg.norm(knee - ank) == pytest.approx(0.246 * h, rel=2e-3)
        assert j[HEAD, 2] > floor + 0.6 * h
        if kind in ("standing", "arms_crossed", "walking"):
            assert j[HEAD, 2] > floor + 0.85 * h


def test_pose_limits_and_bad_kind():
    p = P.PoseParams(trunk_pitch=150, left_arm=(500, -20, 300, 0)).clipped()
    assert p.trunk_pitch == P.LIMITS["trunk_pitch"][1]
    assert p.left_arm[0] == P.LIMITS["shoulder_flex"][1]
    assert p.left_arm[1] == 0.0 and p.left_arm[2] == P.LIMITS["elbow_flex"][1]
    with pytest.raises(ValueError, match="unknown pose kind"):
        P.sample_pose(np.random.default_rng(0), "dancing")
    with pytest.raises(ValueError, match="height"):
        P.pose_skeleton(P.PoseParams(), height=900, position=(0, 0), yaw_deg=0, floor_z=0)


def _standing(seed=0, h=1750.0):
    return P.pose_skeleton(
        P.sample_pose(np.random.default_rng(seed), "standing"),
        height=h,
        position=(0, 0),
        yaw_deg=30,
        floor_z=-1000.0,
    )


def test_body_builder_and_missing_joints():
    sk = _standing()
    ap = S.sample_appearance(np.random.default_rng(0), get_config())
    prims = B.build_body(sk.joints, ap, instance=4, floor_z=-1000.0, height=sk.height)
    prims.validate()
    assert np.all(prims.instance == 4)
    want = {B.PARTS[k] for k in ("head", "cap", "torso", "thigh", "foot")}
    assert set(np.unique(prims.part)) >= want
    # Legs generated to the floor: the lowest body point touches the floor.
    ext = [
        np.abs(prims.rotation[k]) @ (prims.scale[k] * [1, 1, 1 + prims.half_length[k]])
        for k in range(len(prims))
    ]
    lowest = min((prims.center[k] - ext[k])[2] for k in range(len(prims)))
    assert -1040 < lowest < -960
    gen = B.build_body(sk.joints, ap, instance=1, floor_z=-1000.0)  # legs generated
    assert len(gen) == len(prims)
    bad = sk.joints.copy()
    bad[LWRI] = np.nan
    with pytest.raises(ValueError, match=r"joints \[8\] are missing"):
        B.build_body(bad, ap, instance=1, floor_z=-1000.0)
    with pytest.raises(ValueError, match="expected"):
        B.build_body(sk.joints[:9], ap, instance=1, floor_z=-1000.0)


@pytest.mark.parametrize("seed", range(4))
def test_fill_missing_joints_flags_exactly_the_missing(seed):
    rng = np.random.default_rng(seed)
    sk = _standing(seed)
    valid = np.ones(NUM_JOINTS, bool)
    drop = rng.choice(
        [HEAD, NECK, LSHO, RHIP, LELB, RWRI, LWRI], size=rng.integers(1, 4), replace=False
    )
    valid[drop] = False
    joints = sk.joints.copy()
    joints[~valid] = 0.0
    filled_j, filled = B.fill_missing_joints(joints, valid)
    assert np.array_equal(filled, ~valid)
    np.testing.assert_array_equal(filled_j[valid], sk.joints[valid])
    assert np.all(np.isfinite(filled_j))
    # Plausible: filled joints lie within 0.6 m of the true ones.
    assert np.all(np.linalg.norm(filled_j[~valid] - sk.joints[~valid], axis=1) < 600)
    B.check_skeleton(filled_j)


def test_fill_missing_joints_needs_a_torso():
    valid = np.zeros(NUM_JOINTS, bool)
    valid[[HEAD, LWRI]] = True
    with pytest.raises(ValueError, match="too few torso joints"):
        B.fill_missing_joints(np.zeros((NUM_JOINTS, 3)), valid)


def test_mvor_sample_skeletons_build(mvor_sample):
    data = json.loads(mvor_sample.read_text())
    T = np.asarray(data["cameras_info"]["camParams"]["firstCamToRoomRef"], float).reshape(4, 4)
    ap = S.sample_appearance(np.random.default_rng(1), get_config())
    for e in data["annotations3D"]:
        k = np.asarray(e["keypoints3D"], float).reshape(12, 4)[:10, :3]
        room = k @ T[:3, :3].T + T[:3, 3]
        prims = B.build_body(room, ap, instance=1, floor_z=-1050.0)
        prims.validate()
        assert 1450 <= B.estimate_height(room) <= 2050


def _core_points(prims, k, n=40, rng=None):
    """Points well inside primitive k (canonical radius <= 0.6)."""
    rng = rng or np.random.default_rng(0)
    q = rng.normal(size=(n, 3))
    q = q / np.linalg.norm(q, axis=1, keepdims=True) * rng.uniform(0, 0.6, (n, 1))
    if prims.kind[k] != PR.BOX:
        q[:, 2] += rng.uniform(-1, 1, n) * prims.half_length[k]
    return prims.center[k] + (q * prims.scale[k]) @ prims.rotation[k].T


def _inside_any(prims, idx, p):
    for k in idx:
        q = (p - prims.center[k]) @ prims.rotation[k] / prims.scale[k]
        if prims.kind[k] == PR.BOX:
            if np.any(np.all(np.abs(q) <= 1, axis=1)):
                return True
        else:
            L = prims.half_length[k]
            if np.any(q[:, 0] ** 2 + q[:, 1] ** 2 + (q[:, 2] - np.clip(q[:, 2], -L, L)) ** 2 <= 1):
                return True
    return False


@pytest.mark.parametrize("seed", range(3))
def test_scene_people_do_not_interpenetrate(seed):
    cfg = get_config()
    rng = np.random.default_rng(seed)
    s = S.sample_scene(rng, cfg, num_people=5)
    prims = s.scene.primitives
    clin = [p for p in s.persons if p.role == "clinician"]
    assert len(clin) == 5
    assert sum(p.role == "patient" for p in s.persons) <= 1
    assert [p.person_id for p in clin] == list(range(5))
    for p in clin:
        assert 1550 <= p.height <= 1950
    people = [np.nonzero(prims.instance == p.instance)[0] for p in clin]
    scenery = np.nonzero((prims.instance == 0) & (prims.kind == PR.BOX))[0]
    for a in range(len(people)):
        pts = np.concatenate([_core_points(prims, k) for k in people[a]])
        for b in range(len(people)):
            if a != b:
                assert not _inside_any(prims, people[b], pts)
        assert not _inside_any(prims, scenery, pts)
    assert np.all(prims.center[:, 2] > s.scene.room.lo[2] - 1)


def test_people_count_distribution():
    cfg = get_config()
    rng = np.random.default_rng(0)
    counts = np.bincount([S.sample_num_people(rng, cfg) for _ in range(4000)], minlength=8)
    freq = counts[1:] / counts.sum()
    probs = np.asarray(cfg.people.count_probs)
    np.testing.assert_allclose(freq[:3], probs[:3], atol=0.03)
    assert abs(freq[3:].sum() - 0.04) < 0.015
    assert counts[0] == 0 and freq.sum() == pytest.approx(1.0)


def test_more_people_than_the_room_holds():
    cfg = get_config()
    with pytest.raises(ValueError, match="holds at most"):
        S.sample_scene(np.random.default_rng(0), cfg, num_people=cfg.people.capacity + 1)
    small = get_config()
    small.people.capacity = 50
    small.people.max_tries = 20
    small.table.length = (600.0, 610.0)
    small.table.width = (400.0, 410.0)
    with pytest.raises(ValueError, match="holds only"):
        S.sample_scene(np.random.default_rng(0), small, num_people=40)


def test_rig_defaults_and_bad_cameras():
    cfg = get_config()
    rig = sample_rig(np.random.default_rng(0), cfg)
    assert rig.num_views == 3 and rig.image_size == (480, 640)
    c = np.asarray(rig.cameras.center)
    above = c[:, 2] - cfg.room.floor_z
    assert np.all(above >= 2400 - 1) and np.all(above <= 2800 + 1)
    f = np.asarray(rig.cameras.focal)
    assert np.all((f > 534) & (f < 541))
    assert np.all(np.abs(np.asarray(rig.cameras.principal) - [319.5, 239.5]) < 25)
    # Every camera sees the table centre.
    from mvpose_jax.data.synthetic.generate import project_points

    uv, z = project_points(rig, np.zeros((1, 3)))
    assert np.all(z > 0) and np.all((uv[..., 0] > 0) & (uv[..., 0] < 640))
    cfg.camera.height = (-500.0, -400.0)
    with pytest.raises(ValueError, match="below the floor"):
        sample_rig(np.random.default_rng(0), cfg)
