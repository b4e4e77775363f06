"""Synthetic datasets on disk: ground truth, determinism, MVOR round trip, render-mvor."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from configs.synthetic import get_config
from mvpose_jax.data.mvor import load_mvor
from mvpose_jax.data.synthetic import body as B
from mvpose_jax.data.synthetic import generate as G
from mvpose_jax.data.synthetic import poses as P
from mvpose_jax.data.synthetic import primitives as PR
from mvpose_jax.data.synthetic import render as R
from mvpose_jax.data.synthetic import scene as S
from mvpose_jax.data.synthetic.mvor_render import estimate_floor, render_mvor
from mvpose_jax.geometry import look_at, make_camera, make_rig, project, ref_to_world
from mvpose_jax.skeleton import HEAD, LHIP, LWRI, NECK, RHIP


def _cfg(seed=0, frames=2, days=2):
    cfg = get_config("smoke")
    cfg.image.width, cfg.image.height = 64, 48
    cfg.frames, cfg.seed, cfg.days = frames, seed, days
    return cfg


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    path = G.generate_dataset(out, _cfg(), preview=out / "preview.png", progress=False)
    return out, path


def _digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*.png"))
        if "preview" not in p.name
    }


def test_layout_and_load_back(dataset):
    root, path = dataset
    assert path == root / "annotations" / "mvor.json"
    ds = load_mvor(path, root=root)
    assert len(ds) == 2 and ds.days == [1, 2]
    assert (root / "preview.png").is_file()
    cfg = _cfg()
    rig = G.dataset_rig(cfg)
    for i, (day, idx) in enumerate(G.day_schedule(2, 2)):
        frame, _, _ = G.synth_frame(cfg, rig, i, day, idx)
        loaded = ds.frame(frame.frame_id)
        assert loaded.image_ids == frame.image_ids
        assert all(
            f"day{day}/cam{v + 1}/color/{idx:06d}.png" == loaded.images[v].file_name
            for v in range(3)
        )
        np.testing.assert_array_equal(loaded.color, frame.color)
        np.testing.assert_array_equal(loaded.depth, frame.depth)
        assert len(loaded.persons3d) == len(frame.persons3d)
        for a, b in zip(
            sorted(loaded.persons3d, key=lambda p: p.person_id),
            sorted(frame.persons3d, key=lambda p: p.person_id),
        ):
            assert a.person_id == b.person_id and a.role == b.role
            np.testing.assert_allclose(a.keypoints, b.keypoints, atol=1e-9)
            np.testing.assert_array_equal(a.visibility, b.visibility)
            np.testing.assert_allclose(a.extra_keypoints, b.extra_keypoints, atol=1e-9)
        for v in range(3):
            key = lambda p: (p.person_id, p.role)
            la, lb = sorted(loaded.persons2d[v], key=key), sorted(frame.persons2d[v], key=key)
            assert [key(p) for p in la] == [key(p) for p in lb]
            for a, b in zip(la, lb):
                np.testing.assert_allclose(a.keypoints, b.keypoints, atol=1e-9)
                np.testing.assert_allclose(a.bbox, b.bbox)
                assert a.only_bbox == b.only_bbox
        np.testing.assert_allclose(
            np.asarray(loaded.rig.cameras.cam_from_world),
            np.asarray(rig.cameras.cam_from_world),
            atol=1e-3,
        )


def test_2d_ground_truth_is_projection_of_3d(dataset):
    root, path = dataset
    ds = load_mvor(path)
    checked = 0
    for fid in ds.frame_ids:
        rig = ds.rig_for(fid)
        by_id = {p.person_id: p for p in ds.persons3d(fid)}
        for v, iid in enumerate(ds.image_ids_of(fid)):
            for p2 in ds.persons2d(iid):
                if p2.only_bbox or p2.role != "clinician":
                    continue
                p3 = by_id[p2.person_id]
                uv, z = project(rig.camera(v), ref_to_world(rig, p3.keypoints))
                ann = p2.keypoints[:, 2] > 0
                np.testing.assert_allclose(p2.keypoints[ann, :2], np.asarray(uv)[ann], atol=0.02)
                # Joints left unannotated are outside the image.
                out = ~ann
                u, vv = np.asarray(uv)[out].T
                assert np.all((u < 0) | (u > 63) | (vv < 0) | (vv > 47) | (np.asarray(z)[out] <= 0))
                # 3D visibility 2 iff visible in some view.
                checked += 1
    assert checked > 0
    for fid in ds.frame_ids:
        for p3 in ds.persons3d(fid):
            vis2 = np.zeros(10, bool)
            for iid in ds.image_ids_of(fid):
                for p2 in ds.persons2d(iid):
                    if p2.person_id == p3.person_id and not p2.only_bbox:
                        vis2 |= p2.keypoints[:, 2] == 2
            assert np.all(p3.visibility[vis2] == 2)
            assert set(np.unique(p3.visibility)) <= {1, 2}
            hip_c = (p3.keypoints[LHIP] + p3.keypoints[RHIP]) / 2
            np.testing.assert_allclose(p3.extra_keypoints[0, :3], hip_c, atol=1e-6)


def test_determinism_same_seed_same_bytes(dataset, tmp_path):
    root, path = dataset
    G.generate_dataset(tmp_path / "again", _cfg(), progress=False)
    assert _digest(root) == _digest(tmp_path / "again")
    assert json.loads(path.read_text()) == json.loads(
        (tmp_path / "again/annotations/mvor.json").read_text()
    )
    G.generate_dataset(tmp_path / "other", _cfg(seed=1), progress=False)
    assert _digest(root) != _digest(tmp_path / "other")


def _person_scene(occluder: bool):
    sk = P.pose_skeleton(P.PoseParams(), height=1750, position=(0, 0), yaw_deg=-90, floor_z=-1000.0)
    ap = S.sample_appearance(np.random.default_rng(0), get_config())
    prims = [B.build_body(sk.joints, ap, instance=1, floor_z=-1000.0, height=1750, legs=sk.legs)]
    if occluder:
        # A board in front of the head, between the camera (at -y) and the person.
        head = sk.joints[HEAD]
        prims.append(PR.stack_primitives([PR.box(head + [0, -600, 0], np.eye(3), [150, 10, 150])]))
    eye = np.array([0.0, -3000.0, 500.0])
    cam = make_camera([60, 60], [31.5, 23.5], look_at(eye, [0, 0, 0.0]), width=64, height=48)
    far = make_camera(
        [60, 60],
        [31.5, 23.5],
        look_at([0, -3000.0, 500.0], [3000, -3000.0, 500.0]),
        width=64,
        height=48,
    )
    rig = make_rig([cam, far])
    sample = S.SceneSample(
        PR.Scene(PR.Primitives.concatenate(prims)),
        [S.PersonSample(sk.joints, sk.legs, 1750.0, "clinician", 1, 0, "standing")],
        S.Lighting(0.3, np.array([[0, -2000.0, 1500]]), np.array([0.5])),
    )
    return sample, rig


def test_visibility_flags_with_an_occluder():
    cfg = _cfg()
    cfg.sensor.depth.enabled = False
    cfg.sensor.color.enabled = False
    key = G.frame_keys(0, 0)[1]
    results = {}
    for occ in (False, True):
        sample, rig = _person_scene(occ)
        rendered = G.render_scene(sample, rig, key, cfg)
        uv, vis = G.joint_visibility(
            rig,
            sample.persons[0].joints,
            1,
            rendered.instance,
            rendered.depth_clean,
            cfg.annotation.visibility_tol_mm,
        )
        results[occ] = vis
        # View 2 looks away from the person: every joint is outside its image.
        assert np.all(vis[1] == 0)
    free, occl = results[False][0], results[True][0]
    assert free[HEAD] == 2 and free[NECK] == 2
    assert occl[HEAD] == 1
    assert occl[LWRI] == free[LWRI]
    p2d, p3d = G.annotate_frame(sample, rig, rendered, (10010000000, 10020000000), cfg)
    assert len(p2d[0]) == 1 and len(p2d[1]) == 0
    assert p3d[0].visibility[HEAD] == 1
    assert np.array_equal(p2d[0][0].keypoints[:, 2], occl)


def test_render_mvor_on_the_sample(mvor_sample, tmp_path):
    cfg = _cfg()
    out = render_mvor(
        mvor_sample, tmp_path / "rm", cfg, frames=2, preview=tmp_path / "p.png", progress=False
    )
    src = json.loads(Path(mvor_sample).read_text())
    dst = json.loads(out.read_text())
    fids = [
        m["id"]
        for m in src["multiview_images"]
        if any(a["image_ids"] == m["id"] for a in src["annotations3D"])
    ][:2]
    assert [m["id"] for m in dst["multiview_images"]] == fids
    want = {
        (a["image_ids"], a["person_id"]): a["keypoints3D"]
        for a in src["annotations3D"]
        if a["image_ids"] in fids
    }
    got = {(a["image_ids"], a["person_id"]): a["keypoints3D"] for a in dst["annotations3D"]}
    assert want.keys() == got.keys()
    for k in want:
        np.testing.assert_allclose(got[k], want[k], atol=1e-9)
    assert all(a["filled_joints"] == [] for a in dst["annotations3D"])
    ds = load_mvor(out, root=tmp_path / "rm")
    n2d = 0
    for fid in ds.frame_ids:
        fr = ds.frame(fid)
        assert fr.color.shape == (3, 48, 64, 3)
        rig = fr.rig
        for v in range(3):
            for p2 in fr.persons2d[v]:
                if p2.only_bbox:
                    continue
                p3 = next(p for p in fr.persons3d if p.person_id == p2.person_id)
                uv, _ = project(rig.camera(v), ref_to_world(rig, p3.keypoints))
                ann = p2.keypoints[:, 2] > 0
                np.testing.assert_allclose(p2.keypoints[ann, :2], np.asarray(uv)[ann], atol=0.02)
                n2d += 1
    assert n2d > 0
    assert (tmp_path / "p.png").is_file()


def test_render_mvor_fills_and_flags_missing_joints(mvor_sample, tmp_path):
    data = json.loads(Path(mvor_sample).read_text())
    entry = data["annotations3D"][0]
    k = np.asarray(entry["keypoints3D"], float).reshape(12, 4)
    k[LWRI] = 0.0
    entry["keypoints3D"] = k.reshape(-1).tolist()
    src = tmp_path / "edited.json"
    src.write_text(json.dumps(data))
    out = render_mvor(src, tmp_path / "rm", _cfg(), frames=None, progress=False)
    dst = json.loads(out.read_text())
    e3 = next(
        a
        for a in dst["annotations3D"]
        if a["image_ids"] == entry["image_ids"] and a["person_id"] == entry["person_id"]
    )
    assert e3["filled_joints"] == ["left_wrist"]
    assert np.all(np.asarray(e3["keypoints3D"]).reshape(12, 4)[LWRI] == 0.0)
    ids = {int(i) for i in entry["image_ids"].split("_")}
    e2 = [
        a
        for a in dst["annotations"]
        if a["image_id"] in ids and a["person_id"] == entry["person_id"] and not a["only_bbox"]
    ]
    for a in e2:
        assert a["filled_joints"] == ["left_wrist"]
        assert np.asarray(a["keypoints"]).reshape(10, 3)[LWRI].tolist() == [0, 0, 0]


def test_bad_inputs(tmp_path, mvor_sample):
    garbage = tmp_path / "bad.json"
    garbage.write_bytes(b"\x89PNG not json")
    with pytest.raises(ValueError, match="not valid JSON|cannot read"):
        render_mvor(garbage, tmp_path / "o", _cfg(), progress=False)
    with pytest.raises(ValueError, match="cannot read"):
        render_mvor(tmp_path / "missing.json", tmp_path / "o", _cfg(), progress=False)
    data = json.loads(Path(mvor_sample).read_text())
    data["annotations3D"] = []
    empty = tmp_path / "empty.json"
    empty.write_text(json.dumps(data))
    with pytest.raises(ValueError, match="no frames with 3D"):
        render_mvor(empty, tmp_path / "o", _cfg(), progress=False)
    cfg = _cfg()
    cfg.mvor.floor_z = 2500.0  # above every camera of the sample
    with pytest.raises(ValueError, match="not above the floor"):
        render_mvor(mvor_sample, tmp_path / "o2", cfg, progress=False)
    with pytest.raises(ValueError, match="frames must be"):
        G.generate_dataset(tmp_path / "o3", _cfg(frames=0), progress=False)
    with pytest.raises(ValueError, match="no annotated joints"):
        estimate_floor([np.zeros((10, 3))], [np.zeros(10, bool)])


def test_rendering_other_scenes_does_not_recompile():
    cfg = _cfg()
    rig = G.dataset_rig(cfg)
    key = G.frame_keys(0, 0)[1]
    centres = np.asarray(rig.cameras.center, np.float64)
    scenes = [
        S.sample_scene(np.random.default_rng(s), cfg, num_people=n, cameras=centres)
        for s, n in ((0, 1), (1, 3), (2, 2))
    ]
    G.render_scene(scenes[0], rig, key, cfg)
    sizes = (G._shade_stage._cache_size(), R._cast._cache_size())
    for s in scenes[1:]:
        G.render_scene(s, rig, key, cfg)
    assert G._shade_stage._cache_size() == sizes[0]
    # The caster compiles once per pair-list bucket, not per scene.
    assert R._cast._cache_size() <= sizes[1] + 2
    assert len({len(s.scene.primitives) for s in scenes}) > 1
