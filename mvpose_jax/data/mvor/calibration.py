"""MVOR's calibration objects (``cameras_info``, ``camParams``) to and from rigs."""

from __future__ import annotations

import numpy as np

from mvpose_jax.data.mvor.schema import required_key
from mvpose_jax.geometry import Rig, make_camera, make_rig

__all__ = ["camparams_from_rig", "parse_calibrations", "rig_from_camparams", "rigs_equal"]


def _matrix(value, where: str) -> np.ndarray:
    arr = np.asarray(value, np.float64)
    if arr.size != 16:
        raise ValueError(
            f"{where}: expected a 4x4 matrix (16 values, row-major), got {arr.size} values"
        )
    arr = arr.reshape(4, 4)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{where}: matrix has non-finite entries: {arr.tolist()}")
    det = np.linalg.det(arr[:3, :3])
    if abs(det) < 1e-6 or not np.allclose(arr[3], [0, 0, 0, 1], atol=1e-6):
        raise ValueError(
            f"{where}: transform is not invertible (det of the 3x3 part {det:.3g}, "
            f"last row {arr[3].tolist()}): {arr.tolist()}"
        )
    return arr


def rig_from_camparams(cam_params: dict, *, where: str = "camParams") -> Rig:
    """Builds a :class:`Rig` from MVOR's ``cameras_info.camParams`` object.

    Args:
      cam_params: dict with ``intrinsics`` (V entries), ``extrinsics`` (V 4x4 row-major
        camera-v → camera-1 transforms) and ``firstCamToRoomRef`` (4x4 camera-1 → room).
      where: text naming the object in error messages (file and key).

    Returns:
      A rig whose world frame is the room frame: ``cam_from_world_v =
      inv(firstCamToRoomRef @ extrinsics[v])``, ``world_from_ref = firstCamToRoomRef @
      extrinsics[0]``.

    Raises:
      ValueError: naming the key when something is missing, has the wrong length, is not
        finite or is not an invertible transform.
    """
    intr = required_key(cam_params, "intrinsics", where)
    extr = required_key(cam_params, "extrinsics", where)
    room = _matrix(
        required_key(cam_params, "firstCamToRoomRef", where), f"{where}.firstCamToRoomRef"
    )
    if not isinstance(intr, list) or not isinstance(extr, list) or not intr:
        raise ValueError(f"{where}: intrinsics and extrinsics must be non-empty lists")
    if len(intr) != len(extr):
        raise ValueError(f"{where}: {len(intr)} intrinsics but {len(extr)} extrinsics")
    cameras = []
    world_from_cam = []
    for v, (k, e) in enumerate(zip(intr, extr)):
        w = f"{where}.intrinsics[{v}]"
        focal = np.asarray(required_key(k, "focallength", w), np.float64).reshape(-1)
        principal = np.asarray(required_key(k, "principalpoint", w), np.float64).reshape(-1)
        dist = np.asarray(k.get("distortion", np.zeros(5)), np.float64).reshape(-1)
        size = np.asarray(required_key(k, "imagesize", w)).reshape(-1)
        if focal.shape != (2,) or principal.shape != (2,) or size.shape != (2,):
            raise ValueError(
                f"{w}: focallength, principalpoint and imagesize need 2 values each, "
                f"got {focal.tolist()}, {principal.tolist()}, {size.tolist()}"
            )
        if dist.shape != (5,):
            raise ValueError(f"{w}.distortion: expected 5 coefficients, got {dist.tolist()}")
        if float(k.get("skew_value", 0) or 0) != 0:
            raise ValueError(f"{w}.skew_value: non-zero skew {k['skew_value']} is not supported")
        T = room @ _matrix(e, f"{where}.extrinsics[{v}]")
        world_from_cam.append(T)
        try:
            cameras.append(
                make_camera(
                    focal,
                    principal,
                    np.linalg.inv(T),
                    dist=dist,
                    width=int(size[0]),
                    height=int(size[1]),
                )
            )
        except ValueError as err:
            raise ValueError(f"{w}: {err}") from None
    try:
        return make_rig(cameras, world_from_ref=world_from_cam[0])
    except ValueError as err:
        raise ValueError(f"{where}: {err}") from None


def camparams_from_rig(rig: Rig) -> dict:
    """MVOR's ``camParams`` object for a rig (the inverse of :func:`rig_from_camparams`).

    MVOR's 3D ground truth lives in camera 1's frame, so the rig's reference frame must be
    its first camera: ``world_from_ref == world_from_cam_0``.

    Raises:
      ValueError: when the rig's reference frame is not its first camera's frame.
    """
    cams = rig.cameras
    cam_from_world = np.asarray(cams.cam_from_world, np.float64)
    world_from_cam = np.linalg.inv(cam_from_world)
    world_from_ref = np.asarray(rig.world_from_ref, np.float64)
    d = world_from_ref - world_from_cam[0]
    if np.abs(d[:3, :3]).max() > 1e-4 or np.abs(d[:3, 3]).max() > 0.1:
        raise ValueError(
            "camparams_from_rig: MVOR stores 3D in camera 1's frame, but this rig's "
            "world_from_ref differs from its first camera's world_from_cam"
        )
    ref_from_world = np.linalg.inv(world_from_ref)
    intrinsics, extrinsics = [], []
    for v in range(rig.num_views):
        intrinsics.append(
            {
                "focallength": np.asarray(cams.focal[v], np.float64).tolist(),
                "principalpoint": np.asarray(cams.principal[v], np.float64).tolist(),
                "distortion": np.asarray(cams.dist[v], np.float64).tolist(),
                "imagesize": [int(cams.width), int(cams.height)],
                "skew_value": 0,
            }
        )
        E = np.eye(4) if v == 0 else ref_from_world @ world_from_cam[v]
        E[3] = (0.0, 0.0, 0.0, 1.0)
        extrinsics.append(E.reshape(-1).tolist())
    return {
        "intrinsics": intrinsics,
        "extrinsics": extrinsics,
        "firstCamToRoomRef": world_from_ref.reshape(-1).tolist(),
    }


def rigs_equal(a: Rig, b: Rig) -> bool:
    """Whether two rigs hold the same cameras (up to float32 round-off)."""
    if a.num_views != b.num_views or a.image_size != b.image_size:
        return False
    pairs = [
        (a.cameras.focal, b.cameras.focal),
        (a.cameras.principal, b.cameras.principal),
        (a.cameras.dist, b.cameras.dist),
        (a.cameras.cam_from_world, b.cameras.cam_from_world),
        (a.world_from_ref, b.world_from_ref),
    ]
    return all(np.allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-4) for x, y in pairs)


def parse_calibrations(data: dict, source: str) -> list[tuple[set[int] | None, str, dict]]:
    """[(days or None for all days, where, camParams)] from ``cameras_info``.

    One calibration for every day (``{"camParams": {...}}``), or a list of per-day entries
    with ``day_ids``, ``day_id`` or ``date_identifier`` (a calibration named by date applies
    to the days recorded on or after that date, the latest such one winning; the days' dates
    come from ``dataset_info.datasetid_2_num``).
    """
    info = required_key(data, "cameras_info", source)
    entries: list
    if isinstance(info, dict) and info.get("camParams", {}) is None:
        return []  # a file with no frames has no calibration
    if isinstance(info, dict) and isinstance(info.get("camParams"), dict):
        return [(None, f"{source}: cameras_info.camParams", info["camParams"])]
    if isinstance(info, dict) and isinstance(info.get("camParams"), list):
        entries, base = info["camParams"], "cameras_info.camParams"
    elif isinstance(info, list):
        entries, base = info, "cameras_info"
    else:
        raise ValueError(
            f"{source}: cameras_info must hold a 'camParams' object or a list of "
            f"per-day calibrations"
        )
    if not entries:
        raise ValueError(f"{source}: {base} is an empty list")
    # Recording dates of the days, for calibrations named by date.
    day_dates: dict[int, str] = {}
    for stamp, num in data.get("dataset_info", {}).get("datasetid_2_num", {}).items():
        day_dates[int(num)] = str(stamp)[:8]
    dated = []
    out = []
    for i, e in enumerate(entries):
        where = f"{source}: {base}[{i}]"
        params = e.get("camParams", e) if isinstance(e, dict) else None
        if not isinstance(params, dict):
            raise ValueError(f"{where}: expected an object with camParams")
        if "day_ids" in e or "day_id" in e:
            days = e.get("day_ids", [e.get("day_id")])
            out.append(({int(d) for d in days}, f"{where}.camParams", params))
        elif "date_identifier" in e:
            dated.append((str(e["date_identifier"])[:8], f"{where}.camParams", params))
        else:
            raise ValueError(
                f"{where}: a per-day calibration needs 'day_ids', 'day_id' or 'date_identifier'"
            )
    if dated:
        if not day_dates:
            raise ValueError(
                f"{source}: calibrations named by date_identifier need "
                f"dataset_info.datasetid_2_num to know each day's date"
            )
        dated.sort(key=lambda t: t[0])
        for day, date in sorted(day_dates.items()):
            chosen = [t for t in dated if t[0] <= date]
            if chosen:
                out.append(({day}, chosen[-1][1], chosen[-1][2]))
    return out
