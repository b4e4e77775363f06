"""Reading MVOR-layout datasets: parsed annotations, lazily loaded images."""

from __future__ import annotations

import copy
import json
import os
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from mvpose_jax.data.mvor.calibration import parse_calibrations, rig_from_camparams
from mvpose_jax.data.mvor.images import read_color, read_depth
from mvpose_jax.data.mvor.schema import MVOR_NUM_POINTS3D, required_key
from mvpose_jax.data.types import (
    ImageInfo,
    MultiViewFrame,
    Person2D,
    Person3D,
    depth_file_name,
)
from mvpose_jax.geometry import Rig
from mvpose_jax.skeleton import NUM_JOINTS

__all__ = ["MVORDataset", "load_mvor"]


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
        for i, e in enumerate(required_key(data, "images", src)):
            info = self._parse_image(e, f"{src}: images[{i}]")
            if info.id in self.images:
                raise ValueError(f"{src}: images[{i}]: duplicate image id {info.id}")
            self.images[info.id] = info
        self._frames: dict[str, tuple[int, ...]] = {}
        for i, e in enumerate(required_key(data, "multiview_images", src)):
            where = f"{src}: multiview_images[{i}]"
            fid = str(required_key(e, "id", where))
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
        self.frame_ids: list[str] = list(self._frames)

        self._persons2d: dict[int, list[Person2D]] = {iid: [] for iid in self.images}
        for i, e in enumerate(required_key(data, "annotations", src)):
            p = self._parse_person2d(e, f"{src}: annotations[{i}]")
            self._persons2d[p.image_id].append(p)
        self._persons3d: dict[str, list[Person3D]] = {fid: [] for fid in self._frames}
        for i, e in enumerate(required_key(data, "annotations3D", src)):
            p = self._parse_person3d(e, f"{src}: annotations3D[{i}]")
            self._persons3d[p.frame_id].append(p)

        self._calibrations = parse_calibrations(data, src)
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
                id=int(required_key(e, "id", where)),
                file_name=str(required_key(e, "file_name", where)),
                width=int(required_key(e, "width", where)),
                height=int(required_key(e, "height", where)),
                cam_id=int(required_key(e, "cam_id", where)),
                day_id=int(required_key(e, "day_id", where)),
                date_captured=str(e.get("date_captured", "")),
            )
        except (TypeError, ValueError) as err:
            raise ValueError(f"{where}: {err}") from None
        if info.width <= 0 or info.height <= 0:
            raise ValueError(f"{where}: bad image size {info.width}x{info.height}")
        return info

    def _parse_person2d(self, e: dict, where: str) -> Person2D:
        iid = int(required_key(e, "image_id", where))
        if iid not in self.images:
            raise ValueError(f"{where}: image_id {iid} is not in 'images'")
        only_bbox = bool(e.get("only_bbox", 0))
        if only_bbox and not e.get("keypoints"):  # box-only entries may omit keypoints
            kp = np.zeros(NUM_JOINTS * 3)
        else:
            kp = np.asarray(required_key(e, "keypoints", where), np.float64).reshape(-1)
        if kp.size != NUM_JOINTS * 3:
            raise ValueError(
                f"{where}: 'keypoints' must have {NUM_JOINTS * 3} values "
                f"({NUM_JOINTS} x (x, y, v)), got {kp.size}"
            )
        bbox = np.asarray(required_key(e, "bbox", where), np.float64).reshape(-1)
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
        fid = str(required_key(e, "image_ids", where))
        if fid not in self._frames:
            raise ValueError(f"{where}: image_ids {fid!r} is not a frame of 'multiview_images'")
        kp = np.asarray(required_key(e, "keypoints3D", where), np.float64).reshape(-1)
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
        pid = int(required_key(e, "person_id", where))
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
