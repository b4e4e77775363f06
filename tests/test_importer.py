"""The importer of one's own cameras: a synthetic rig written in OpenCV's conventions comes back
from ``load_mvor`` projecting like ``cv2.projectPoints``, with MVOR's camParams semantics,
depth in millimetres, undistorted images where asked, and clear errors for bad input."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from mvpose_jax import geometry as geo
from mvpose_jax.data.importer import depth_to_mm, import_recording, main, read_camera_file
from mvpose_jax.data.mvor import load_mvor

W, H = 64, 48
NAMES = ("ceiling_a", "ceiling_b", "ceiling_c")
# OpenCV order (k1, k2, p1, p2, k3)
DIST = np.array([[0.08, -0.05, 0.002, -0.001, 0.01], [-0.1, 0.04, 0.0, 0.003, 0.0], [0.0] * 5])
# float32 cameras: pixels carry ~ a few float32 ulps of f * |X| / Z (f ~ 55 px, |X| / Z <~ 2)
PIXEL_ATOL = 1e-3
# the rig (and so the written camParams) holds float32 transforms: a camera-frame point
# R X + t with |R X| + |t| <~ 6000 mm carries ~ a few ulps of that through two transforms
MM_ATOL = 8 * float(np.finfo(np.float32).eps) * 6000  # ~ 6e-3 mm


def opencv_rig(rng) -> list[dict]:
    """Three ceiling cameras around a z-up room (mm): K, OpenCV distortion, R, t."""
    cams = []
    for v, a in enumerate((0.3, 2.4, 4.3)):
        eye = np.array([2600 * np.cos(a), 2600 * np.sin(a), 2500 + 100 * v])
        T = geo.look_at(eye, [0.0, 0.0, 900.0])
        fx, fy = 55.0 + 2 * v + rng.uniform(-1, 1), 54.0 + rng.uniform(-1, 1)
        K = np.array([[fx, 0, W / 2 + rng.uniform(-2, 2)], [0, fy, H / 2 + rng.uniform(-2, 2)]])
        K = np.vstack([K, [0, 0, 1]])
        cams.append({"name": NAMES[v], "K": K, "dist": DIST[v], "R": T[:3, :3], "t": T[:3, 3]})
    return cams


def room_points(rng, n=60) -> np.ndarray:
    return rng.uniform([-800, -800, 300], [800, 800, 1800], (n, 3))


def write_recording(root: Path, cams, frames, *, names=None) -> dict:
    """Colour + depth files per camera; returns {camera: [(colour RGB, depth mm float), ...]}.

    Camera 0: uint16 PNG depth in half millimetres; camera 1: float32 .npy in metres;
    camera 2: uint16 PNG in millimetres and a BGRA colour PNG. Files are named frame_<k>
    without zero padding (natural sort order needed)."""
    truth = {}
    rng = np.random.default_rng(1)
    for v, cam in enumerate(cams):
        cdir, ddir = root / cam["name"] / "color", root / cam["name"] / "depth"
        cdir.mkdir(parents=True)
        ddir.mkdir(parents=True)
        truth[cam["name"]] = []
        for k in frames:
            rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
            mm = rng.integers(500, 6000, (H, W)).astype(np.float64)
            mm[rng.random((H, W)) < 0.1] = 0  # no reading
            bgr = rgb[..., ::-1]
            if v == 2:
                bgr = np.concatenate([bgr, np.full((H, W, 1), 255, np.uint8)], -1)
            cv2.imwrite(str(cdir / f"frame_{k}.png"), bgr)
            if v == 0:
                cv2.imwrite(str(ddir / f"frame_{k}.png"), (2 * mm).astype(np.uint16))
            elif v == 1:
                np.save(ddir / f"frame_{k}.npy", (mm / 1000).astype(np.float32))
            else:
                cv2.imwrite(str(ddir / f"frame_{k}.png"), mm.astype(np.uint16))
            truth[cam["name"]].append((rgb, mm))
    return truth


def camera_file(
    path: Path, cams, *, metres=False, rvec_for=(), extra=None, depth_scales=(0.5, 1000.0)
) -> Path:
    unit = 1000.0 if metres else 1.0
    entries = []
    for cam in cams:
        e = {"name": cam["name"], "K": cam["K"].tolist(), "dist": cam["dist"].tolist()}
        if cam["name"] in rvec_for:
            e["rvec"] = cv2.Rodrigues(cam["R"])[0].ravel().tolist()
            e["tvec"] = (cam["t"] / unit).tolist()
        else:
            e["R"], e["t"] = cam["R"].tolist(), (cam["t"] / unit).tolist()
        entries.append(e)
    for e, scale in zip(entries, depth_scales):  # write_recording's depth units
        e["depth_scale"] = scale
    data = {"translation_unit_mm": unit, "cameras": entries} | (extra or {})
    if path.suffix == ".yaml":
        import yaml

        path.write_text(yaml.safe_dump(data))
    else:
        path.write_text(json.dumps(data))
    return path


def test_round_trip_keeps_projection_frames_and_depth(tmp_path):
    rng = np.random.default_rng(0)
    cams = opencv_rig(rng)
    truth = write_recording(tmp_path / "rec", cams, frames=(8, 9, 10))
    # one pixel of each special kind in camera 1's .npy (metres): NaN, negative, 70 m
    npy = tmp_path / "rec" / NAMES[1] / "depth" / "frame_9.npy"
    d = np.load(npy)
    d[0, 0], d[0, 1], d[0, 2] = np.nan, -1.0, 70.0
    np.save(npy, d)
    for j in range(3):
        truth[NAMES[1]][1][1][0, j] = 0
    cfile = camera_file(tmp_path / "cams.json", cams, metres=True, rvec_for=(NAMES[1],))
    res = import_recording(tmp_path / "rec", cfile, tmp_path / "out", keep_distortion=True)
    assert res.num_frames == 3 and res.cameras == NAMES and not res.undistorted
    assert res.depth_invalid == (0, 3, 0)

    ds = load_mvor(res.annotations, root=res.root)
    assert len(ds) == 3 and ds.days == [1]
    assert (tmp_path / "out/day1/cam3/depth/000002.png").is_file()
    for k in range(3):  # frame_8, frame_9, frame_10 in that (natural) order
        frame = ds[k]
        assert frame.color.shape == (3, H, W, 3) and frame.depth.dtype == np.uint16
        for v, name in enumerate(NAMES):
            rgb, mm = truth[name][k]
            np.testing.assert_array_equal(frame.color[v], rgb)
            np.testing.assert_array_equal(frame.depth[v], mm.astype(np.uint16))

    # the cameras project room points as OpenCV does (distortion included)
    X = room_points(rng)
    rig = ds.rig_for(ds.frame_ids[0])
    for v, cam in enumerate(cams):
        rvec = cv2.Rodrigues(cam["R"])[0]
        want, _ = cv2.projectPoints(X / 1000, rvec, cam["t"] / 1000, cam["K"], cam["dist"])
        got, z = geo.project(rig.camera(v), X, distort=True)
        assert np.all(np.asarray(z) > 0)
        np.testing.assert_allclose(np.asarray(got), want[:, 0], rtol=0, atol=PIXEL_ATOL)

    # camParams as MVOR's reader takes them: extrinsics[v] camera v -> camera 1 and
    # firstCamToRoomRef camera 1 -> room, the room being the camera file's world frame
    params = json.loads(res.annotations.read_text())["cameras_info"]["camParams"]
    cam1_to_room = np.reshape(params["firstCamToRoomRef"], (4, 4))
    Xh = np.concatenate([X, np.ones((len(X), 1))], 1)
    X_cam1 = Xh @ np.linalg.inv(cam1_to_room).T
    np.testing.assert_allclose(X_cam1[:, :3], X @ cams[0]["R"].T + cams[0]["t"], atol=MM_ATOL)
    for v, cam in enumerate(cams):
        X_v = X_cam1 @ np.linalg.inv(np.reshape(params["extrinsics"][v], (4, 4))).T
        np.testing.assert_allclose(X_v[:, :3], X @ cam["R"].T + cam["t"], atol=MM_ATOL)
        intr = params["intrinsics"][v]
        f32 = float(np.finfo(np.float32).eps)  # the rig stores float32
        assert intr["focallength"] == pytest.approx([cam["K"][0, 0], cam["K"][1, 1]], rel=f32)
        k1, k2, p1, p2, k3 = cam["dist"]
        assert intr["distortion"] == pytest.approx([k1, k2, k3, p1, p2], rel=f32)  # MVOR's order


def test_room_from_world_moves_the_room_frame(tmp_path):
    rng = np.random.default_rng(5)
    cams = opencv_rig(rng)
    write_recording(tmp_path / "rec", cams, frames=(0,))
    c, s = np.cos(0.7), np.sin(0.7)
    room_m = np.array([[c, -s, 0, 0.5], [s, c, 0, -0.2], [0, 0, 1, 0.1], [0, 0, 0, 1.0]])
    extra = {"room_from_world": room_m.tolist()}  # translation in the file's unit (metres)
    cfile = camera_file(tmp_path / "cams.json", cams, metres=True, extra=extra)
    res = import_recording(tmp_path / "rec", cfile, tmp_path / "out", keep_distortion=True)
    ds = load_mvor(res.annotations, root=res.root)
    rig = ds.rig_for(ds.frame_ids[0])
    room_mm = room_m.copy()
    room_mm[:3, 3] *= 1000
    X_room = room_points(rng)
    X_world = np.concatenate([X_room, np.ones((len(X_room), 1))], 1) @ np.linalg.inv(room_mm).T
    for v, cam in enumerate(cams):
        rvec = cv2.Rodrigues(cam["R"])[0]
        want, _ = cv2.projectPoints(
            X_world[:, :3] / 1000, rvec, cam["t"] / 1000, cam["K"], cam["dist"]
        )
        got, _ = geo.project(rig.camera(v), X_room, distort=True)
        np.testing.assert_allclose(np.asarray(got), want[:, 0], rtol=0, atol=PIXEL_ATOL)


def test_default_undistorts_images_to_the_pinhole_camera(tmp_path):
    rng = np.random.default_rng(2)
    cams = opencv_rig(rng)
    rec = tmp_path / "rec"
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    for cam in cams:
        (rec / cam["name"] / "color").mkdir(parents=True)
        (rec / cam["name"] / "depth").mkdir(parents=True)
        # colour and depth encode their own pixel position (red 4u, green 5v; depth by
        # integer pixel), so the importer's resampling can be read back off the images
        rgb = np.stack([4 * u, 5 * v, np.zeros_like(u)], -1).astype(np.uint8)
        cv2.imwrite(str(rec / cam["name"] / "color" / "000.png"), rgb[..., ::-1])
        code = (1000 + 10 * u + 1000 * v).astype(np.uint16)
        cv2.imwrite(str(rec / cam["name"] / "depth" / "000.png"), code)
    res = import_recording(
        rec, camera_file(tmp_path / "c.yaml", cams, depth_scales=()), tmp_path / "o"
    )
    assert res.undistorted
    ds = load_mvor(res.annotations, root=res.root)
    params = json.loads(res.annotations.read_text())["cameras_info"]["camParams"]
    assert all(i["distortion"] == [0.0] * 5 for i in params["intrinsics"])
    frame = ds[0]
    for k, cam in enumerate(cams):
        # where OpenCV's distortion sends each output pixel's ray: the source pixel
        rays = np.linalg.solve(cam["K"], np.stack([u.ravel(), v.ravel(), np.ones(u.size)]))
        src, _ = cv2.projectPoints(rays.T, np.zeros(3), np.zeros(3), cam["K"], cam["dist"])
        src = src[:, 0].reshape(H, W, 2)
        inside = np.all((src >= 1) & (src <= [W - 2, H - 2]), -1)
        col = frame.color[k].astype(np.float64)
        # bilinear on a linear ramp is exact; the 8-bit values round to 1/8 (u), 1/10 (v) px
        np.testing.assert_allclose(col[..., 0][inside] / 4, src[..., 0][inside], atol=0.13)
        np.testing.assert_allclose(col[..., 1][inside] / 5, src[..., 1][inside], atol=0.11)
        # depth: nearest neighbour, every value one of the source readings, never a blend
        dep = frame.depth[k].astype(np.int64)[inside] - 1000
        du, dv = dep % 1000 / 10, dep // 1000
        assert np.all(dep % 10 == 0)
        assert np.all(np.abs(du - src[..., 0][inside]) <= 0.5 + 1e-3)
        assert np.all(np.abs(dv - src[..., 1][inside]) <= 0.5 + 1e-3)
        if np.any(cam["dist"] != 0):
            assert np.any(col[..., 0][inside] / 4 != u[inside])  # the images did move


def test_depth_to_mm():
    raw = np.array([[0, 1, 2.5, 3.5], [-4, np.inf, np.nan, 65535.4], [65535.6, 1e9, 7, 8]])
    mm, bad = depth_to_mm(raw, 1.0)
    np.testing.assert_array_equal(mm, [[0, 1, 2, 4], [0, 0, 0, 65535], [0, 0, 7, 8]])
    assert mm.dtype == np.uint16 and bad == 5
    np.testing.assert_array_equal(depth_to_mm(np.array([[1.5, 2.0]]), 1000.0)[0], [[1500, 2000]])


def _good_setup(tmp_path):
    cams = opencv_rig(np.random.default_rng(3))
    write_recording(tmp_path / "rec", cams, frames=(0, 1))
    return cams


def _edit_camera_file(tmp_path, cams, change) -> Path:
    path = camera_file(tmp_path / "cams.json", cams)
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize(
    "change,message",
    [
        (lambda d: d["cameras"][0]["K"][0].__setitem__(1, 0.5), r"'ceiling_a'.K: .*no skew"),
        (
            lambda d: d["cameras"][1].__setitem__("dist", [0.1] * 6),
            r"'ceiling_b'.dist: expected OpenCV's 4, 5, 8, 12 or 14",
        ),
        (
            lambda d: d["cameras"][1].__setitem__("dist", [0.1] * 5 + [0.2, 0, 0]),
            "rational / thin-prism / tilt terms must be 0",
        ),
        (
            lambda d: d["cameras"][2]["R"][0].__setitem__(0, 2.0),
            r"'ceiling_c'.R: not a rotation matrix",
        ),
        (lambda d: d["cameras"][0].pop("t"), r"'ceiling_a': missing key 't' or 'tvec'"),
        (
            lambda d: d["cameras"][0].__setitem__("rvec", [0, 0, 0]),
            r"give one of R or rvec, not \['R', 'rvec'\]",
        ),
        (lambda d: d["cameras"][0].__setitem__("Kmat", 1), r"unknown keys \['Kmat'\]"),
        (lambda d: d["cameras"][0].__setitem__("t", [1, 2]), r"'ceiling_a'.t: expected shape"),
        (lambda d: d["cameras"][2].__setitem__("depth_scale", 0), "depth_scale: must be > 0"),
        (
            lambda d: [c.__setitem__("image_size", [W + 1, H]) for c in d["cameras"]],
            rf"size {W}x{H}, but camera 'ceiling_a' is {W + 1}x{H}",
        ),
        (
            lambda d: d["cameras"][2].__setitem__("image_size", [W + 1, H]),
            r"different image sizes \[\(64, 48\), \(65, 48\)\]",
        ),
        (lambda d: d["cameras"][1].__setitem__("name", "ceiling_a"), "camera names repeat"),
        (
            lambda d: d["cameras"][2].__setitem__("name", "nope"),
            r"camera 'nope' of the camera file has no folder .*rec/nope",
        ),
        (lambda d: d.__setitem__("cameras", []), "no cameras"),
    ],
)
def test_bad_camera_files_are_refused(tmp_path, change, message):
    cams = _good_setup(tmp_path)
    cfile = _edit_camera_file(tmp_path, cams, change)
    with pytest.raises((ValueError, FileNotFoundError), match=message):
        import_recording(tmp_path / "rec", cfile, tmp_path / "out")


def test_bad_recordings_are_refused(tmp_path):
    cams = _good_setup(tmp_path)
    cfile = camera_file(tmp_path / "cams.json", cams)
    rec = tmp_path / "rec"
    (rec / NAMES[2] / "depth" / "frame_1.png").rename(tmp_path / "held.png")
    with pytest.raises(ValueError, match=r"'ceiling_c': 2 colour images .* but 1 depth"):
        import_recording(rec, cfile, tmp_path / "out")
    (rec / NAMES[2] / "color" / "frame_1.png").unlink()
    with pytest.raises(ValueError, match="different numbers of frames"):
        import_recording(rec, cfile, tmp_path / "out")
    (tmp_path / "held.png").rename(rec / NAMES[2] / "depth" / "frame_1.png")
    cv2.imwrite(str(rec / NAMES[2] / "color" / "frame_1.png"), np.zeros((H, W, 3), np.uint8))
    cv2.imwrite(str(rec / NAMES[2] / "depth" / "frame_1.png"), np.zeros((H, W + 2), np.uint16))
    with pytest.raises(ValueError, match=r"depth image .*frame_1.png: size 66x48, but its colour"):
        import_recording(rec, cfile, tmp_path / "out")
    cv2.imwrite(str(rec / NAMES[2] / "depth" / "frame_1.png"), np.zeros((H, W, 3), np.uint8))
    with pytest.raises(ValueError, match="expected one channel of numbers"):
        import_recording(rec, cfile, tmp_path / "out2")
    (tmp_path / "taken" / "day1").mkdir(parents=True)
    with pytest.raises(ValueError, match="day1 exists already"):
        import_recording(rec, cfile, tmp_path / "taken")
    cv_yaml = tmp_path / "cv.yaml"
    cv_yaml.write_text("%YAML:1.0\n---\nK: !!opencv-matrix\n  rows: 3\n")
    with pytest.raises(ValueError, match="OpenCV FileStorage file"):
        read_camera_file(cv_yaml)
    with pytest.raises(FileNotFoundError, match="camera file not found"):
        read_camera_file(tmp_path / "none.json")


def test_cli(tmp_path, capsys):
    cams = _good_setup(tmp_path)
    cfile = camera_file(tmp_path / "cams.json", cams)
    args = ["--images", str(tmp_path / "rec"), "--cameras", str(cfile), "--quiet"]
    assert main([*args, "--out", str(tmp_path / "out"), "--day", "3"]) == 0
    out = capsys.readouterr().out
    assert "wrote 2 frames of 3 cameras (cam1=ceiling_a" in out and "(undistorted)" in out
    ds = load_mvor(tmp_path / "out/annotations/mvor.json", root=tmp_path / "out")
    assert ds.days == [3] and len(ds) == 2
    assert main([*args, "--out", str(tmp_path / "out"), "--day", "3"]) == 2
    assert "error: " in capsys.readouterr().err
