"""Small hand-built scenes: people as 3D stick figures, Gaussian score maps, plane depth."""

from __future__ import annotations

import numpy as np

from mvpose_jax import geometry
from mvpose_jax.detector.inputs import CELL_OFFSET
from mvpose_jax.skeleton import NUM_JOINTS, TREE_EDGES

#: an upright person facing the camera, camera frame offsets (mm) from the neck (x right,
#: y down); joint order of :data:`mvpose_jax.skeleton.JOINT_NAMES`.
_UPRIGHT = np.array(
    [
        [0.0, -230.0, 0.0],  # head
        [0.0, 0.0, 0.0],  # neck
        [190.0, 20.0, 0.0],  # left shoulder (image right when facing the camera)
        [-190.0, 20.0, 0.0],  # right shoulder
        [140.0, 520.0, 0.0],  # left hip
        [-140.0, 520.0, 0.0],  # right hip
        [240.0, 300.0, -40.0],  # left elbow
        [-240.0, 300.0, -40.0],  # right elbow
        [260.0, 560.0, -120.0],  # left wrist
        [-260.0, 560.0, -120.0],  # right wrist
    ]
)


def toy_camera(width: int = 320, height: int = 240, focal: float = 300.0) -> geometry.Camera:
    """A camera at the world origin (cam_from_world = identity)."""
    return geometry.make_camera(
        (focal, focal), ((width - 1) / 2, (height - 1) / 2), np.eye(4), width=width, height=height
    )


def toy_person(neck_cam_mm, rng: np.random.Generator | None = None, jitter_mm: float = 0.0):
    """(J, 3) camera-frame joints (mm) of a person with the neck at ``neck_cam_mm``."""
    pts = _UPRIGHT + np.asarray(neck_cam_mm, np.float64)
    if rng is not None and jitter_mm > 0:
        pts = pts + rng.normal(scale=jitter_mm, size=pts.shape) * np.array([1, 1, 0.3])
    return pts


def project_np(camera: geometry.Camera, xyz) -> np.ndarray:
    """(..., 3) camera-frame mm → (..., 2) pixels (no distortion)."""
    xyz = np.asarray(xyz, np.float64)
    f = np.asarray(camera.focal, np.float64)
    c = np.asarray(camera.principal, np.float64)
    return xyz[..., :2] / xyz[..., 2:3] * f + c


def score_maps(
    people_uv,
    shape_hw,
    *,
    stride: int = 8,
    offset: float = CELL_OFFSET,
    sigma_px: float = 8.0,
    peak: float = 0.95,
    clutter: int = 0,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """(J, h, w) float32 score maps: a Gaussian per joint of every person, plus clutter.

    Args:
      people_uv: (P, J, 2) pixel positions (original image = detector input).
      shape_hw: (h, w) of the maps.
      clutter: number of spurious blobs per part at random places (needs ``rng``).
    """
    h, w = shape_hw
    cy = stride * np.arange(h) + offset
    cx = stride * np.arange(w) + offset
    maps = np.zeros((NUM_JOINTS, h, w))
    people_uv = np.asarray(people_uv, np.float64).reshape(-1, NUM_JOINTS, 2)

    def blob(j, u, v, amp):
        g = np.exp(-((cx[None, :] - u) ** 2 + (cy[:, None] - v) ** 2) / (2 * sigma_px**2))
        maps[j] = np.maximum(maps[j], amp * g)

    for person in people_uv:
        for j in range(NUM_JOINTS):
            blob(j, *person[j], peak)
    if clutter:
        for j in range(NUM_JOINTS):
            for _ in range(clutter):
                blob(
                    j, rng.uniform(0, stride * w), rng.uniform(0, stride * h), rng.uniform(0.2, 0.7)
                )
    return maps.astype(np.float32)


def scene_depth(
    camera: geometry.Camera,
    people_xyz=(),
    *,
    background_mm: float = 4000.0,
    body_radius_px: float = 14.0,
) -> np.ndarray:
    """(H, W) uint16 depth: a fronto-parallel wall plus a disc of person depth at every joint
    and along every tree edge of every person."""
    h, w = camera.height, camera.width
    depth = np.full((h, w), background_mm)
    vv, uu = np.mgrid[0:h, 0:w]
    for person in people_xyz:
        person = np.asarray(person, np.float64)
        uv = project_np(camera, person)
        for a, b in TREE_EDGES:
            for t in np.linspace(0.0, 1.0, 9):
                p = (1 - t) * uv[a] + t * uv[b]
                z = (1 - t) * person[a, 2] + t * person[b, 2]
                disc = (uu - p[0]) ** 2 + (vv - p[1]) ** 2 <= body_radius_px**2
                depth = np.where(disc, np.minimum(depth, z), depth)
    return np.round(depth).astype(np.uint16)


def limb_fields(people_uv, shape_hw, *, width_px: float = 8.0) -> np.ndarray:
    """(E, 2, h, w) float32 ideal limb fields of people (the detector's training targets,
    :func:`mvpose_jax.detector.targets.make_limb_targets`, on the stride-8 cells).

    Args:
      people_uv: (P, J, 2) pixel positions (original image = detector input).
      shape_hw: (h, w) of the maps.
    """
    from mvpose_jax.detector.targets import limb_field_maps

    uv = np.asarray(people_uv, np.float32).reshape(-1, NUM_JOINTS, 2)
    kp = np.concatenate([uv, np.full(uv.shape[:-1] + (1,), 2.0, np.float32)], -1)
    return limb_field_maps(kp, tuple(shape_hw), width_px)


def one_person_view(shape_hw=(30, 40), neck_cam_mm=(0.0, -200.0, 2500.0), *, fields=True):
    """A clean training view of one upright person on the toy camera: its
    :class:`~mvpose_jax.pictorial.training_views.TrainView` (score maps of ``shape_hw``
    cells, scene depth, the annotated joints, and the ideal limb fields when ``fields``)
    and the joints' pixels (J, 2)."""
    from mvpose_jax.pictorial.training_views import TrainView

    cam = toy_camera()
    xyz = toy_person(list(neck_cam_mm))
    uv = project_np(cam, xyz)
    kp = np.concatenate([uv, np.ones((NUM_JOINTS, 1))], 1)[None]
    view = TrainView(
        score_maps([uv], shape_hw),
        scene_depth(cam, [xyz]),
        cam,
        kp,
        limb_fields([uv], shape_hw) if fields else None,
    )
    return view, uv
