"""Importing a recording of one's own calibrated RGB-D cameras into the MVOR layout.

Command line::

    python -m mvpose_jax.data.importer --images DIR --cameras cameras.json|yaml --out ROOT \
        [--day 1] [--keep-distortion] [--annotation-file annotations/mvor.json]

The result is a dataset the pipeline reads like MVOR (``load_mvor(ROOT/annotations/mvor.json,
root=ROOT)``): ``ROOT/dayD/camV/{color,depth}/NNNNNN.png`` and an annotation file with the
image entries, one multi-view frame per synchronised capture and the calibration in
``cameras_info.camParams`` (no people: a recording without annotations).

**Input folder** (``DIR``)::

    DIR/<camera name>/color/*    colour images: 8-bit, 1, 3 (BGR as OpenCV writes them) or
                                 4 channels (alpha dropped); .png .jpg .jpeg .bmp .tif .tiff
    DIR/<camera name>/depth/*    depth images registered to that camera's colour images (same
                                 size, pixel for pixel): one channel of any integer or float
                                 type; .png .tif .tiff, or .npy arrays

The camera names are those of the camera file. Within a camera, the k-th colour file pairs
with the k-th depth file in natural sort order (runs of digits compare as numbers, so
``frame_9`` comes before ``frame_10``); zero-padded frame numbers or time stamps in the names
give that order. Across cameras, the k-th pair of every camera forms multi-view frame k, so
the cameras must have been recorded in sync and every camera must have the same number of
colour and depth files. Other files (and hidden ones) are ignored.

**Camera file** (JSON, or YAML with the same keys), in OpenCV's conventions::

    {
      "translation_unit_mm": 1.0,       # optional: millimetres per unit of t (1000 for metres)
      "depth_scale": 1.0,               # optional: millimetres per depth unit, every camera
      "room_from_world": [[...4x4...]], # optional: world frame -> room frame (t in t's unit)
      "cameras": [                      # camera order = MVOR's camera order (cam1, cam2, ...)
        {"name": "left",                # folder DIR/left
         "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
         "dist": [k1, k2, p1, p2, k3],  # OpenCV's order; 4 or 5 values (or 8, 12, 14 with
                                        # zeros past k3); optional, default none
         "R": [[...3x3...]],            # or "rvec": [rx, ry, rz] (Rodrigues)
         "t": [tx, ty, tz],             # (or "tvec")
         "image_size": [W, H],          # optional: checked against the images
         "depth_scale": 1.0}            # optional: this camera's millimetres per depth unit
      ]
    }

``cameras`` may also be an object ``{name: {...}}`` (its key order is the camera order).
``R``, ``t`` map world points to the camera: ``X_cam = R @ X_world + t``, what
``cv2.solvePnP`` (``rvec``, ``tvec``) and ``cv2.calibrateCamera`` give for a target defining
the world frame. For a pair from ``cv2.stereoCalibrate`` (``X2 = R @ X1 + T``) the world
frame is the first camera's: give it ``R`` = identity, ``t`` = 0 and the second ``R``, ``T``.

**Frames.** The room frame of the dataset is the world frame of the camera file, moved by
``room_from_world`` when given, in millimetres. MVOR's room frame has z up and its origin at
the operating table; the prior (auto-context forest) scores skeletons by their room-frame
positions, so a room frame of that kind (e.g. a calibration target lying on the table, z up)
keeps the shipped prior meaningful. Camera 1 of the file is MVOR's reference camera: 3D
annotations and predictions are written in its frame. ``cameras_info.camParams`` holds
``extrinsics[v]`` = camera v → camera 1 and ``firstCamToRoomRef`` = camera 1 → room, as
:func:`mvpose_jax.data.mvor.rig_from_camparams` reads them.

**Distortion.** The pipeline projects without lens distortion (as MVOR's tools do), so by
default every image is resampled to the ideal pinhole camera with the same K
(:func:`mvpose_jax.geometry.undistort_image`: colour bilinear, depth nearest-neighbour, so
no depth reading is blended with another) and the written distortion is zero. With
``keep_distortion`` the images are copied as they are and the coefficients are stored in
MVOR's order (k1, k2, k3, p1, p2).

**Depth.** Each value is multiplied by the camera's ``depth_scale`` (millimetres per unit:
1 for millimetre PNGs such as Kinect, Azure Kinect or RealSense at their default scale, 1000
for float images in metres) and rounded to uint16 millimetres. Zero, negative, non-finite
values and values beyond 65535 mm become 0 ("no reading"; they are counted in the result).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import sys
from collections.abc import Sequence
from pathlib import Path

import cv2
import jax
import numpy as np

from mvpose_jax import geometry
from mvpose_jax.data.mvor import CAM_FACTOR, MVORWriter, image_id_of, multiview_id
from mvpose_jax.data.types import MultiViewFrame

__all__ = [
    "CameraSpec",
    "ImportResult",
    "import_recording",
    "list_recording",
    "main",
    "read_camera_file",
    "rig_from_specs",
]

COLOR_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
DEPTH_EXTENSIONS = (".png", ".tif", ".tiff", ".npy")
_MAX_DEPTH_MM = np.iinfo(np.uint16).max
_ROTATION_TOL = 1e-4


@dataclasses.dataclass(frozen=True)
class CameraSpec:
    """One camera of a camera file, in OpenCV's conventions (world → camera).

    Attributes:
      name: the camera's folder name under the images folder.
      K: (3, 3) intrinsic matrix (no skew).
      dist: (5,) OpenCV distortion (k1, k2, p1, p2, k3).
      R: (3, 3) rotation world → camera.
      t: (3,) translation world → camera, millimetres.
      image_size: (W, H) or None when the file does not say.
      depth_scale: millimetres per unit of this camera's depth images.
    """

    name: str
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    image_size: tuple[int, int] | None
    depth_scale: float

    @property
    def mvor_dist(self) -> np.ndarray:
        """The distortion in the order of MVOR and :mod:`mvpose_jax.geometry`,
        (k1, k2, k3, p1, p2)."""
        k1, k2, p1, p2, k3 = self.dist
        return np.array([k1, k2, k3, p1, p2])


@dataclasses.dataclass(frozen=True)
class ImportResult:
    """What :func:`import_recording` wrote.

    Attributes:
      annotations: the annotation JSON (``load_mvor(annotations, root=root)`` opens it).
      root: the dataset root.
      num_frames: multi-view frames written.
      cameras: camera names, in MVOR camera order (cam1, cam2, ...).
      undistorted: whether the images were resampled to the pinhole model.
      depth_invalid: per camera, depth pixels set to 0 because they were out of range
        (negative, non-finite or beyond 65535 mm after scaling).
    """

    annotations: Path
    root: Path
    num_frames: int
    cameras: tuple[str, ...]
    undistorted: bool
    depth_invalid: tuple[int, ...]


# ----------------------------------------------------------------------------- camera file


def _load_mapping(path: Path) -> dict:
    if not path.is_file():
        raise FileNotFoundError(f"camera file not found: {path}")
    text = path.read_text()
    if path.suffix.lower() in (".yaml", ".yml"):
        if text.lstrip().startswith("%YAML:1.0"):
            raise ValueError(
                f"{path}: an OpenCV FileStorage file (%YAML:1.0) is not read; write the "
                f"cameras with the keys of mvpose_jax.data.importer (K, dist, R or rvec, t)"
            )
        import yaml  # PyYAML comes with flax and ml_collections

        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as err:
            raise ValueError(f"{path}: not valid YAML ({err})") from None
    else:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected an object with 'cameras', got {type(data).__name__}")
    return data


def _array(value, shape: tuple[int, ...], where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: expected numbers of shape {shape}, got {value!r}") from None
    if arr.size != int(np.prod(shape)):
        raise ValueError(f"{where}: expected shape {shape}, got {arr.shape}")
    arr = arr.reshape(shape)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{where}: non-finite values {arr.tolist()}")
    return arr


def _rotation(R: np.ndarray, where: str) -> np.ndarray:
    """The nearest rotation to R (for rounded printed matrices); refuses non-rotations."""
    err = np.abs(R @ R.T - np.eye(3)).max()
    if err > _ROTATION_TOL or np.linalg.det(R) < 0:
        raise ValueError(
            f"{where}: not a rotation matrix (|R R^T - I| = {err:.2g}, det {np.linalg.det(R):.4g})"
        )
    u, _, vt = np.linalg.svd(R)
    return u @ vt


def _one_of(entry: dict, keys: tuple[str, ...], where: str, required: bool = True):
    given = [k for k in keys if k in entry]
    if len(given) > 1:
        raise ValueError(f"{where}: give one of {' or '.join(keys)}, not {given}")
    if not given:
        if required:
            raise ValueError(f"{where}: missing key {' or '.join(repr(k) for k in keys)}")
        return None, None
    return given[0], entry[given[0]]


def _camera_spec(entry, name: str, unit_mm: float, default_scale: float, where: str):
    if not isinstance(entry, dict):
        raise ValueError(f"{where}: expected an object, got {type(entry).__name__}")
    known = {"name", "K", "dist", "R", "rvec", "t", "tvec", "image_size", "depth_scale"}
    unknown = sorted(set(entry) - known)
    if unknown:
        raise ValueError(f"{where}: unknown keys {unknown} (known: {sorted(known)})")
    K = _array(_one_of(entry, ("K",), where)[1], (3, 3), f"{where}.K")
    if K[0, 1] != 0 or K[1, 0] != 0 or not np.allclose(K[2], [0, 0, 1]):
        raise ValueError(
            f"{where}.K: expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew), got {K.tolist()}"
        )
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"{where}.K: focal lengths must be > 0, got {K[0, 0]}, {K[1, 1]}")
    dist = np.zeros(5)
    if entry.get("dist") is not None:
        raw = np.asarray(entry["dist"], np.float64).reshape(-1)
        if raw.size not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(raw)):
            raise ValueError(
                f"{where}.dist: expected OpenCV's 4, 5, 8, 12 or 14 coefficients "
                f"(k1, k2, p1, p2[, k3[, ...]]), got {raw.tolist()}"
            )
        if np.any(raw[5:] != 0):
            raise ValueError(
                f"{where}.dist: only k1, k2, p1, p2, k3 are modelled; the rational / thin-prism "
                f"/ tilt terms must be 0, got {raw[5:].tolist()}"
            )
        dist[: min(raw.size, 5)] = raw[:5]
    key, value = _one_of(entry, ("R", "rvec"), where)
    if key == "R":
        R = _rotation(_array(value, (3, 3), f"{where}.R"), f"{where}.R")
    else:
        R = cv2.Rodrigues(_array(value, (3, 1), f"{where}.rvec"))[0]
    key, value = _one_of(entry, ("t", "tvec"), where)
    t = _array(value, (3,), f"{where}.{key}") * unit_mm
    size = None
    if entry.get("image_size") is not None:
        s = _array(entry["image_size"], (2,), f"{where}.image_size")
        if np.any(s <= 0) or np.any(s != np.round(s)):
            raise ValueError(f"{where}.image_size: expected [W, H] in pixels, got {s.tolist()}")
        size = (int(s[0]), int(s[1]))
    scale = float(entry.get("depth_scale", default_scale))
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"{where}.depth_scale: must be > 0 (mm per depth unit), got {scale}")
    return CameraSpec(str(name), K, dist, R, t, size, scale)


def read_camera_file(path: str | Path) -> tuple[list[CameraSpec], np.ndarray]:
    """Reads a camera file (format in the module docstring).

    Returns:
      (cameras in MVOR camera order, room_from_world (4, 4) mm).

    Raises:
      FileNotFoundError: when the file does not exist.
      ValueError: naming the camera and key for anything missing or malformed.
    """
    path = Path(path)
    data = _load_mapping(path)
    src = str(path)
    known = {"cameras", "translation_unit_mm", "depth_scale", "room_from_world"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"{src}: unknown keys {unknown} (known: {sorted(known)})")
    unit = float(data.get("translation_unit_mm", 1.0))
    scale = float(data.get("depth_scale", 1.0))
    if not (np.isfinite(unit) and unit > 0):
        raise ValueError(f"{src}: translation_unit_mm must be > 0, got {unit}")
    cams = data.get("cameras")
    if isinstance(cams, dict):
        items = list(cams.items())
    elif isinstance(cams, list):
        items = []
        for i, e in enumerate(cams):
            if not isinstance(e, dict) or "name" not in e:
                raise ValueError(f"{src}: cameras[{i}]: missing key 'name' (its folder name)")
            items.append((e["name"], e))
    else:
        raise ValueError(f"{src}: 'cameras' must be a list or an object of cameras")
    if not items:
        raise ValueError(f"{src}: no cameras")
    if len(items) >= 10**10 // CAM_FACTOR:
        raise ValueError(f"{src}: {len(items)} cameras; MVOR's image ids allow at most 999")
    names = [str(n) for n, _ in items]
    if len(set(names)) != len(names):
        raise ValueError(f"{src}: camera names repeat: {names}")
    specs = [
        _camera_spec(e, n, unit, scale, f"{src}: camera {n!r}")
        for (n, e) in zip(names, (e for _, e in items))
    ]
    room = np.eye(4)
    if data.get("room_from_world") is not None:
        room = _array(data["room_from_world"], (4, 4), f"{src}: room_from_world")
        if not np.allclose(room[3], [0, 0, 0, 1]):
            raise ValueError(f"{src}: room_from_world: last row must be [0, 0, 0, 1]")
        room[:3, :3] = _rotation(room[:3, :3], f"{src}: room_from_world")
        room[:3, 3] *= unit
    return specs, room


def rig_from_specs(
    specs: Sequence[CameraSpec],
    room_from_world: np.ndarray | None = None,
    image_size: tuple[int, int] | None = None,
    *,
    keep_distortion: bool = True,
) -> geometry.Rig:
    """The :class:`~mvpose_jax.geometry.Rig` of OpenCV cameras, in the room frame.

    Args:
      specs: the cameras; the first is the reference camera (MVOR's camera 1).
      room_from_world: (4, 4) world → room (identity when None), millimetres.
      image_size: (W, H) of every camera when the specs do not say.
      keep_distortion: store the distortion (in MVOR's order), else zero.

    Raises:
      ValueError: when the cameras have different image sizes or none is known.
    """
    room = np.eye(4) if room_from_world is None else np.asarray(room_from_world, np.float64)
    world_from_room = np.linalg.inv(room)
    cameras = []
    for s in specs:
        size = s.image_size or image_size
        if size is None:
            raise ValueError(f"camera {s.name!r}: image size unknown (give image_size)")
        cam_from_world = np.eye(4)
        cam_from_world[:3, :3], cam_from_world[:3, 3] = s.R, s.t
        cameras.append(
            geometry.make_camera(
                [s.K[0, 0], s.K[1, 1]],
                [s.K[0, 2], s.K[1, 2]],
                cam_from_world @ world_from_room,
                dist=s.mvor_dist if keep_distortion else None,
                width=size[0],
                height=size[1],
            )
        )
    sizes = {(c.width, c.height) for c in cameras}
    if len(sizes) != 1:
        raise ValueError(
            f"the cameras have different image sizes {sorted(sizes)}; MVOR's layout (and the "
            f"pipeline) needs one size for every camera of a rig"
        )
    return geometry.make_rig(cameras)


# ----------------------------------------------------------------------------- images


def _natural_key(name: str):
    return [int(p) if p.isdigit() else p.lower() for p in re.split(r"(\d+)", name)]


def _files(folder: Path, extensions: tuple[str, ...], what: str) -> list[Path]:
    if not folder.is_dir():
        raise FileNotFoundError(f"{what} folder not found: {folder}")
    out = [
        p
        for p in folder.iterdir()
        if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in extensions
    ]
    if not out:
        raise ValueError(f"{folder}: no {what} images ({', '.join(extensions)})")
    return sorted(out, key=lambda p: _natural_key(p.name))


def list_recording(images: str | Path, names: Sequence[str]) -> list[list[tuple[Path, Path]]]:
    """The (colour, depth) file pairs of every camera: ``pairs[v][k]`` is frame k of camera
    ``names[v]`` (pairing rules in the module docstring).

    Raises:
      FileNotFoundError: naming a missing camera, colour or depth folder.
      ValueError: when a camera's colour and depth counts differ, or cameras have
        different numbers of frames.
    """
    images = Path(images)
    if not images.is_dir():
        raise FileNotFoundError(f"images folder not found: {images}")
    pairs = []
    for name in names:
        cam = images / name
        if not cam.is_dir():
            present = sorted(p.name for p in images.iterdir() if p.is_dir())
            raise FileNotFoundError(
                f"camera {name!r} of the camera file has no folder {cam} (folders there: {present})"
            )
        color = _files(cam / "color", COLOR_EXTENSIONS, "colour")
        depth = _files(cam / "depth", DEPTH_EXTENSIONS, "depth")
        if len(color) != len(depth):
            raise ValueError(
                f"camera {name!r}: {len(color)} colour images in {cam / 'color'} but "
                f"{len(depth)} depth images in {cam / 'depth'}; they pair one to one"
            )
        pairs.append(list(zip(color, depth)))
    counts = {name: len(p) for name, p in zip(names, pairs)}
    if len(set(counts.values())) != 1:
        raise ValueError(
            f"the cameras have different numbers of frames {counts}; frame k of every camera "
            f"forms multi-view frame k"
        )
    return pairs


def _read_color(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"cannot decode colour image {path}")
    if img.dtype != np.uint8:
        raise ValueError(f"colour image {path}: expected 8 bits per channel, got {img.dtype}")
    if img.ndim == 2:
        return np.repeat(img[..., None], 3, axis=-1)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        return np.ascontiguousarray(img[..., 2::-1])  # BGR(A) -> RGB
    raise ValueError(f"colour image {path}: expected 1, 3 or 4 channels, got shape {img.shape}")


def _read_depth_raw(path: Path) -> np.ndarray:
    if path.suffix.lower() == ".npy":
        try:
            img = np.load(path, allow_pickle=False)
        except ValueError as err:
            raise ValueError(f"cannot read depth array {path}: {err}") from None
    else:
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ValueError(f"cannot decode depth image {path}")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.ndim != 2 or not (np.issubdtype(img.dtype, np.integer) or img.dtype.kind == "f"):
        raise ValueError(
            f"depth image {path}: expected one channel of numbers, got {img.dtype} {img.shape}"
        )
    return img


def depth_to_mm(raw: np.ndarray, depth_scale: float) -> tuple[np.ndarray, int]:
    """(uint16 millimetres, count of readings set to 0 as out of range) of a depth image.

    Values times ``depth_scale`` are rounded; zero stays zero; negative, non-finite and
    > 65535 mm values become 0 (no reading).
    """
    mm = np.asarray(raw, np.float64) * float(depth_scale)
    with np.errstate(invalid="ignore"):
        bad = ~np.isfinite(mm) | (mm < 0) | (np.round(mm) > _MAX_DEPTH_MM)
    out = np.where(bad, 0.0, np.round(np.nan_to_num(mm)))
    return out.astype(np.uint16), int(bad.sum())


_undistort = jax.jit(geometry.undistort_image, static_argnames=("order",))


# ----------------------------------------------------------------------------- import


def import_recording(
    images: str | Path,
    cameras: str | Path,
    out: str | Path,
    *,
    day: int = 1,
    keep_distortion: bool = False,
    annotation_file: str = "annotations/mvor.json",
    progress: bool = False,
) -> ImportResult:
    """Writes a recording of calibrated RGB-D cameras as an MVOR-layout dataset.

    Args:
      images: the input folder (``DIR/<camera>/{color,depth}/``; module docstring).
      cameras: the camera file (JSON or YAML, OpenCV conventions; module docstring).
      out: the dataset root to create (``out/dayD`` and the annotation file must not exist).
      day: the recording day of every frame (MVOR's ``day_id``, part of the image ids).
      keep_distortion: copy the images as they are and store the distortion; by default
        the images are undistorted to the pinhole model and the distortion written is 0.
      annotation_file: the annotation JSON's path relative to ``out``.
      progress: show a progress bar.

    Returns:
      An :class:`ImportResult`.

    Raises:
      FileNotFoundError: naming a missing file or folder.
      ValueError: naming the file (and key) of anything malformed: the camera file, image
        sizes that differ from the camera's or between colour and depth, unreadable images.
    """
    specs, room = read_camera_file(cameras)
    out = Path(out)
    if not (isinstance(day, (int, np.integer)) and day >= 1):
        raise ValueError(f"day must be an integer >= 1, got {day!r}")
    ann_path = out / annotation_file
    for existing in (out / f"day{day}", ann_path):
        if existing.exists():
            raise ValueError(f"{existing} exists already; give an empty --out or another --day")
    pairs = list_recording(images, [s.name for s in specs])
    num_frames = len(pairs[0])
    if num_frames >= CAM_FACTOR:
        raise ValueError(f"{num_frames} frames; MVOR's image ids allow at most {CAM_FACTOR - 1}")
    first = _read_color(pairs[0][0][0])
    rig = rig_from_specs(
        specs, room, (first.shape[1], first.shape[0]), keep_distortion=keep_distortion
    )
    lens = rig_from_specs(specs, room, (first.shape[1], first.shape[0]), keep_distortion=True)
    undistort = not keep_distortion and any(np.any(s.dist != 0) for s in specs)
    H, W = rig.image_size
    invalid = [0] * len(specs)
    info = {
        "description": f"imported by mvpose_jax.data.importer from {Path(images)} with "
        f"cameras {Path(cameras)}",
        "cameras": [s.name for s in specs],
        "undistorted": bool(undistort),
    }
    frames = range(num_frames)
    if progress:
        from tqdm import tqdm

        frames = tqdm(frames, desc="importing frames", unit="frame")
    with MVORWriter(out, annotation_file=annotation_file, info=info) as writer:
        for k in frames:
            color = np.zeros((len(specs), H, W, 3), np.uint8)
            depth = np.zeros((len(specs), H, W), np.uint16)
            for v, spec in enumerate(specs):
                cpath, dpath = pairs[v][k]
                c = first if (v, k) == (0, 0) else _read_color(cpath)
                raw = _read_depth_raw(dpath)
                if c.shape[:2] != (H, W):
                    raise ValueError(
                        f"colour image {cpath}: size {c.shape[1]}x{c.shape[0]}, but camera "
                        f"{spec.name!r} is {W}x{H}"
                    )
                if raw.shape != (H, W):
                    raise ValueError(
                        f"depth image {dpath}: size {raw.shape[1]}x{raw.shape[0]}, but its "
                        f"colour image {cpath.name} is {W}x{H}; depth must be registered to "
                        f"the colour image (same size, pixel for pixel)"
                    )
                d, n_bad = depth_to_mm(raw, spec.depth_scale)
                invalid[v] += n_bad
                if undistort and np.any(spec.dist != 0):
                    cam = lens.camera(v)
                    c = np.asarray(_undistort(cam, c, order=1))
                    d = np.asarray(_undistort(cam, d, order=0))
                color[v], depth[v] = c, d
            ids = tuple(image_id_of(day, v + 1, k) for v in range(len(specs)))
            writer.add(MultiViewFrame(multiview_id(ids), ids, day, rig, color=color, depth=depth))
    return ImportResult(
        ann_path, out, num_frames, tuple(s.name for s in specs), bool(undistort), tuple(invalid)
    )


# ----------------------------------------------------------------------------- CLI


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m mvpose_jax.data.importer",
        description="Import colour + depth images of calibrated cameras into the MVOR layout "
        "(input layout and camera file: the module docstring of mvpose_jax.data.importer).",
    )
    parser.add_argument("--images", required=True, help="DIR with <camera>/color and /depth")
    parser.add_argument("--cameras", required=True, help="camera file (JSON or YAML)")
    parser.add_argument("--out", required=True, help="dataset root to create")
    parser.add_argument("--day", type=int, default=1, help="recording day of the frames")
    parser.add_argument(
        "--keep-distortion",
        action="store_true",
        help="copy the images and store the distortion instead of undistorting them",
    )
    parser.add_argument("--annotation-file", default="annotations/mvor.json")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    try:
        res = import_recording(
            args.images,
            args.cameras,
            args.out,
            day=args.day,
            keep_distortion=args.keep_distortion,
            annotation_file=args.annotation_file,
            progress=not args.quiet,
        )
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(
        f"wrote {res.num_frames} frames of {len(res.cameras)} cameras "
        f"({', '.join(f'cam{v + 1}={n}' for v, n in enumerate(res.cameras))}) to {res.root}"
        f"{' (undistorted)' if res.undistorted else ''}\nannotations: {res.annotations}"
    )
    for name, n in zip(res.cameras, res.depth_invalid):
        if n:
            print(f"camera {name!r}: {n} depth readings out of range were set to 0")
    return 0


if __name__ == "__main__":
    sys.exit(main())
