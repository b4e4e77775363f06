"""Typed containers for frames, annotations and skeletons (host-side, NumPy).

Everything here is plain NumPy on the host: the arrays cross into jit through the stage
functions. Joint order is :data:`mvpose_jax.skeleton.JOINT_NAMES`; 3D is in millimetres.
"""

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
    """

    image_id: int
    person_id: int
    role: str
    keypoints: np.ndarray
    bbox: np.ndarray
    only_bbox: bool = False
    annotation_id: int = -1

    def __post_init__(self):
        self.keypoints = np.asarray(self.keypoints, np.float64).reshape(-1, 3)
        if self.keypoints.shape != (NUM_JOINTS, 3):
            raise ValueError(f"Person2D image {self.image_id}: keypoints must be {NUM_JOINTS}x3, "
                             f"got {self.keypoints.shape}")
        self.bbox = np.asarray(self.bbox, np.float64).reshape(4)


@dataclasses.dataclass
class Person3D:
    """One 3D annotation (an MVOR ``annotations3D`` entry).

    Attributes:
      frame_id: the multi-view id ("i1_i2_i3").
      person_id: identity within the frame.
      keypoints: (10, 3) float, mm, in the reference (MVOR camera 1) frame.
      visibility: (10,) int; 2 visible, 1 occluded, 0 missing (coordinates meaningless).
    """

    frame_id: str
    person_id: int
    keypoints: np.ndarray
    visibility: np.ndarray
    role: str = "clinician"

    def __post_init__(self):
        self.keypoints = np.asarray(self.keypoints, np.float64).reshape(NUM_JOINTS, 3)
        self.visibility = np.asarray(self.visibility, np.int32).reshape(NUM_JOINTS)

    @property
    def valid(self) -> np.ndarray:
        return self.visibility > 0


@dataclasses.dataclass
class ImageInfo:
    """An MVOR ``images`` entry."""

    id: int
    file_name: str
    width: int
    height: int
    cam_id: int
    day_id: int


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
    """

    frame_id: str
    image_ids: tuple[int, ...]
    day: int
    rig: Rig
    color: np.ndarray | None = None
    depth: np.ndarray | None = None
    persons2d: list[list[Person2D]] = dataclasses.field(default_factory=list)
    persons3d: list[Person3D] = dataclasses.field(default_factory=list)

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
    """

    joints: np.ndarray
    valid: np.ndarray
    score: float
    views: tuple[int, ...] = ()
