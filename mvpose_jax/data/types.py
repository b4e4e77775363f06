"""Typed containers for frames, annotations and skeletons (host-side, NumPy)."""

from __future__ import annotations

import dataclasses

import numpy as np

from mvpose_jax.geometry import Rig
from mvpose_jax.skeleton import NUM_JOINTS


@dataclasses.dataclass
class Person2D:
    """One 2D annotation (a COCO-style MVOR ``annotations`` entry).

    Attributes:
      image_id: the MVOR image id.
      person_id: identity within the frame (matches :class:`Person3D.person_id`), or -1.
      role: "clinician" or "patient".
      keypoints: (10, 3) float (u, v, visibility); visibility 0 = not annotated,
        1 = occluded, 2 = visible. Unannotated joints have u = v = 0.
      bbox: (4,) float [x, y, w, h] in pixels.
      only_bbox: True when the person has a box but no keypoints.
      annotation_id: the ``id`` of the JSON entry, or -1 when not yet assigned.
      face_blurred: MVOR's ``face_blurred`` flag.
    """

    image_id: int
    person_id: int
    role: str
    keypoints: np.ndarray
    bbox: np.ndarray
    only_bbox: bool = False
    annotation_id: int = -1
    face_blurred: bool = False

    def __post_init__(self):
        kp = np.asarray(self.keypoints, np.float64)
        if kp.size != NUM_JOINTS * 3:
            raise ValueError(
                f"Person2D image {self.image_id}: keypoints must hold {NUM_JOINTS}x3 "
                f"values, got shape {kp.shape}"
            )
        self.keypoints = kp.reshape(NUM_JOINTS, 3)
        bbox = np.asarray(self.bbox, np.float64)
        if bbox.size != 4:
            raise ValueError(
                f"Person2D image {self.image_id}: bbox must be [x, y, w, h], got shape {bbox.shape}"
            )
        self.bbox = bbox.reshape(4)
        self.only_bbox = bool(self.only_bbox)
        self.face_blurred = bool(self.face_blurred)

    @property
    def valid(self) -> np.ndarray:
        """(10,) bool: joints with an annotation (MVOR: not both coordinates zero)."""
        return ~((self.keypoints[:, 0] == 0) & (self.keypoints[:, 1] == 0))


@dataclasses.dataclass
class Person3D:
    """One 3D annotation (an MVOR ``annotations3D`` entry).

    Attributes:
      frame_id: the multi-view id ("i1_i2_i3").
      person_id: identity within the frame.
      keypoints: (10, 3) float, mm, in the reference (MVOR camera 1) frame.
      visibility: (10,) int; 2 visible, 1 occluded, 0 missing (coordinates meaningless).
      role: "clinician" or "patient" (MVOR's 3D entries carry no role; the loader takes it
        from the 2D annotations of the same person, else "clinician").
      extra_keypoints: (K, 4) the points MVOR stores after the 10 joints (X, Y, Z, v), kept
        only so that a dataset is written back unchanged; (0, 4) when absent.
      ref_camera: MVOR's ``ref_camera`` field (not used for the coordinates, which are
        always in camera 1's frame).
      annotation_id: the ``id`` of the JSON entry ("" when not yet assigned).
    """

    frame_id: str
    person_id: int
    keypoints: np.ndarray
    visibility: np.ndarray
    role: str = "clinician"
    extra_keypoints: np.ndarray | None = None
    ref_camera: int = 0
    annotation_id: str = ""

    def __post_init__(self):
        kp = np.asarray(self.keypoints, np.float64)
        if kp.size != NUM_JOINTS * 3:
            raise ValueError(
                f"Person3D frame {self.frame_id}: keypoints must hold {NUM_JOINTS}x3 "
                f"values, got shape {kp.shape}"
            )
        self.keypoints = kp.reshape(NUM_JOINTS, 3)
        vis = np.asarray(self.visibility)
        if vis.size != NUM_JOINTS:
            raise ValueError(
                f"Person3D frame {self.frame_id}: visibility must hold {NUM_JOINTS} "
                f"values, got shape {vis.shape}"
            )
        self.visibility = vis.astype(np.int32).reshape(NUM_JOINTS)
        extra = np.zeros((0, 4)) if self.extra_keypoints is None else self.extra_keypoints
        extra = np.asarray(extra, np.float64)
        if extra.size % 4:
            raise ValueError(
                f"Person3D frame {self.frame_id}: extra_keypoints must be (K, 4), "
                f"got shape {extra.shape}"
            )
        self.extra_keypoints = extra.reshape(-1, 4)

    @property
    def valid(self) -> np.ndarray:
        return self.visibility > 0


def stack_persons3d(persons) -> tuple[np.ndarray, np.ndarray]:
    """A frame's 3D truth as arrays: the one place it is stacked.

    Args:
      persons: the frame's :class:`Person3D` annotations (any sequence, may be empty).

    Returns:
      keypoints (P, 10, 3) float64 mm in the reference camera's frame, valid (P, 10) bool;
      (0, 10, 3) and (0, 10) for a frame without people.
    """
    if not persons:
        return np.zeros((0, NUM_JOINTS, 3)), np.zeros((0, NUM_JOINTS), bool)
    return np.stack([p.keypoints for p in persons]), np.stack([p.valid for p in persons])


@dataclasses.dataclass
class ImageInfo:
    """An MVOR ``images`` entry.

    Attributes:
      id: image id, ``day * 10**10 + cam * 10**7 + index`` (e.g. 20010000228).
      file_name: colour image path relative to the dataset root
        (``dayN/camM/color/NNNNNN.png``); the depth image is the same path with
        ``/depth/`` in place of ``/color/``.
      width, height: image size in pixels.
      cam_id: camera number, 1-based.
      day_id: recording day, 1-based.
      date_captured: MVOR's capture time stamp ("" when unknown).
    """

    id: int
    file_name: str
    width: int
    height: int
    cam_id: int
    day_id: int
    date_captured: str = ""

    @property
    def depth_file_name(self) -> str:
        return depth_file_name(self.file_name)


def depth_file_name(color_file_name: str) -> str:
    """The depth image path of an MVOR colour image path (``/color/`` → ``/depth/``)."""
    parts = color_file_name.replace("\\", "/").split("/")
    if "color" not in parts:
        raise ValueError(
            f"image file name {color_file_name!r} has no 'color' folder; MVOR "
            f"stores dayN/camM/color/NNNNNN.png"
        )
    i = len(parts) - 1 - parts[::-1].index("color")
    parts[i] = "depth"
    return "/".join(parts)


@dataclasses.dataclass
class MultiViewFrame:
    """One synchronised multi-view RGB-D frame and its annotations.

    Attributes:
      frame_id: the multi-view id ("i1_i2_i3", image ids of cameras 1..V joined by "_").
      image_ids: V MVOR image ids, in camera order.
      day: recording day (1..4 in MVOR).
      rig: the calibrated cameras (room frame = world frame).
      color: (V, H, W, 3) uint8 RGB, or None when images were not loaded.
      depth: (V, H, W) uint16 mm (0 = no reading), or None.
      persons2d: per view, the list of 2D annotations of that image.
      persons3d: the 3D annotations of the frame (reference-camera frame, mm).
      images: the V image entries (file names, sizes, time stamps) when the frame came
        from an annotation file; empty otherwise (the writer then derives them from the ids).
    """

    frame_id: str
    image_ids: tuple[int, ...]
    day: int
    rig: Rig
    color: np.ndarray | None = None
    depth: np.ndarray | None = None
    persons2d: list[list[Person2D]] = dataclasses.field(default_factory=list)
    persons3d: list[Person3D] = dataclasses.field(default_factory=list)
    images: list[ImageInfo] = dataclasses.field(default_factory=list)

    @property
    def num_views(self) -> int:
        return len(self.image_ids)


@dataclasses.dataclass
class Skeleton3D:
    """A 3D skeleton hypothesis in the room frame.

    Attributes:
      joints: (10, 3) float, mm, room frame.
      valid: (10,) bool, False where a joint has no 3D position (e.g. no depth).
      score: detection score (higher is more confident).
      views: the views supporting this skeleton (one for a single-view skeleton).
      joint_scores: optional (10,) per-joint detector scores (the fusion's robust vote
        weighs them; None = the skeleton's score for every joint).
    """

    joints: np.ndarray
    valid: np.ndarray
    score: float
    views: tuple[int, ...] = ()
    joint_scores: np.ndarray | None = None
