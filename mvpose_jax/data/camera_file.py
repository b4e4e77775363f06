"""Camera files of one's own calibrated RGB-D cameras (OpenCV's conventions), read into rigs."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from mvpose_jax import geometry
from mvpose_jax.data.mvor import CAM_FACTOR

__all__ = ["CameraSpec", "read_camera_file", "rig_from_specs"]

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
        import yaml  # not a declared dependency (flax and ml_collections bring it): YAML only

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
    """Reads a camera file (JSON, or YAML with the same keys; the format: docs/data.md).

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
