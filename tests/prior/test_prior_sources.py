"""Skeleton sources (gt_noisy), the cross-validation table and PR/AP of fused detections
(:func:`mvpose_jax.evaluate.detection_pr`)."""

import jax.numpy as jnp
import numpy as np
import pytest

from configs.detection3d import get_config as det_config
from configs.prior import get_config as prior_config
from mvpose_jax import evaluate, geometry
from mvpose_jax.data.mvor import MVORWriter, image_id_of, multiview_id
from mvpose_jax.data.types import MultiViewFrame, Person2D, Person3D
from mvpose_jax.prior.sources import (
    FrameSkeletons,
    backproject_to_room,
    depth_at_pixels,
    gt_noisy_frame,
)
from mvpose_jax.skeleton import HEAD, NECK, NUM_JOINTS

H, W = 240, 320
TEMPLATE = np.array(
    [
        [0, 0, 1700],
        [0, 0, 1500],
        [-200, 0, 1450],
        [200, 0, 1450],
        [-150, 0, 1000],
        [150, 0, 1000],
        [-250, 0, 1200],
        [250, 0, 1200],
        [-250, 100, 950],
        [250, 100, 950],
    ],
    np.float64,
)


def _rig():
    cams = []
    for eye in ((3500, 0, 2600), (-2000, 3000, 2600), (-2000, -3000, 2600)):
        cams.append(
            geometry.make_camera(
                (260.0, 260.0),
                (W / 2 - 0.5, H / 2 - 0.5),
                geometry.look_at(eye, (0, 0, 1000)),
                width=W,
                height=H,
            )
        )
    return geometry.make_rig(cams)


def _render(rig, people):
    """Depth: the floor (z = 0) everywhere, a small constant-depth disc at every joint."""
    f = np.asarray(rig.cameras.focal)
    c = np.asarray(rig.cameras.principal)
    wfc = np.linalg.inv(np.asarray(rig.cameras.cam_from_world, np.float64))
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
    depth = np.zeros((rig.num_views, H, W), np.uint16)
    kp2d = []
    for v in range(rig.num_views):
        rays = np.stack([(uu - c[v, 0]) / f[v, 0], (vv - c[v, 1]) / f[v, 1], np.ones_like(uu)], -1)
        d_world = rays @ wfc[v][:3, :3].T
        o = wfc[v][:3, 3]
        t = -o[2] / np.where(d_world[..., 2] < -1e-9, d_world[..., 2], np.nan)  # z = t (cam)
        depth[v] = np.where(np.isfinite(t) & (t > 0), np.round(t), 0).astype(np.uint16)
        cam = rig.camera(v)
        per = []
        for joints in people:
            uv, z = (np.asarray(a, np.float64) for a in geometry.project(cam, jnp.asarray(joints)))
            order = np.argsort(-z)  # far joints first: near ones overwrite
            for j in order:
                mask = (uu - uv[j, 0]) ** 2 + (vv - uv[j, 1]) ** 2 <= 2.5**2
                depth[v][mask] = np.uint16(round(z[j]))
            per.append((uv, z))
        kp2d.append(per)
    return depth, kp2d


def _frame(day, index, rng, n_people=2):
    rig = _rig()
    people = []
    while len(people) < n_people:
        off = rng.uniform([-900, -900, 0], [900, 900, 0])
        if all(np.linalg.norm(off - p[NECK] + TEMPLATE[NECK]) > 600 for p in people):
            people.append(TEMPLATE + off)
    depth, kp2d = _render(rig, people)
    ids = tuple(image_id_of(day, v + 1, index) for v in range(3))
    fid = multiview_id(ids)
    persons2d = []
    for v in range(3):
        lst = []
        for pid, (uv, _) in enumerate(kp2d[v]):
            kp = np.concatenate([uv, np.full((NUM_JOINTS, 1), 2.0)], 1)
            lo, hi = uv.min(0), uv.max(0)
            if np.any(lo < 0) or hi[0] > W - 1 or hi[1] > H - 1:
                continue
            lst.append(Person2D(ids[v], pid, "clinician", kp, [*lo, *(hi - lo)]))
        persons2d.append(lst)
    ref_from_world = np.linalg.inv(np.asarray(rig.world_from_ref, np.float64))
    persons3d = [
        Person3D(
            fid, pid, p @ ref_from_world[:3, :3].T + ref_from_world[:3, 3], np.full(NUM_JOINTS, 2)
        )
        for pid, p in enumerate(people)
    ]
    color = np.zeros((3, H, W, 3), np.uint8)
    return MultiViewFrame(fid, ids, day, rig, color, depth, persons2d, persons3d), people


def _noise(**kw):
    n = prior_config().noise
    zero = dict(
        jitter=0.0,
        p_missed=0.0,
        p_gross=0.0,
        p_outlier_joint=0.0,
        p_side_swap=0.0,
        p_drop_joint=0.0,
        spurious_rate=0.0,
        score_std=0.0,
    )
    zero.update(kw)
    for k, v in zero.items():
        n[k] = v
    return n


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_depth_at_pixels_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    depth = (rng.random((30, 40)) * 3000).astype(np.uint16)
    depth[rng.random((30, 40)) < 0.6] = 0
    uv = rng.uniform(-3, 43, size=(50, 2))
    got = depth_at_pixels(depth, uv, 5)
    for k, (u, v) in enumerate(uv):
        c, r = int(round(u)), int(round(v))
        if not (0 <= c < 40 and 0 <= r < 30):
            assert got[k] == 0
            continue
        vals = [
            depth[y, x]
            for y in range(r - 2, r + 3)
            for x in range(c - 2, c + 3)
            if 0 <= y < 30 and 0 <= x < 40 and depth[y, x] > 0
        ]
        assert got[k] == (np.median(vals) if vals else 0)


def test_backproject_matches_geometry():
    rig = _rig()
    rng = np.random.default_rng(0)
    uv = rng.uniform(0, 100, size=(7, 2))
    z = rng.uniform(1000, 4000, size=7)
    for v in range(3):
        cam = rig.camera(v)
        want = geometry.camera_to_world(cam, geometry.backproject(cam, jnp.asarray(uv), z))
        wfc = np.linalg.inv(np.asarray(cam.cam_from_world, np.float64))
        got = backproject_to_room(uv, z, np.asarray(cam.focal), np.asarray(cam.principal), wfc)
        np.testing.assert_allclose(got, np.asarray(want), atol=0.5)


@pytest.mark.parametrize("seed", [0, 1])
def test_gt_noisy_without_noise_recovers_ground_truth(seed):
    rng = np.random.default_rng(seed)
    frame, people = _frame(1, seed, rng)
    fs = gt_noisy_frame(frame, np.random.default_rng(seed), _noise())
    assert isinstance(fs, FrameSkeletons) and len(fs.views) == 3
    np.testing.assert_allclose(fs.gt_room, np.stack(people), atol=1e-2)
    n = 0
    for vs in fs.views:
        assert vs.labels.all() and not vs.spurious.any()
        cam = frame.rig.camera(vs.view)
        all_uv = np.concatenate(
            [np.asarray(geometry.project(cam, jnp.asarray(p))[0]) for p in people]
        )
        for i in range(len(vs)):
            d = np.linalg.norm(np.stack(people) - vs.joints_room[i][None], axis=-1)
            best = np.argmin(d.mean(1))
            # joints whose depth disc no other joint's disc overlaps come back exactly
            px = np.linalg.norm(vs.uv[i][:, None] - all_uv[None], axis=-1)
            clear = np.sort(px, axis=1)[:, 1] > 6.5
            assert vs.valid[i].all() and clear.sum() >= 3
            assert np.all(d[best][clear] < 15), d[best][clear]
            n += 1
    assert n >= 4


def test_gt_noisy_corruptions_and_spurious():
    rng = np.random.default_rng(3)
    frame, _ = _frame(1, 3, rng)
    fs = gt_noisy_frame(
        frame, np.random.default_rng(0), _noise(spurious_rate=3.0, p_gross=0.5, score_std=0.1)
    )
    spur = np.concatenate([v.spurious for v in fs.views])
    labels = np.concatenate([v.labels for v in fs.views])
    assert spur.sum() >= 3 and not labels[spur].any()
    # deterministic for a generator seed
    again = gt_noisy_frame(
        frame, np.random.default_rng(0), _noise(spurious_rate=3.0, p_gross=0.5, score_std=0.1)
    )
    for a, b in zip(fs.views, again.views):
        np.testing.assert_array_equal(a.joints_room, b.joints_room)
    with pytest.raises(ValueError, match="no depth images"):
        gt_noisy_frame(
            MultiViewFrame(frame.frame_id, frame.image_ids, 1, frame.rig),
            np.random.default_rng(0),
            _noise(),
        )


def test_average_precision_and_pr_by_definition():
    # perfect ranking: AP 1; one false positive ranked first: AP = area under interpolated PR
    assert evaluate.average_precision([0.5, 1.0], [1.0, 1.0]) == pytest.approx(1.0)
    p = np.array([0.0, 0.5, 2 / 3])
    r = np.array([0.0, 0.5, 1.0])
    assert evaluate.average_precision(r, p) == pytest.approx(0.5 * 2 / 3 + 0.5 * 2 / 3)
    gt = np.stack([TEMPLATE, TEMPLATE + [2000, 0, 0]])
    frame = FrameSkeletons("f", 1, [], gt, np.ones((2, NUM_JOINTS), bool), np.eye(4))
    ok = np.ones(NUM_JOINTS, bool)
    dets = [
        [
            {"joints": TEMPLATE + [0, 0, 250], "valid": ok, "score": 0.9},  # TP (25 cm)
            {"joints": TEMPLATE + [0, 0, 10], "valid": ok, "score": 0.8},  # duplicate: FP
            {"joints": TEMPLATE + [2000, 350, 0], "valid": ok, "score": 0.7},  # 35 cm: FP
            {"joints": TEMPLATE + [2000, 100, 0], "valid": ok, "score": 0.6},  # TP
        ]
    ]
    no_head = ok.copy()
    no_head[HEAD] = False
    dets[0].append({"joints": TEMPLATE, "valid": no_head, "score": 0.5})  # no head: FP
    pr = evaluate.detection_pr([(frame.gt_room, frame.gt_valid)], dets, tp_mm=300.0)
    np.testing.assert_allclose(pr["precision"], [1, 0.5, 1 / 3, 0.5, 0.4])
    np.testing.assert_allclose(pr["recall"], [0.5, 0.5, 0.5, 1.0, 1.0])
    assert pr["num_tp"] == 2 and pr["ap"] == pytest.approx(0.5 + 0.5 * 0.5)
    assert evaluate.precision_at_recall(pr, 0.9) == pytest.approx(0.5)


def _dataset(tmp_path, n_frames=8, days=(1, 2)):
    rng = np.random.default_rng(0)
    with MVORWriter(tmp_path / "ds") as w:
        for k in range(n_frames):
            w.add(_frame(days[k % len(days)], k, rng)[0])
    return tmp_path / "ds" / "annotations" / "mvor.json"


def test_configs_and_variants():
    for get in (prior_config, det_config):
        full, smoke = get(), get("smoke")
        assert full.forest.n_estimators == 100 and full.forest.max_depth == 10
        assert smoke.forest.n_estimators < full.forest.n_estimators
        assert full.skeletons in ("gt_noisy", "pictorial")
        with pytest.raises(ValueError, match="unknown variant"):
            get("large")
    assert det_config().prior.test_layer == 4 and det_config().fuse.threshold_mm == 300.0
    assert det_config().eval.tp_mm == 300.0
    cfg = prior_config()
    cfg.skeletons = "oracle"
    from mvpose_jax.prior.sources import collect_skeletons

    with pytest.raises(ValueError, match="must be one of"):
        collect_skeletons([], cfg)
