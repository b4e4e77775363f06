"""MVOR annotation/image reading and writing."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from mvpose_jax import geometry as geo
from mvpose_jax.data.mvor import (
    MVORDataset,
    MVORWriter,
    camparams_from_rig,
    image_id_of,
    load_mvor,
    multiview_id,
    parse_image_id,
    rig_from_camparams,
)
from mvpose_jax.data.types import MultiViewFrame, Person2D, Person3D
from mvpose_jax.skeleton import NUM_JOINTS

H, W = 24, 32  # small images keep PNG I/O fast


def make_test_rig(seed: int, views: int = 3, width: int = W, height: int = H) -> geo.Rig:
    rng = np.random.default_rng(seed)
    cams = []
    for v in range(views):
        ang = 2 * np.pi * v / views + rng.uniform(-0.3, 0.3)
        eye = np.array([3000 * np.cos(ang), 3000 * np.sin(ang), 2500 + rng.uniform(-100, 100)])
        T = geo.look_at(eye, rng.uniform(-200, 200, 3))
        cams.append(
            geo.make_camera(
                rng.uniform(20, 40, 2),
                [width / 2 - 0.5, height / 2 - 0.5],
                T,
                dist=rng.uniform(-1e-3, 1e-3, 5),
                width=width,
                height=height,
            )
        )
    return geo.make_rig(cams)


def make_frame(rng, rig: geo.Rig, day: int, index: int, people: int = 2, images=True):
    V = rig.num_views
    ids = tuple(image_id_of(day, v + 1, index) for v in range(V))
    fid = multiview_id(ids)
    persons2d = []
    for v in range(V):
        lst = []
        for p in range(people):
            kp = np.concatenate(
                [rng.uniform(0, W - 1, (NUM_JOINTS, 2)), rng.integers(1, 3, (NUM_JOINTS, 1))], 1
            )
            kp[rng.random(NUM_JOINTS) < 0.2] = 0  # some joints not annotated
            lst.append(
                Person2D(
                    image_id=ids[v],
                    person_id=p,
                    role="clinician",
                    keypoints=kp,
                    bbox=rng.uniform(0, 20, 4),
                    face_blurred=bool(p % 2),
                )
            )
        lst.append(
            Person2D(
                image_id=ids[v],
                person_id=-1,
                role="patient",
                keypoints=np.zeros((NUM_JOINTS, 3)),
                bbox=[1.0, 2.0, 3.5, 4.25],
                only_bbox=True,
            )
        )
        persons2d.append(lst)
    persons3d = []
    for p in range(people):
        vis = rng.integers(1, 3, NUM_JOINTS)
        vis[rng.random(NUM_JOINTS) < 0.2] = 0
        kp = rng.normal(0, 500, (NUM_JOINTS, 3))
        kp[vis == 0] = 0
        persons3d.append(
            Person3D(
                frame_id=fid,
                person_id=p,
                keypoints=kp,
                visibility=vis,
                extra_keypoints=rng.normal(0, 1, (2, 4)),
            )
        )
    color = depth = None
    if images:
        color = rng.integers(0, 256, (V, H, W, 3), dtype=np.uint8)
        depth = rng.integers(0, 2**16, (V, H, W), dtype=np.uint16)
        depth[:, 0, 0] = 0
    return MultiViewFrame(fid, ids, day, rig, color, depth, persons2d, persons3d)


def assert_frames_equal(a: MultiViewFrame, b: MultiViewFrame, images=True):
    assert a.frame_id == b.frame_id and a.image_ids == b.image_ids and a.day == b.day
    assert len(a.persons2d) == len(b.persons2d)
    for la, lb in zip(a.persons2d, b.persons2d):
        assert len(la) == len(lb)
        for pa, pb in zip(la, lb):
            assert (pa.image_id, pa.person_id, pa.role, pa.only_bbox, pa.face_blurred) == (
                pb.image_id,
                pb.person_id,
                pb.role,
                pb.only_bbox,
                pb.face_blurred,
            )
            np.testing.assert_array_equal(pa.keypoints, pb.keypoints)
            np.testing.assert_array_equal(pa.bbox, pb.bbox)
    assert len(a.persons3d) == len(b.persons3d)
    for pa, pb in zip(a.persons3d, b.persons3d):
        assert (pa.frame_id, pa.person_id, pa.role, pa.ref_camera) == (
            pb.frame_id,
            pb.person_id,
            pb.role,
            pb.ref_camera,
        )
        np.testing.assert_array_equal(pa.visibility, pb.visibility)
        np.testing.assert_array_equal(pa.keypoints[pa.valid], pb.keypoints[pb.valid])
        np.testing.assert_array_equal(pa.extra_keypoints, pb.extra_keypoints)
    for x, y in [
        (a.rig.cameras.focal, b.rig.cameras.focal),
        (a.rig.cameras.principal, b.rig.cameras.principal),
        (a.rig.cameras.dist, b.rig.cameras.dist),
    ]:
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    np.testing.assert_allclose(
        np.asarray(a.rig.cameras.cam_from_world),
        np.asarray(b.rig.cameras.cam_from_world),
        rtol=1e-5,
        atol=2e-3,
    )
    np.testing.assert_allclose(
        np.asarray(a.rig.world_from_ref), np.asarray(b.rig.world_from_ref), rtol=1e-5, atol=2e-3
    )
    assert a.rig.image_size == b.rig.image_size
    if images:
        np.testing.assert_array_equal(a.color, b.color)
        np.testing.assert_array_equal(a.depth, b.depth)
        assert a.color.dtype == np.uint8 and a.depth.dtype == np.uint16


# ----------------------------------------------------------------------------- ids


def test_image_ids_round_trip():
    assert parse_image_id(20010000228) == (2, 1, 228)
    assert image_id_of(2, 1, 228) == 20010000228
    assert multiview_id([1, 2, 3]) == "1_2_3"
    for day, cam, idx in [(1, 1, 0), (4, 3, 9_999_999), (12, 999, 5)]:
        assert parse_image_id(image_id_of(day, cam, idx)) == (day, cam, idx)
    with pytest.raises(ValueError, match="day"):
        image_id_of(0, 1, 1)
    with pytest.raises(ValueError, match="pattern"):
        parse_image_id(1234)


# ----------------------------------------------------------------------------- write / read


@pytest.mark.parametrize("seed", [0, 1])
def test_write_read_round_trip(tmp_path, seed):
    rng = np.random.default_rng(seed)
    rig = make_test_rig(seed)
    frames = [
        make_frame(rng, rig, day, idx, people=1 + idx % 3) for day in (1, 2) for idx in (3, 17)
    ]
    with MVORWriter(tmp_path) as w:
        for f in frames:
            w.add(f)
    assert (tmp_path / "day1/cam1/color/000003.png").is_file()
    assert (tmp_path / "day2/cam3/depth/000017.png").is_file()
    ds = load_mvor(tmp_path / "annotations/mvor.json", root=tmp_path)
    assert len(ds) == 4 and ds.days == [1, 2]
    assert ds.frame_ids == [f.frame_id for f in frames]
    for f, g in zip(frames, ds):
        assert_frames_equal(f, g)
    # Second generation: what was read writes back to the same thing.
    out2 = tmp_path / "again"
    with MVORWriter(out2) as w:
        for f in ds:
            w.add(f)
    ds2 = load_mvor(out2 / "annotations/mvor.json", root=out2)
    for f, g in zip(ds, ds2):
        assert_frames_equal(f, g)
    np.testing.assert_allclose(
        np.asarray(ds.rig_for(ds.frame_ids[0]).cameras.cam_from_world),
        np.asarray(ds2.rig_for(ds2.frame_ids[0]).cameras.cam_from_world),
        rtol=1e-6,
        atol=1e-5,
    )


def test_split_by_day(tmp_path):
    rng = np.random.default_rng(3)
    rig = make_test_rig(3)
    frames = [make_frame(rng, rig, day, idx, images=False) for day in (1, 2, 4) for idx in (0, 1)]
    with MVORWriter(tmp_path) as w:
        for f in frames:
            w.add(f)
    ds = load_mvor(tmp_path / "annotations/mvor.json")
    assert ds.days == [1, 2, 4]
    sub = ds.split([1, 4])
    assert sub.days == [1, 4] and len(sub) == 4
    assert {ds.day_of(f) for f in sub.frame_ids} == {1, 4}
    assert len(sub.json["annotations3D"]) == sum(len(f.persons3d) for f in frames if f.day != 2)
    assert all(parse_image_id(e["image_id"])[0] in (1, 4) for e in sub.json["annotations"])
    assert ds.split(2).frame_ids == [f.frame_id for f in frames if f.day == 2]
    with pytest.raises(ValueError, match=r"days \[3\]"):
        ds.split([3])
    keep = {frames[1].frame_id, frames[4].frame_id}
    part = ds.subset(keep)
    assert set(part.frame_ids) == keep and len(part.json["images"]) == 2 * 3
    assert len(part.json["annotations3D"]) == sum(len(frames[i].persons3d) for i in (1, 4))
    assert {part.frame(f).frame_id for f in part.frame_ids} == keep
    with pytest.raises(KeyError, match="no frame"):
        ds.subset(["nope"])


def test_lazy_reading_and_missing_image(tmp_path):
    rng = np.random.default_rng(4)
    rig = make_test_rig(4)
    frames = [make_frame(rng, rig, 1, idx) for idx in range(2)]
    with MVORWriter(tmp_path) as w:
        for f in frames:
            w.add(f)
    missing = tmp_path / "day1/cam2/depth/000001.png"
    missing.unlink()
    ds = load_mvor(tmp_path / "annotations/mvor.json", root=tmp_path)  # loads: images are lazy
    assert_frames_equal(frames[0], ds[0])
    with pytest.raises(FileNotFoundError, match="day1/cam2/depth/000001.png"):
        ds[1]
    f = ds.frame(ds.frame_ids[1], load_images=False)
    assert f.color is None and f.depth is None
    no_root = load_mvor(tmp_path / "annotations/mvor.json")
    assert no_root[1].color is None


def _two_day_dataset(out):
    rng = np.random.default_rng(9)
    rig = make_test_rig(9)
    with MVORWriter(out) as w:
        for day in (1, 2):
            for idx in range(2):
                w.add(make_frame(rng, rig, day, idx))
    return out / "annotations/mvor.json"


def test_root_without_the_layout_is_refused_when_opened(tmp_path, monkeypatch):
    ann = _two_day_dataset(tmp_path / "ds")
    ds_dir = tmp_path / "ds"
    # one folder too deep / too shallow: the message names the folder and the right root
    with pytest.raises(
        ValueError,
        match=rf"colour folder {ds_dir}/day1/day1/cam1/color not "
        rf"found .*pass root={ds_dir}$",
    ):
        load_mvor(ann, root=ds_dir / "day1")
    with pytest.raises(
        ValueError,
        match=rf"colour folder {tmp_path}/day1/cam1/color not found"
        rf".*it is under {ds_dir}: pass root={ds_dir}$",
    ):
        load_mvor(ann, root=tmp_path)
    with pytest.raises(ValueError, match=rf"image root {tmp_path}/nope is not a folder"):
        load_mvor(ann, root=tmp_path / "nope")
    # opening reads no image
    import cv2

    def no_reads(*args, **kwargs):
        raise AssertionError("an image was read while opening the dataset")

    monkeypatch.setattr(cv2, "imread", no_reads)
    assert len(load_mvor(ann, root=ds_dir)) == 4
    monkeypatch.undo()
    # a camera's depth folder missing, then present but without any of the named files
    (ds_dir / "day2/cam3/depth").rename(ds_dir / "day2/cam3/depth_x")
    with pytest.raises(ValueError, match=rf"depth folder {ds_dir}/day2/cam3/depth not found"):
        load_mvor(ann, root=ds_dir)
    (ds_dir / "day2/cam3/depth").mkdir()
    with pytest.raises(
        ValueError,
        match=rf"depth folder {ds_dir}/day2/cam3/depth holds none of "
        "the 2 images the annotations name there",
    ):
        load_mvor(ann, root=ds_dir)
    # check_root=False opens it; the missing images show when their frames are loaded
    ds = load_mvor(ann, root=ds_dir, check_root=False)
    assert ds[0].color is not None
    with pytest.raises(FileNotFoundError, match="day2/cam3/depth/000000.png"):
        ds[2]
    assert len(load_mvor(ann)) == 4  # without a root nothing is checked


def test_bad_image_files(tmp_path):
    rng = np.random.default_rng(5)
    rig = make_test_rig(5)
    with MVORWriter(tmp_path) as w:
        w.add(make_frame(rng, rig, 1, 0))
    import cv2

    cv2.imwrite(str(tmp_path / "day1/cam1/depth/000000.png"), np.zeros((H, W, 3), np.uint8))
    ds = load_mvor(tmp_path / "annotations/mvor.json", root=tmp_path)
    with pytest.raises(ValueError, match="depth image .*000000.png.*16-bit"):
        ds[0]
    cv2.imwrite(str(tmp_path / "day1/cam1/depth/000000.png"), np.zeros((H + 1, W), np.uint16))
    with pytest.raises(ValueError, match="size 32x25 differs"):
        ds[0]


def test_writer_flushes_on_exception_and_periodically(tmp_path):
    rng = np.random.default_rng(6)
    rig = make_test_rig(6)
    frames = [make_frame(rng, rig, 1, idx, images=False) for idx in range(3)]
    with pytest.raises(RuntimeError):
        with MVORWriter(tmp_path / "a") as w:
            w.add(frames[0])
            w.add(frames[1])
            raise RuntimeError("crash while generating")
    assert len(load_mvor(tmp_path / "a/annotations/mvor.json")) == 2
    w = MVORWriter(tmp_path / "b", flush_every=2)
    for f in frames:
        w.add(f)
    assert len(load_mvor(tmp_path / "b/annotations/mvor.json")) == 2  # flushed after 2 frames
    w.close()
    assert len(load_mvor(tmp_path / "b/annotations/mvor.json")) == 3
    assert not list((tmp_path / "b/annotations").glob("*.tmp"))


def test_writer_rejects_bad_frames(tmp_path):
    rng = np.random.default_rng(7)
    rig = make_test_rig(7)
    w = MVORWriter(tmp_path)
    f = make_frame(rng, rig, 1, 0)
    w.add(f)
    with pytest.raises(ValueError, match="already added"):
        w.add(f)
    g = make_frame(rng, rig, 1, 1)
    g.depth = g.depth.astype(np.float32)
    with pytest.raises(ValueError, match="depth must be .*uint16"):
        w.add(g)
    g = make_frame(rng, rig, 1, 2)
    g.day = 3
    with pytest.raises(ValueError, match="decodes to day 1 camera 1, expected day 3"):
        w.add(g)
    g = make_frame(rng, make_test_rig(8), 1, 3)
    with pytest.raises(ValueError, match="calibration differs"):
        w.add(g)
    g = make_frame(rng, rig, 1, 4)
    g.frame_id = "x"
    with pytest.raises(ValueError, match="joined by"):
        w.add(g)


def test_per_day_calibrations(tmp_path):
    rng = np.random.default_rng(9)
    rigs = {1: make_test_rig(10), 2: make_test_rig(11), 3: make_test_rig(10)}
    frames = [make_frame(rng, rigs[d], d, 0, images=False) for d in (1, 2, 3)]
    with MVORWriter(tmp_path) as w:
        for f in frames:
            w.add(f)
    data = json.loads((tmp_path / "annotations/mvor.json").read_text())
    assert isinstance(data["cameras_info"], list)
    assert sorted(e["day_ids"] for e in data["cameras_info"]) == [[1, 3], [2]]
    ds = MVORDataset(data)
    for f in frames:
        assert_frames_equal(f, ds.frame(f.frame_id), images=False)
    # Calibrations named by date: each day takes the latest calibration not after it.
    p1, p2 = (camparams_from_rig(rigs[d]) for d in (1, 2))
    data["dataset_info"] = {
        "datasetid_2_num": {"20150401T0600": 1, "20150402T0600": 2, "20150407T0600": 3}
    }
    data["cameras_info"] = [
        {"camParams": p2, "date_identifier": "20150402"},
        {"camParams": p1, "date_identifier": "20150331"},
    ]
    ds = MVORDataset(data)
    assert_frames_equal(frames[0], ds.frame(frames[0].frame_id), images=False)
    assert_frames_equal(frames[1], ds.frame(frames[1].frame_id), images=False)
    np.testing.assert_allclose(
        np.asarray(ds.rig_for(frames[2].frame_id).cameras.focal), np.asarray(rigs[2].cameras.focal)
    )
    data["cameras_info"] = [{"camParams": p2, "date_identifier": "20150402"}]
    with pytest.raises(ValueError, match="no calibration for day 1"):
        MVORDataset(data)


def test_camparams_rig_round_trip():
    for seed in range(3):
        rig = make_test_rig(seed, views=2 + seed)
        back = rig_from_camparams(camparams_from_rig(rig))
        np.testing.assert_allclose(
            np.asarray(back.cameras.cam_from_world),
            np.asarray(rig.cameras.cam_from_world),
            atol=2e-3,
        )
        np.testing.assert_allclose(
            np.asarray(back.world_from_ref), np.asarray(rig.world_from_ref), atol=2e-3
        )
    rig = make_test_rig(0)
    moved = geo.Rig(rig.cameras, rig.world_from_ref.at[0, 3].add(100.0))
    with pytest.raises(ValueError, match="camera 1's frame"):
        camparams_from_rig(moved)


# ----------------------------------------------------------------------------- the MVOR sample


def test_sample_loads(mvor_sample):
    ds = load_mvor(mvor_sample)
    raw = json.loads(mvor_sample.read_text())
    assert len(ds) == len(raw["multiview_images"]) == 3
    assert ds.days == [2, 3, 4]
    assert sum(len(ds.persons2d(i)) for i in ds.images) == len(raw["annotations"])
    assert sum(len(ds.persons3d(f)) for f in ds.frame_ids) == len(raw["annotations3D"])
    f = ds.frame("20010000228_20020000228_20030000228")
    assert f.image_ids == (20010000228, 20020000228, 20030000228) and f.day == 2
    assert f.color is None and f.rig.image_size == (480, 640)
    # Person 0 of that frame: annotation '15' with ref_camera 1 — still camera-1 coordinates.
    p = [q for q in f.persons3d if q.person_id == 0][0]
    entry = [e for e in raw["annotations3D"] if e["id"] == "15"][0]
    pts = np.asarray(entry["keypoints3D"]).reshape(12, 4)
    np.testing.assert_array_equal(p.keypoints, pts[:10, :3])
    np.testing.assert_array_equal(p.visibility, pts[:10, 3].astype(int))
    assert p.ref_camera == 1 and p.extra_keypoints.shape == (2, 4)
    # The rig follows world_from_cam_v = firstCamToRoomRef @ extrinsics[v].
    cp = raw["cameras_info"]["camParams"]
    F = np.asarray(cp["firstCamToRoomRef"]).reshape(4, 4)
    for v in range(3):
        E = np.asarray(cp["extrinsics"][v]).reshape(4, 4)
        np.testing.assert_allclose(
            np.asarray(f.rig.cameras.cam_from_world[v]), np.linalg.inv(F @ E), rtol=1e-5, atol=1e-2
        )
        np.testing.assert_allclose(
            np.asarray(f.rig.cameras.focal[v]), cp["intrinsics"][v]["focallength"], rtol=1e-6
        )
    np.testing.assert_allclose(np.asarray(f.rig.world_from_ref), F, rtol=1e-5, atol=1e-3)
    only_bbox = [q for i in ds.images for q in ds.persons2d(i) if q.only_bbox]
    assert len(only_bbox) == sum(e["only_bbox"] for e in raw["annotations"])
    assert not any(q.valid.any() for q in only_bbox)


def test_sample_projection_matches_2d(mvor_sample):
    """3D ground truth (camera-1 frame) projected into every view lands near the 2D labels."""
    ds = load_mvor(mvor_sample)
    residuals = []
    for f in ds:
        for p3 in f.persons3d:
            X = geo.ref_to_world(f.rig, p3.keypoints)
            for v in range(f.num_views):
                uv, z = geo.project(f.rig.camera(v), X)
                for p2 in f.persons2d[v]:
                    if p2.person_id == p3.person_id:
                        m = p2.valid & p3.valid
                        assert np.all(np.asarray(z)[m] > 0)
                        residuals.extend(
                            np.linalg.norm(np.asarray(uv)[m] - p2.keypoints[m, :2], axis=1)
                        )
    assert len(residuals) > 50
    assert np.median(residuals) < 12.0  # MVOR's own projections: median ~8 px on the full file


def test_sample_round_trip_through_writer(mvor_sample, tmp_path):
    ds = load_mvor(mvor_sample)
    with MVORWriter(tmp_path) as w:
        for f in ds:
            w.add(f)
    back = load_mvor(tmp_path / "annotations/mvor.json")
    for f, g in zip(ds, back):
        assert_frames_equal(f, g, images=False)
    raw = json.loads(mvor_sample.read_text())
    out = json.loads((tmp_path / "annotations/mvor.json").read_text())
    for key in ("annotations", "annotations3D"):
        written = {e["id"]: e for e in out[key]}
        assert len(written) == len(raw[key])
        for e in raw[key]:
            assert {k: v for k, v in written[e["id"]].items() if k in e} == e
    written = {e["id"]: e for e in out["images"]}
    for e in raw["images"]:
        for k in ("file_name", "width", "height", "cam_id", "day_id", "date_captured"):
            assert written[e["id"]][k] == e[k]
    cp, cq = raw["cameras_info"]["camParams"], out["cameras_info"]["camParams"]
    for k in ("firstCamToRoomRef", "extrinsics"):
        np.testing.assert_allclose(np.asarray(cq[k]), np.asarray(cp[k]), rtol=1e-5, atol=1e-3)


# ----------------------------------------------------------------------------- bad JSON


def _sample_like(tmp_path) -> dict:
    rng = np.random.default_rng(12)
    with MVORWriter(tmp_path) as w:
        w.add(make_frame(rng, make_test_rig(12), 1, 0, images=False))
    return json.loads((tmp_path / "annotations/mvor.json").read_text())


def test_bad_json_errors(tmp_path):
    good = _sample_like(tmp_path)
    MVORDataset(good)

    def broken(edit):
        d = copy.deepcopy(good)
        edit(d)
        return d

    with pytest.raises(ValueError, match="missing key 'annotations3D'"):
        MVORDataset(broken(lambda d: d.pop("annotations3D")), source="x.json")
    with pytest.raises(ValueError, match=r"annotations\[0\]: 'keypoints' must have 30 values"):
        MVORDataset(broken(lambda d: d["annotations"][0].update(keypoints=[1.0] * 27)))
    with pytest.raises(ValueError, match=r"annotations3D\[1\]: 'keypoints3D' must have 4"):
        MVORDataset(broken(lambda d: d["annotations3D"][1].update(keypoints3D=[1.0] * 30)))
    with pytest.raises(ValueError, match=r"extrinsics\[1\]: transform is not invertible"):
        MVORDataset(
            broken(
                lambda d: d["cameras_info"]["camParams"]["extrinsics"].__setitem__(
                    1, [0.0] * 15 + [1.0]
                )
            )
        )
    with pytest.raises(ValueError, match="firstCamToRoomRef: expected a 4x4"):
        MVORDataset(
            broken(lambda d: d["cameras_info"]["camParams"].update(firstCamToRoomRef=[1.0] * 12))
        )
    with pytest.raises(ValueError, match="image_id 999 is not in 'images'"):
        MVORDataset(broken(lambda d: d["annotations"][0].update(image_id=999)))
    with pytest.raises(ValueError, match="is not a frame"):
        MVORDataset(broken(lambda d: d["annotations3D"][0].update(image_ids="1_2_3")))
    with pytest.raises(ValueError, match=r"intrinsics\[0\].distortion: expected 5"):
        MVORDataset(
            broken(
                lambda d: d["cameras_info"]["camParams"]["intrinsics"][0].update(
                    distortion=[0.0] * 4
                )
            )
        )
    p = tmp_path / "bad.json"
    p.write_text("{not json")
    with pytest.raises(ValueError, match="bad.json: not valid JSON"):
        load_mvor(p)
    with pytest.raises(FileNotFoundError, match="nothere.json"):
        load_mvor(tmp_path / "nothere.json")


def test_zero_3d_joints_are_missing(tmp_path):
    d = _sample_like(tmp_path)
    pts = np.asarray(d["annotations3D"][0]["keypoints3D"]).reshape(12, 4)
    pts[:, 3] = 2
    pts[:, :3] = np.where(pts[:, :3] == 0, 1.0, pts[:, :3])
    pts[4, :3] = 0  # coordinates zero with v = 2: missing
    d["annotations3D"][0]["keypoints3D"] = pts.reshape(-1).tolist()
    p = MVORDataset(d).persons3d(d["annotations3D"][0]["image_ids"])[0]
    assert p.visibility[4] == 0 and (p.visibility[np.arange(10) != 4] == 2).all()


def test_box_only_entries_may_omit_keypoints(tmp_path):
    d = _sample_like(tmp_path)
    box_only = [e for e in d["annotations"] if e["only_bbox"]]
    assert box_only
    box_only[0].pop("keypoints")
    ds = MVORDataset(d)
    p = [q for q in ds.persons2d(box_only[0]["image_id"]) if q.only_bbox][0]
    assert not p.valid.any() and p.keypoints.shape == (NUM_JOINTS, 3)
    keyed = [e for e in d["annotations"] if not e["only_bbox"]][0]
    keyed.pop("keypoints")
    with pytest.raises(ValueError, match="missing key 'keypoints'"):
        MVORDataset(d)
