"""Writing frames as an MVOR-layout dataset: PNGs as frames come, the JSON on flush."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from mvpose_jax.data.mvor.calibration import camparams_from_rig, rigs_equal
from mvpose_jax.data.mvor.images import write_png_atomic
from mvpose_jax.data.mvor.schema import (
    MVOR_NUM_POINTS3D,
    categories,
    multiview_id,
    parse_image_id,
)
from mvpose_jax.data.types import MultiViewFrame, Person2D, Person3D, depth_file_name
from mvpose_jax.files import write_json_atomic
from mvpose_jax.geometry import Rig
from mvpose_jax.skeleton import NUM_JOINTS

__all__ = ["MVORWriter"]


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
        images = self._checked_images(frame)
        entries = self._image_entries(frame)
        if images is not None:
            color, depth = images
            for v, e in enumerate(entries):
                write_png_atomic(
                    self.out_dir / e["file_name"], np.ascontiguousarray(color[v][..., ::-1])
                )
                write_png_atomic(self.out_dir / depth_file_name(e["file_name"]), depth[v])
        self._collect_annotations(frame)
        fid = str(frame.frame_id)
        self._images.extend(entries)
        self._multiview.append({"id": fid, "images": entries})
        self._frame_ids.add(fid)
        self._rigs.setdefault(frame.day, frame.rig)
        if self.flush_every and len(self._multiview) % self.flush_every == 0:
            self.flush()

    def _checked_images(self, frame: MultiViewFrame) -> tuple[np.ndarray, np.ndarray] | None:
        """Checks a frame before anything of it is written; returns its (color, depth) or
        None for a frame without images."""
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
        images = None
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
            images = color, depth
        if len(frame.persons2d) not in (0, V):
            raise ValueError(
                f"frame {fid}: persons2d must have one list per view ({V}), got "
                f"{len(frame.persons2d)}"
            )
        for p in frame.persons3d:
            if p.frame_id != fid:
                raise ValueError(f"frame {fid}: a Person3D carries frame_id {p.frame_id!r}")
        prev = self._rigs.get(frame.day)
        if prev is not None and not rigs_equal(prev, frame.rig):
            raise ValueError(
                f"frame {fid}: its calibration differs from earlier frames of day "
                f"{frame.day} (MVOR stores one calibration per day at most)"
            )
        camparams_from_rig(frame.rig)  # checks the reference frame before anything is written
        return images

    def _image_entries(self, frame: MultiViewFrame) -> list[dict]:
        """The ``images`` entries of a frame's views (file names kept from ``frame.images``
        when it has one per view, else MVOR's ``dayN/camM/color/NNNNNN.png``)."""
        fid = str(frame.frame_id)
        V = len(frame.image_ids)
        H, W = frame.rig.image_size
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
        return entries

    def _collect_annotations(self, frame: MultiViewFrame) -> None:
        """Appends a frame's 2D and 3D annotation entries."""
        fid = str(frame.frame_id)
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
        if all(rigs_equal(first, self._rigs[d]) for d in days):
            return {"camParams": camparams_from_rig(first)}
        groups: list[tuple[Rig, list[int]]] = []
        for d in days:
            for rig, ds in groups:
                if rigs_equal(rig, self._rigs[d]):
                    ds.append(d)
                    break
            else:
                groups.append((self._rigs[d], [d]))
        return [{"camParams": camparams_from_rig(rig), "day_ids": ds} for rig, ds in groups]

    def to_json(self) -> dict:
        """The annotation dict of the frames added so far."""
        data = {
            "info": self.info,
            "categories": categories(),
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
        write_json_atomic(self.annotation_path, self.to_json(), fsync=True)
        return self.annotation_path

    def close(self) -> Path:
        """Writes the annotation JSON and closes the writer; returns the JSON path."""
        if not self._closed:
            self.flush()
            self._closed = True
        return self.annotation_path
