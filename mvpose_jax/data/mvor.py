"""Reading and writing datasets in the layout of MVOR (CAMMA's multi-view RGB-D OR dataset).

Layout on disk (relative to a dataset root)::

    annotations/<name>.json          the annotation file (COCO style plus MVOR's keys)
    dayN/camM/color/NNNNNN.png       8-bit RGB, 640x480 in MVOR
    dayN/camM/depth/NNNNNN.png       16-bit depth in millimetres, 0 = no reading,
                                     registered to the colour image

Annotation file keys used here (format of MVOR's ``camma_mvor_2018.json``):

* ``images``: ``id`` (``day * 10**10 + cam * 10**7 + index``), ``file_name``, ``width``,
  ``height``, ``cam_id`` (1-based), ``day_id`` (1-based).
* ``multiview_images``: one entry per synchronised frame; ``id`` is the V image ids of
  cameras 1..V joined by ``"_"``.
* ``annotations``: 2D boxes and keypoints (COCO style): ``image_id``, ``person_id``,
  ``person_role``, ``keypoints`` = 10 x (x, y, v), ``bbox`` [x, y, w, h], ``only_bbox``.
* ``annotations3D``: ``image_ids`` (the multi-view id), ``person_id``, ``keypoints3D`` =
  12 x (X, Y, Z, v) in millimetres in camera 1's frame. Only the first 10 points are joints;
  joints with coordinates (0, 0, 0) are missing (visibility 0).
* ``cameras_info``: calibration. ``camParams.intrinsics[v]`` (``focallength``,
  ``principalpoint``, 5 ``distortion`` coefficients, ``imagesize`` = [W, H]),
  ``camParams.extrinsics[v]`` = 4x4 row-major camera-v → camera-1 transform and
  ``camParams.firstCamToRoomRef`` = 4x4 camera-1 → room transform. Hence
  ``world_from_cam_v = firstCamToRoomRef @ extrinsics[v]`` and
  ``world_from_ref = firstCamToRoomRef @ extrinsics[0]``.

  MVOR ships one calibration for all four days (``{"camParams": {...},
  "date_identifier": "YYYYMMDD"}``). Files with one calibration per day are read too:
  ``cameras_info`` (or its ``camParams``) may be a list of ``{"camParams": {...}}`` entries,
  each with ``day_ids`` (list), ``day_id`` or ``date_identifier``; a calibration named by
  date applies to the days recorded on or after that date (the latest such calibration
  wins), recording dates coming from ``dataset_info.datasetid_2_num``. The writer emits the
  single form when every day shares one calibration, else the list form with ``day_ids``.

Reading is lazy: the annotation file is parsed (and checked) at load time, the PNGs of a
frame only when that frame is requested. An image root is checked at load time too: the
``dayN/camM/{color,depth}`` folders the images name must exist under it and hold some of
their files (a root one folder too deep or too shallow is refused, naming the folder looked
for), without reading any image.
"""

from __future__ import annotations

import copy
import json
import os
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

import cv2
import numpy as np

from mvpose_jax.data.types import (
    ImageInfo,
    MultiViewFrame,
    Person2D,
    Person3D,
    depth_file_name,
)
from mvpose_jax.geometry import Rig, make_camera, make_rig
from mvpose_jax.skeleton import DRAW_EDGES, JOINT_NAMES, NUM_JOINTS

DAY_FACTOR = 10**10
CAM_FACTOR = 10**7
#: number of 3D points per MVOR ``keypoints3D`` entry (10 joints + 2 extra points).
MVOR_NUM_POINTS3D = 12

__all__ = [
    "MVORDataset",
    "MVORWriter",
    "camparams_from_rig",
    "image_id_of",
    "load_mvor",
    "multiview_id",
    "parse_image_id",
    "read_color",
    "read_depth",
    "rig_from_camparams",
]


# ----------------------------------------------------------------------------- ids


def image_id_of(day: int, cam: int, index: int) -> int:
    """MVOR image id of frame ``index`` of camera ``cam`` (1-based) on day ``day``."""
    if not (day >= 1 and 1 <= cam < DAY_FACTOR // CAM_FACTOR and 0 <= index < CAM_FACTOR):
        raise ValueError(f"image_id_of: bad (day, cam, index) = ({day}, {cam}, {index})")
    return int(day) * DAY_FACTOR + int(cam) * CAM_FACTOR + int(index)


def parse_image_id(image_id: int) -> tuple[int, int, int]:
    """(day, cam, index) of an MVOR image id (e.g. 20010000228 → (2, 1, 228))."""
    image_id = int(image_id)
    if image_id < DAY_FACTOR:
        raise ValueError(
            f"image id {image_id} does not follow MVOR's day*10^10 + cam*10^7 + index pattern"
        )
    return image_id // DAY_FACTOR, (image_id % DAY_FACTOR) // CAM_FACTOR, image_id % CAM_FACTOR


def multiview_id(image_ids: Iterable[int]) -> str:
    """The multi-view frame id: the image ids of cameras 1..V joined by ``"_"``."""
    return "_".join(str(int(i)) for i in image_ids)


# ----------------------------------------------------------------------------- cameras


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


def _key(d: dict, key: str, where: str):
    if not isinstance(d, dict):
        raise ValueError(f"{where}: expected a JSON object, got {type(d).__name__}")
    if key not in d:
        raise ValueError(f"{where}: missing key '{key}'")
    return d[key]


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
    intr = _key(cam_params, "intrinsics", where)
    extr = _key(cam_params, "extrinsics", where)
    room = _matrix(_key(cam_params, "firstCamToRoomRef", where), f"{where}.firstCamToRoomRef")
    if not isinstance(intr, list) or not isinstance(extr, list) or not intr:
        raise ValueError(f"{where}: intrinsics and extrinsics must be non-empty lists")
    if len(intr) != len(extr):
        raise ValueError(f"{where}: {len(intr)} intrinsics but {len(extr)} extrinsics")
    cameras = []
    world_from_cam = []
    for v, (k, e) in enumerate(zip(intr, extr)):
        w = f"{where}.intrinsics[{v}]"
        focal = np.asarray(_key(k, "focallength", w), np.float64).reshape(-1)
        principal = np.asarray(_key(k, "principalpoint", w), np.float64).reshape(-1)
        dist = np.asarray(k.get("distortion", np.zeros(5)), np.float64).reshape(-1)
        size = np.asarray(_key(k, "imagesize", w)).reshape(-1)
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


def _rigs_equal(a: Rig, b: Rig) -> bool:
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


# ----------------------------------------------------------------------------- images


def _read_png(path, kind: str, dtype, channels: int, expected: str) -> np.ndarray:
    """Reads a PNG unchanged and checks its dtype and channel count (1 = a 2-D image)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"MVOR {kind} image not found: {path}")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"cannot decode {kind} image {path}")
    ok_shape = img.ndim == 2 if channels == 1 else (img.ndim == 3 and img.shape[2] == channels)
    if img.dtype != dtype or not ok_shape:
        raise ValueError(
            f"{kind} image {path}: expected {expected}, got dtype {img.dtype} shape {img.shape}"
        )
    return img


def read_color(path: str | os.PathLike) -> np.ndarray:
    """Reads an 8-bit colour PNG as (H, W, 3) uint8 RGB.

    Raises:
      FileNotFoundError: naming the file when it does not exist.
      ValueError: naming the file when it cannot be decoded or is not 8-bit 3-channel.
    """
    img = _read_png(path, "colour", np.uint8, 3, "8-bit 3-channel")
    return np.ascontiguousarray(img[..., ::-1])


def read_depth(path: str | os.PathLike) -> np.ndarray:
    """Reads a 16-bit depth PNG as (H, W) uint16 millimetres (0 = no reading).

    Raises:
      FileNotFoundError: naming the file when it does not exist.
      ValueError: naming the file when it cannot be decoded or is not 16-bit 1-channel.
    """
    return _read_png(path, "depth", np.uint16, 1, "16-bit single-channel")


def _png_atomic(path: Path, image: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.png")
    if not cv2.imwrite(str(tmp), image):
        raise OSError(f"cannot write image {path}")
    os.replace(tmp, path)


def _json_atomic(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


# ----------------------------------------------------------------------------- parsing


def _parse_calibrations(data: dict, source: str) -> list[tuple[set[int] | None, str, dict]]:
    """[(days or None for all days, where, camParams)] from ``cameras_info``."""
    info = _key(data, "cameras_info", source)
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


class MVORDataset:
    """An MVOR-layout dataset: parsed annotations, lazily loaded images.

    Attributes:
      json: the raw annotation dict.
      root: the image root (folder holding ``dayN/``), or None (frames then carry no images).
      source: the annotation file path (or "<memory>"), used in error messages.
      frame_ids: multi-view frame ids in file order.
      images: image id → :class:`ImageInfo`.
    """

    def __init__(
        self,
        data: dict,
        *,
        root: str | os.PathLike | None = None,
        source: str = "<memory>",
        check_root: bool = True,
    ):
        """
        Args:
          data: the parsed annotation file.
          root: the image root, or None.
          source: the file's name in error messages.
          check_root: with a ``root``, check the image layout now (:meth:`check_root`).

        Raises:
          ValueError: naming the file and key for malformed content, and (``check_root``)
            naming the folder looked for when ``root`` does not hold the images' layout.
        """
        self.json = data
        self.root = None if root is None else Path(root)
        self.source = str(source)
        src = self.source
        if not isinstance(data, dict):
            raise ValueError(f"{src}: the annotation file must hold a JSON object")
        for key in ("images", "multiview_images", "annotations", "annotations3D", "cameras_info"):
            if key not in data:
                raise ValueError(f"{src}: missing key '{key}' (not an MVOR annotation file?)")
        self.images: dict[int, ImageInfo] = {}
        for i, e in enumerate(_key(data, "images", src)):
            info = self._parse_image(e, f"{src}: images[{i}]")
            if info.id in self.images:
                raise ValueError(f"{src}: images[{i}]: duplicate image id {info.id}")
            self.images[info.id] = info
        self._frames: dict[str, tuple[int, ...]] = {}
        self._frame_of_image: dict[int, str] = {}
        for i, e in enumerate(_key(data, "multiview_images", src)):
            where = f"{src}: multiview_images[{i}]"
            fid = str(_key(e, "id", where))
            for sub in e.get("images", []):
                info = self._parse_image(sub, f"{where}.images")
                self.images.setdefault(info.id, info)
            try:
                ids = [int(s) for s in fid.split("_")]
            except ValueError:
                raise ValueError(f"{where}: id {fid!r} is not image ids joined by '_'") from None
            for iid in ids:
                if iid not in self.images:
                    raise ValueError(f"{where}: image id {iid} of frame {fid} is not in 'images'")
            ids.sort(key=lambda iid: self.images[iid].cam_id)
            cams = [self.images[iid].cam_id for iid in ids]
            if cams != list(range(1, len(ids) + 1)):
                raise ValueError(f"{where}: frame {fid} has cameras {cams}, expected 1..{len(ids)}")
            days = {self.images[iid].day_id for iid in ids}
            if len(days) != 1:
                raise ValueError(f"{where}: frame {fid} mixes days {sorted(days)}")
            if fid in self._frames:
                raise ValueError(f"{where}: duplicate frame id {fid}")
            self._frames[fid] = tuple(ids)
            for iid in ids:
                self._frame_of_image[iid] = fid
        self.frame_ids: list[str] = list(self._frames)

        self._persons2d: dict[int, list[Person2D]] = {iid: [] for iid in self.images}
        for i, e in enumerate(_key(data, "annotations", src)):
            p = self._parse_person2d(e, f"{src}: annotations[{i}]")
            self._persons2d[p.image_id].append(p)
        self._persons3d: dict[str, list[Person3D]] = {fid: [] for fid in self._frames}
        for i, e in enumerate(_key(data, "annotations3D", src)):
            p = self._parse_person3d(e, f"{src}: annotations3D[{i}]")
            self._persons3d[p.frame_id].append(p)

        self._calibrations = _parse_calibrations(data, src)
        self._rigs: dict[int, Rig] = {}
        for day in self.days:  # checks every calibration in use now, not at first access
            self.rig_for(self._first_frame_of_day(day))
        if self.root is not None and check_root:
            self.check_root()

    # -- parsing helpers
    @staticmethod
    def _parse_image(e: dict, where: str) -> ImageInfo:
        try:
            info = ImageInfo(
                id=int(_key(e, "id", where)),
                file_name=str(_key(e, "file_name", where)),
                width=int(_key(e, "width", where)),
                height=int(_key(e, "height", where)),
                cam_id=int(_key(e, "cam_id", where)),
                day_id=int(_key(e, "day_id", where)),
                date_captured=str(e.get("date_captured", "")),
            )
        except (TypeError, ValueError) as err:
            raise ValueError(f"{where}: {err}") from None
        if info.width <= 0 or info.height <= 0:
            raise ValueError(f"{where}: bad image size {info.width}x{info.height}")
        return info

    def _parse_person2d(self, e: dict, where: str) -> Person2D:
        iid = int(_key(e, "image_id", where))
        if iid not in self.images:
            raise ValueError(f"{where}: image_id {iid} is not in 'images'")
        only_bbox = bool(e.get("only_bbox", 0))
        if only_bbox and not e.get("keypoints"):  # box-only entries may omit keypoints
            kp = np.zeros(NUM_JOINTS * 3)
        else:
            kp = np.asarray(_key(e, "keypoints", where), np.float64).reshape(-1)
        if kp.size != NUM_JOINTS * 3:
            raise ValueError(
                f"{where}: 'keypoints' must have {NUM_JOINTS * 3} values "
                f"({NUM_JOINTS} x (x, y, v)), got {kp.size}"
            )
        bbox = np.asarray(_key(e, "bbox", where), np.float64).reshape(-1)
        if bbox.size != 4:
            raise ValueError(f"{where}: 'bbox' must have 4 values [x, y, w, h], got {bbox.size}")
        if not (np.all(np.isfinite(kp)) and np.all(np.isfinite(bbox))):
            raise ValueError(f"{where}: non-finite keypoints or bbox")
        return Person2D(
            image_id=iid,
            person_id=int(e.get("person_id", -1)),
            role=str(e.get("person_role", "clinician")),
            keypoints=kp,
            bbox=bbox,
            only_bbox=only_bbox,
            annotation_id=int(e.get("id", -1)),
            face_blurred=bool(e.get("face_blurred", 0)),
        )

    def _parse_person3d(self, e: dict, where: str) -> Person3D:
        fid = str(_key(e, "image_ids", where))
        if fid not in self._frames:
            raise ValueError(f"{where}: image_ids {fid!r} is not a frame of 'multiview_images'")
        kp = np.asarray(_key(e, "keypoints3D", where), np.float64).reshape(-1)
        if kp.size % 4 or kp.size // 4 < NUM_JOINTS:
            raise ValueError(
                f"{where}: 'keypoints3D' must have 4 values (X, Y, Z, v) per point "
                f"and at least {NUM_JOINTS} points ({MVOR_NUM_POINTS3D} in MVOR), "
                f"got {kp.size} values"
            )
        if not np.all(np.isfinite(kp)):
            raise ValueError(f"{where}: non-finite keypoints3D")
        pts = kp.reshape(-1, 4)
        joints = pts[:NUM_JOINTS, :3]
        missing = np.all(joints == 0, axis=1) | (pts[:NUM_JOINTS, 3] <= 0)
        vis = np.where(missing, 0, np.clip(pts[:NUM_JOINTS, 3], 0, 2)).astype(np.int32)
        pid = int(_key(e, "person_id", where))
        role = e.get("person_role")
        if role is None:
            role = "clinician"
            for iid in self._frames[fid]:
                match = [p.role for p in self._persons2d[iid] if p.person_id == pid >= 0]
                if match:
                    role = match[0]
                    break
        return Person3D(
            frame_id=fid,
            person_id=pid,
            keypoints=joints,
            visibility=vis,
            role=str(role),
            extra_keypoints=pts[NUM_JOINTS:],
            ref_camera=int(e.get("ref_camera", 0)),
            annotation_id=str(e.get("id", "")),
        )

    def _first_frame_of_day(self, day: int) -> str:
        return next(fid for fid in self.frame_ids if self.day_of(fid) == day)

    def _calibration_for_day(self, day: int) -> tuple[str, dict]:
        for days, where, params in self._calibrations:
            if days is None or day in days:
                return where, params
        raise ValueError(f"{self.source}: cameras_info has no calibration for day {day}")

    # -- public API
    def __len__(self) -> int:
        return len(self.frame_ids)

    def __getitem__(self, index: int) -> MultiViewFrame:
        if not isinstance(index, (int, np.integer)):
            raise TypeError(
                f"MVORDataset index must be an int, got {type(index).__name__}; "
                f"use .frame(frame_id) for ids"
            )
        return self.frame(self.frame_ids[index])

    def __iter__(self) -> Iterator[MultiViewFrame]:
        for fid in self.frame_ids:
            yield self.frame(fid)

    @property
    def days(self) -> list[int]:
        """Sorted recording days present among the frames."""
        return sorted({self.day_of(fid) for fid in self.frame_ids})

    def day_of(self, frame_id: str) -> int:
        return self.images[self.image_ids_of(frame_id)[0]].day_id

    def image_ids_of(self, frame_id: str) -> tuple[int, ...]:
        """The V image ids of a frame, in camera order."""
        if frame_id not in self._frames:
            raise KeyError(f"{self.source}: no frame {frame_id!r}")
        return self._frames[frame_id]

    def frame_of_image(self, image_id: int) -> str | None:
        """The multi-view id of the frame holding an image (None for an image in no frame)."""
        return self._frame_of_image.get(int(image_id))

    def persons2d(self, image_id: int) -> list[Person2D]:
        """The 2D annotations of an image, in file order (copies: editing them leaves the
        dataset as it is)."""
        if int(image_id) not in self._persons2d:
            raise KeyError(f"{self.source}: no image {image_id}")
        return copy.deepcopy(self._persons2d[int(image_id)])

    def persons3d(self, frame_id: str) -> list[Person3D]:
        """The 3D annotations of a frame (camera-1 frame, mm), in file order (copies)."""
        self.image_ids_of(frame_id)
        return copy.deepcopy(self._persons3d[frame_id])

    def rig_for(self, frame_id: str) -> Rig:
        """The calibrated rig of a frame (the calibration of its day)."""
        day = self.day_of(frame_id)
        if day not in self._rigs:
            where, params = self._calibration_for_day(day)
            self._rigs[day] = rig_from_camparams(params, where=where)
        return self._rigs[day]

    def color_path(self, image_id: int) -> Path:
        return self._root_required() / self.images[int(image_id)].file_name

    def depth_path(self, image_id: int) -> Path:
        return self._root_required() / self.images[int(image_id)].depth_file_name

    def load_color(self, image_id: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of one image (needs ``root``)."""
        img = read_color(self.color_path(image_id))
        self._check_size(image_id, img, self.color_path(image_id))
        return img

    def load_depth(self, image_id: int) -> np.ndarray:
        """(H, W) uint16 depth in mm of one image (needs ``root``)."""
        img = read_depth(self.depth_path(image_id))
        self._check_size(image_id, img, self.depth_path(image_id))
        return img

    def frame(self, frame_id: str, *, load_images: bool | None = None) -> MultiViewFrame:
        """One multi-view frame.

        Args:
          frame_id: the multi-view id.
          load_images: read the colour and depth PNGs; defaults to whether ``root`` is set.

        Raises:
          FileNotFoundError: naming the file when an image is missing.
        """
        ids = self.image_ids_of(frame_id)
        load = self.root is not None if load_images is None else load_images
        color = depth = None
        if load:
            color = np.stack([self.load_color(i) for i in ids])
            depth = np.stack([self.load_depth(i) for i in ids])
        return MultiViewFrame(
            frame_id=frame_id,
            image_ids=ids,
            day=self.day_of(frame_id),
            rig=self.rig_for(frame_id),
            color=color,
            depth=depth,
            persons2d=[self.persons2d(i) for i in ids],
            persons3d=self.persons3d(frame_id),
            images=[self.images[i] for i in ids],
        )

    def split(self, days: int | Iterable[int]) -> MVORDataset:
        """The frames recorded on ``days`` (same root), as a new dataset whose ``json`` holds
        only their images and annotations."""
        days = {int(days)} if isinstance(days, (int, np.integer)) else {int(d) for d in days}
        unknown = days - set(self.days)
        if unknown:
            raise ValueError(
                f"{self.source}: split asks for days {sorted(unknown)} but the "
                f"dataset has days {self.days}"
            )
        fids = {fid for fid in self.frame_ids if self.day_of(fid) in days}
        return self._restricted(fids, f"{self.source}[days {sorted(days)}]")

    def subset(self, frame_ids: Iterable[str]) -> MVORDataset:
        """The given frames (same root), as a new dataset whose ``json`` holds only their
        images and annotations.

        Raises:
          KeyError: for a frame id the dataset does not have.
        """
        fids = {str(f) for f in frame_ids}
        for fid in sorted(fids):
            self.image_ids_of(fid)  # raises KeyError naming an unknown frame
        return self._restricted(fids, f"{self.source}[{len(fids)} frames]")

    def _restricted(self, fids: set, source: str) -> MVORDataset:
        iids = {i for fid in fids for i in self._frames[fid]}
        d = dict(self.json)
        d["images"] = [e for e in self.json["images"] if int(e["id"]) in iids]
        d["multiview_images"] = [e for e in self.json["multiview_images"] if str(e["id"]) in fids]
        d["annotations"] = [e for e in self.json["annotations"] if int(e["image_id"]) in iids]
        d["annotations3D"] = [e for e in self.json["annotations3D"] if str(e["image_ids"]) in fids]
        return MVORDataset(d, root=self.root, source=source, check_root=False)

    def check_root(self) -> None:
        """Checks that ``root`` holds the folders (and some of the files) the images name.

        For every folder the colour images live in (``dayN/camM/color`` in MVOR) the folder
        and its ``depth`` twin must exist under ``root`` and hold at least one of the images
        the annotations name there. No image is read, and a folder is listed only as far as
        its first named file, so opening a dataset stays cheap; single missing images are
        reported when their frame is loaded.

        Raises:
          ValueError: naming the folder looked for (and, when the layout sits one level
            above or below ``root``, the root that holds it).
        """
        root = self._root_required()
        if not root.is_dir():
            raise ValueError(f"{self.source}: image root {root} is not a folder")
        groups: dict[tuple[str, str], list[str]] = {}
        for info in self.images.values():
            color = Path(info.file_name)
            depth = Path(info.depth_file_name)
            groups.setdefault((str(color.parent), str(depth.parent)), []).append(info.file_name)
        for (color_dir, depth_dir), names in sorted(groups.items()):
            for kind, folder, files in (
                ("colour", color_dir, names),
                ("depth", depth_dir, [depth_file_name(n) for n in names]),
            ):
                path = root / folder
                if not path.is_dir():
                    raise ValueError(
                        f"{self.source}: the image root {root} does not hold the images' "
                        f"layout: {kind} folder {path} not found (from file_name "
                        f"{names[0]!r}); root must be the folder holding "
                        f"{Path(folder).parts[0]}/{self._root_hint(root, folder)}"
                    )
                if not any((root / f).is_file() for f in files):
                    raise ValueError(
                        f"{self.source}: {kind} folder {path} holds none of the "
                        f"{len(files)} images the annotations name there (e.g. "
                        f"{Path(files[0]).name})"
                    )

    @staticmethod
    def _root_hint(root: Path, folder: str) -> str:
        """'; found under X: pass root=X' when ``folder`` sits under a parent or a child of
        ``root`` (a root one level off), else ''."""
        candidates = [root.parent]
        try:
            candidates += sorted(p for p in root.iterdir() if p.is_dir())[:100]
        except OSError:
            pass
        for cand in candidates:
            if cand != root and (cand / folder).is_dir():
                return f"; it is under {cand}: pass root={cand}"
        return ""

    def _root_required(self) -> Path:
        if self.root is None:
            raise ValueError(f"{self.source}: no image root given; pass root= to load_mvor")
        return self.root

    def _check_size(self, image_id: int, img: np.ndarray, path: Path) -> None:
        info = self.images[int(image_id)]
        if img.shape[:2] != (info.height, info.width):
            raise ValueError(
                f"image {path}: size {img.shape[1]}x{img.shape[0]} differs from the "
                f"annotation's {info.width}x{info.height}"
            )

    def __repr__(self) -> str:
        return (
            f"MVORDataset({self.source!r}, frames={len(self)}, days={self.days}, "
            f"root={str(self.root) if self.root else None!r})"
        )


def load_mvor(
    annotations_path: str | os.PathLike,
    root: str | os.PathLike | None = None,
    *,
    check_root: bool = True,
) -> MVORDataset:
    """Loads an MVOR annotation file.

    Args:
      annotations_path: the JSON file (e.g. ``camma_mvor_2018.json``).
      root: the folder holding ``day1/ ... dayN/``; when given, frames carry their colour and
        depth images (read lazily, frame by frame), else ``color`` and ``depth`` are None.
      check_root: with a ``root``, refuse it now unless it holds the folders the images
        name (:meth:`MVORDataset.check_root`; no image is read).

    Raises:
      FileNotFoundError: when the file does not exist.
      ValueError: naming the file and key for malformed content, or naming the folder
        looked for when ``root`` does not hold the images' layout (e.g. a root one folder
        too deep).
    """
    path = Path(annotations_path)
    if not path.is_file():
        raise FileNotFoundError(f"MVOR annotation file not found: {path}")
    try:
        with open(path) as f:
            data = json.load(f)
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    return MVORDataset(data, root=root, source=str(path), check_root=check_root)


# ----------------------------------------------------------------------------- writing


def _categories() -> list[dict]:
    return [
        {
            "supercategory": "person",
            "id": "1",
            "name": "person",
            "keypoints": list(JOINT_NAMES),
            "skeleton": [[a + 1, b + 1] for a, b in DRAW_EDGES],
        }
    ]


class MVORWriter:
    """Writes frames as an MVOR-layout dataset: PNGs now, the annotation JSON on close.

    Frames with images get ``dayN/camM/color/NNNNNN.png`` (8-bit RGB) and
    ``dayN/camM/depth/NNNNNN.png`` (16-bit mm); frames whose ``color``/``depth`` are None
    write annotations only. Image ids must follow MVOR's ``day*10^10 + cam*10^7 + index``.
    Every file is written atomically (temporary file + ``os.replace``); the JSON holds the
    frames added so far after every :meth:`flush` (also called on :meth:`close` and when a
    ``with`` block ends, even by an exception), so a crash loses nothing already flushed.

    Example::

        with MVORWriter(out_dir) as w:
            for frame in frames:
                w.add(frame)
        ds = load_mvor(out_dir / "annotations/mvor.json", root=out_dir)
    """

    def __init__(
        self,
        out_dir: str | os.PathLike,
        *,
        annotation_file: str = "annotations/mvor.json",
        info: dict | None = None,
        dataset_info: dict | None = None,
        flush_every: int = 0,
    ):
        """
        Args:
          out_dir: dataset root to create.
          annotation_file: path of the JSON relative to ``out_dir``.
          info: the JSON's ``info`` object.
          dataset_info: the JSON's ``dataset_info`` object (MVOR's camera/day mappings).
          flush_every: also rewrite the JSON every this many frames (0: only on close).
        """
        self.out_dir = Path(out_dir)
        self.annotation_path = self.out_dir / annotation_file
        self.info = info or {
            "description": "MVOR-layout dataset written by mvpose_jax",
            "version": "1.0",
        }
        self.dataset_info = dataset_info
        self.flush_every = int(flush_every)
        self._images: list[dict] = []
        self._multiview: list[dict] = []
        self._ann2d: list[dict] = []
        self._ann3d: list[dict] = []
        self._frame_ids: set[str] = set()
        self._rigs: dict[int, Rig] = {}
        self._next_id2d = 1
        self._next_id3d = 1
        self._used_id2d: set[int] = set()
        self._used_id3d: set[str] = set()
        self._closed = False

    def __enter__(self) -> MVORWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __len__(self) -> int:
        return len(self._multiview)

    def add(self, frame: MultiViewFrame) -> None:
        """Writes a frame's images and collects its annotations.

        Raises:
          ValueError: on a duplicate frame id, ids not following MVOR's pattern, images of
            the wrong shape or dtype, or a calibration differing from earlier frames of the
            same day.
        """
        if self._closed:
            raise ValueError("MVORWriter.add: writer is closed")
        fid = str(frame.frame_id)
        V = len(frame.image_ids)
        if fid != multiview_id(frame.image_ids):
            raise ValueError(
                f"frame {fid!r}: frame_id must be its image ids joined by '_' "
                f"({multiview_id(frame.image_ids)!r})"
            )
        if fid in self._frame_ids:
            raise ValueError(f"frame {fid!r} was already added")
        if frame.rig.num_views != V:
            raise ValueError(
                f"frame {fid}: {V} image ids but the rig has {frame.rig.num_views} cameras"
            )
        H, W = frame.rig.image_size
        for v, iid in enumerate(frame.image_ids):
            day, cam, _ = parse_image_id(iid)
            if day != frame.day or cam != v + 1:
                raise ValueError(
                    f"frame {fid}: image id {iid} decodes to day {day} camera {cam}, "
                    f"expected day {frame.day} camera {v + 1}"
                )
        if (frame.color is None) != (frame.depth is None):
            raise ValueError(f"frame {fid}: give both color and depth, or neither")
        if frame.color is not None:
            color, depth = np.asarray(frame.color), np.asarray(frame.depth)
            if color.shape != (V, H, W, 3) or color.dtype != np.uint8:
                raise ValueError(
                    f"frame {fid}: color must be ({V}, {H}, {W}, 3) uint8, got "
                    f"{color.shape} {color.dtype}"
                )
            if depth.shape != (V, H, W) or depth.dtype != np.uint16:
                raise ValueError(
                    f"frame {fid}: depth must be ({V}, {H}, {W}) uint16 mm, got "
                    f"{depth.shape} {depth.dtype}"
                )
        if len(frame.persons2d) not in (0, V):
            raise ValueError(
                f"frame {fid}: persons2d must have one list per view ({V}), got "
                f"{len(frame.persons2d)}"
            )
        for p in frame.persons3d:
            if p.frame_id != fid:
                raise ValueError(f"frame {fid}: a Person3D carries frame_id {p.frame_id!r}")
        prev = self._rigs.get(frame.day)
        if prev is not None and not _rigs_equal(prev, frame.rig):
            raise ValueError(
                f"frame {fid}: its calibration differs from earlier frames of day "
                f"{frame.day} (MVOR stores one calibration per day at most)"
            )
        camparams_from_rig(frame.rig)  # checks the reference frame before anything is written

        infos = list(frame.images) if len(frame.images) == V else []
        entries = []
        for v, iid in enumerate(frame.image_ids):
            day, cam, index = parse_image_id(iid)
            if infos and infos[v].id != iid:
                raise ValueError(f"frame {fid}: images[{v}].id {infos[v].id} != image id {iid}")
            name = infos[v].file_name if infos else f"day{day}/cam{cam}/color/{index:06d}.png"
            depth_file_name(name)
            entries.append(
                {
                    "id": int(iid),
                    "file_name": name,
                    "width": int(W),
                    "height": int(H),
                    "cam_id": cam,
                    "day_id": day,
                    "date_captured": infos[v].date_captured if infos else "",
                }
            )
        if frame.color is not None:
            for v, e in enumerate(entries):
                _png_atomic(
                    self.out_dir / e["file_name"], np.ascontiguousarray(color[v][..., ::-1])
                )
                _png_atomic(self.out_dir / depth_file_name(e["file_name"]), depth[v])

        for v, people in enumerate(frame.persons2d):
            for p in people:
                if p.image_id != frame.image_ids[v]:
                    raise ValueError(
                        f"frame {fid}: a Person2D of view {v} carries image_id "
                        f"{p.image_id}, expected {frame.image_ids[v]}"
                    )
                self._ann2d.append(self._entry2d(p))
        for p in frame.persons3d:
            self._ann3d.append(self._entry3d(p))
        self._images.extend(entries)
        self._multiview.append({"id": fid, "images": entries})
        self._frame_ids.add(fid)
        self._rigs.setdefault(frame.day, frame.rig)
        if self.flush_every and len(self._multiview) % self.flush_every == 0:
            self.flush()

    def _entry2d(self, p: Person2D) -> dict:
        aid = int(p.annotation_id)
        if aid < 0 or aid in self._used_id2d:
            while self._next_id2d in self._used_id2d:
                self._next_id2d += 1
            aid = self._next_id2d
        self._used_id2d.add(aid)
        kp = [[float(x), float(y), int(round(v))] for x, y, v in p.keypoints]
        return {
            "id": aid,
            "image_id": int(p.image_id),
            "person_id": int(p.person_id),
            "person_role": p.role,
            "category_id": "1",
            "keypoints": [c for k in kp for c in k],
            "bbox": [float(b) for b in p.bbox],
            "only_bbox": int(p.only_bbox),
            "face_blurred": int(p.face_blurred),
        }

    def _entry3d(self, p: Person3D) -> dict:
        aid = str(p.annotation_id)
        if not aid or aid in self._used_id3d:
            while str(self._next_id3d) in self._used_id3d:
                self._next_id3d += 1
            aid = str(self._next_id3d)
        self._used_id3d.add(aid)
        pts = np.zeros((NUM_JOINTS, 4))
        valid = p.visibility > 0
        pts[valid, :3] = p.keypoints[valid]
        pts[valid, 3] = p.visibility[valid]
        extra = p.extra_keypoints
        if extra.shape[0] < MVOR_NUM_POINTS3D - NUM_JOINTS:
            extra = np.concatenate(
                [extra, np.zeros((MVOR_NUM_POINTS3D - NUM_JOINTS - extra.shape[0], 4))]
            )
        pts = np.concatenate([pts, extra])
        return {
            "id": aid,
            "image_ids": p.frame_id,
            "person_id": int(p.person_id),
            "person_role": p.role,
            "ref_camera": int(p.ref_camera),
            "keypoints3D": [float(c) for c in pts.reshape(-1)],
        }

    def _cameras_info(self) -> dict | list:
        days = sorted(self._rigs)
        if not days:
            return {"camParams": None}
        first = self._rigs[days[0]]
        if all(_rigs_equal(first, self._rigs[d]) for d in days):
            return {"camParams": camparams_from_rig(first)}
        groups: list[tuple[Rig, list[int]]] = []
        for d in days:
            for rig, ds in groups:
                if _rigs_equal(rig, self._rigs[d]):
                    ds.append(d)
                    break
            else:
                groups.append((self._rigs[d], [d]))
        return [{"camParams": camparams_from_rig(rig), "day_ids": ds} for rig, ds in groups]

    def to_json(self) -> dict:
        """The annotation dict of the frames added so far."""
        data = {
            "info": self.info,
            "categories": _categories(),
            "images": list(self._images),
            "multiview_images": list(self._multiview),
            "annotations": list(self._ann2d),
            "annotations3D": list(self._ann3d),
            "cameras_info": self._cameras_info(),
        }
        if self.dataset_info is not None:
            data["dataset_info"] = self.dataset_info
        return data

    def flush(self) -> Path:
        """Writes the annotation JSON of the frames added so far (atomically)."""
        _json_atomic(self.annotation_path, self.to_json())
        return self.annotation_path

    def close(self) -> Path:
        """Writes the annotation JSON and closes the writer; returns the JSON path."""
        if not self._closed:
            self.flush()
            self._closed = True
        return self.annotation_path
