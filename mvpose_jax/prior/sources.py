"""Single-view skeletons of an MVOR-layout dataset, as inputs to the prior and to fusion."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import tqdm

from mvpose_jax import detector, pictorial
from mvpose_jax.data.types import stack_persons3d
from mvpose_jax.geometry import in_image_bounds
from mvpose_jax.prior.labels import label_skeletons
from mvpose_jax.skeleton import FLIP_PERM, NUM_JOINTS


@dataclasses.dataclass
class ViewSkeletons:
    """The single-view skeletons of one view of one frame (N of them).

    Attributes:
      view: view index (0-based camera index).
      image_id: the MVOR image id.
      uv: (N, J, 2) joint pixels.
      uv_valid: (N, J) bool, the joint was placed inside the image.
      joints_room: (N, J, 3) room frame, mm (zeros where ``valid`` is False).
      valid: (N, J) bool, the joint has a 3D position (a depth reading).
      scores: (N,) detection scores.
      labels: (N,) bool, the prior's training label (head, neck, shoulders correct).
      spurious: (N,) bool, generated without any person behind it (``gt_noisy`` only;
        all False for ``pictorial``, where that is unknown).
    """

    view: int
    image_id: int
    uv: np.ndarray
    uv_valid: np.ndarray
    joints_room: np.ndarray
    valid: np.ndarray
    scores: np.ndarray
    labels: np.ndarray
    spurious: np.ndarray

    def __len__(self) -> int:
        return int(self.scores.shape[0])


@dataclasses.dataclass
class FrameSkeletons:
    """All single-view skeletons of one frame plus its 3D ground truth in the room frame.

    Attributes:
      frame_id, day: of the frame.
      views: V :class:`ViewSkeletons`.
      gt_room: (M, J, 3) 3D ground truth in the room frame, mm.
      gt_valid: (M, J) bool.
      world_from_ref: (4, 4) reference-camera-to-room transform of the frame's rig.
    """

    frame_id: str
    day: int
    views: list
    gt_room: np.ndarray
    gt_valid: np.ndarray
    world_from_ref: np.ndarray


def _rig_arrays(rig):
    """(focal (V, 2), principal (V, 2), world_from_cam (V, 4, 4)) of a rig, float64."""
    focal = np.asarray(rig.cameras.focal, np.float64)
    principal = np.asarray(rig.cameras.principal, np.float64)
    cam_from_world = np.asarray(rig.cameras.cam_from_world, np.float64)
    return focal, principal, np.linalg.inv(cam_from_world)


def depth_at_pixels(depth: np.ndarray, uv: np.ndarray, window: int = 5) -> np.ndarray:
    """Median of the non-zero depths in a ``window`` x ``window`` box around each pixel.

    Args:
      depth: (H, W) depth, mm, 0 = no reading.
      uv: (..., 2) pixel coordinates (u = column, v = row).

    Returns:
      (...) float64 mm; 0 where the window has no reading or the pixel is outside the image.
    """
    depth = np.asarray(depth)
    h, w = depth.shape
    uv = np.asarray(uv, np.float64)
    flat = uv.reshape(-1, 2)
    out = np.zeros(flat.shape[0])
    r = window // 2
    for k, (u, v) in enumerate(flat):
        if not (np.isfinite(u) and np.isfinite(v)):
            continue
        c, rr = int(round(u)), int(round(v))
        if not (0 <= c < w and 0 <= rr < h):
            continue
        patch = depth[max(rr - r, 0) : rr + r + 1, max(c - r, 0) : c + r + 1]
        vals = patch[patch > 0]
        if vals.size:
            out[k] = float(np.median(vals))
    return out.reshape(uv.shape[:-1])


def backproject_to_room(uv, depth_mm, focal, principal, world_from_cam):
    """Pixels with depth (..., 2), (...) → room-frame points (..., 3) mm (pinhole)."""
    xy = (np.asarray(uv, np.float64) - principal) / focal
    z = np.asarray(depth_mm, np.float64)
    cam = np.concatenate([xy * z[..., None], z[..., None]], axis=-1)
    return cam @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]


def _view_targets(persons):
    """Ground-truth keypoints (M, J, 3) and boxes (M, 4) of the clinicians of a view."""
    people = [p for p in persons if not p.only_bbox and p.role != "patient"]
    if not people:
        return np.zeros((0, NUM_JOINTS, 3)), np.zeros((0, 4))
    return np.stack([p.keypoints for p in people]), np.stack([p.bbox for p in people])


def _box_size(kp: np.ndarray, box: np.ndarray) -> float:
    size = float(max(box[2], box[3]))
    if size <= 0:
        pts = kp[kp[:, 2] > 0, :2]
        size = float(np.ptp(pts, axis=0).max()) if len(pts) > 1 else 100.0
    return max(size, 20.0)


#: a generic upright upper body, 160 px tall, centred on the origin (pixels).
_GENERIC_BODY_PX = np.array(
    [
        [0, -80],
        [0, -55],
        [-30, -45],
        [30, -45],
        [-22, 40],
        [22, 40],
        [-40, -5],
        [40, -5],
        [-42, 30],
        [42, 30],
    ],
    np.float64,
)


def _spurious_skeletons(kps, boxes, hw, rng: np.random.Generator, noise) -> list:
    """Poisson(``noise.spurious_rate``) spurious detections of a view: an annotated person's
    skeleton (one with 4 or more joints; else a generic upper body) rotated, scaled and
    moved to a random place. Returns a list of (uv (J, 2), placed (J,), score)."""
    h, w = hw
    out = []
    templates = [(kp, box) for kp, box in zip(kps, boxes) if np.sum(kp[:, 2] > 0) >= 4]
    for _ in range(rng.poisson(noise.spurious_rate)):
        if templates:
            kp, box = templates[rng.integers(len(templates))]
            pts = kp[:, :2].copy()
            ok = kp[:, 2] > 0
        else:
            pts = _GENERIC_BODY_PX.copy()
            ok = np.ones(NUM_JOINTS, bool)
        centre = pts[ok].mean(0)
        a = rng.uniform(-0.7, 0.7)
        rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        s = rng.uniform(0.6, 1.3)
        target = rng.uniform([0, 0], [w - 1, h - 1])
        uv = (pts - centre) @ rot.T * s + target
        out.append((uv, ok.copy(), rng.normal(noise.score_spurious, noise.score_std)))
    return out


def _noisy_view_skeletons(persons, depth, hw, rng: np.random.Generator, noise) -> tuple:
    """The ``gt_noisy`` detections of one view in pixels.

    Args:
      persons: the view's :class:`~mvpose_jax.data.types.Person2D` annotations.
      depth: (H, W) uint16 mm (only its size is used here).
      hw: (H, W) image size.
      rng: the generator of this frame and view.
      noise: mapping with the corruption rates (see ``configs/prior.py``): ``jitter``,
        ``p_missed``, ``p_gross``, ``gross_shift``, ``p_outlier_joint``, ``outlier_shift``,
        ``p_side_swap``, ``p_drop_joint``, ``spurious_rate``, ``score_real``,
        ``score_gross``, ``score_spurious``, ``score_std``.

    Returns:
      uv (N, J, 2), placed (N, J) bool, scores (N,), spurious (N,) bool.
    """
    h, w = hw
    kps, boxes = _view_targets(persons)
    uvs, placed, scores, spurious = [], [], [], []
    for kp, box in zip(kps, boxes):
        if rng.random() < noise.p_missed:
            continue
        size = _box_size(kp, box)
        ok = kp[:, 2] > 0
        uv = kp[:, :2] + rng.normal(size=(NUM_JOINTS, 2)) * noise.jitter * size
        outlier = rng.random(NUM_JOINTS) < noise.p_outlier_joint
        ang = rng.uniform(0, 2 * np.pi, NUM_JOINTS)
        mag = rng.uniform(*noise.outlier_shift, NUM_JOINTS) * size
        uv[outlier] += np.stack([np.cos(ang), np.sin(ang)], -1)[outlier] * mag[outlier, None]
        gross = rng.random() < noise.p_gross
        if gross:  # the whole skeleton misplaced, e.g. onto a neighbouring surface
            a = rng.uniform(0, 2 * np.pi)
            uv += np.array([np.cos(a), np.sin(a)]) * rng.uniform(*noise.gross_shift) * size
        if rng.random() < noise.p_side_swap:
            uv, ok = uv[FLIP_PERM], ok[FLIP_PERM]
        ok = ok & (rng.random(NUM_JOINTS) >= noise.p_drop_joint)
        mean = noise.score_gross if gross else noise.score_real
        uvs.append(uv)
        placed.append(ok)
        scores.append(rng.normal(mean, noise.score_std))
        spurious.append(False)
    for uv, ok, score in _spurious_skeletons(kps, boxes, hw, rng, noise):
        uvs.append(uv)
        placed.append(ok)
        scores.append(score)
        spurious.append(True)
    if not uvs:
        return (
            np.zeros((0, NUM_JOINTS, 2)),
            np.zeros((0, NUM_JOINTS), bool),
            np.zeros(0),
            np.zeros(0, bool),
        )
    uv = np.stack(uvs)
    inside = in_image_bounds(uv[..., 0], uv[..., 1], w, h)
    return uv, np.stack(placed) & inside, np.array(scores, np.float64), np.array(spurious)


def _room_ground_truth(frame):
    """(P, J, 3) room-frame 3D truth (zeros where invalid), (P, J) validity and the frame's
    world_from_ref (4, 4)."""
    wfr = np.asarray(frame.rig.world_from_ref, np.float64)
    ref, valid = stack_persons3d(frame.persons3d)
    if not len(ref):
        return ref, valid, wfr
    room = ref @ wfr[:3, :3].T + wfr[:3, 3]
    return np.where(valid[..., None], room, 0.0), valid, wfr


def _view_result(v, image_id, uv, placed, depth_mm, scores, spurious, persons, arrays, thresh):
    focal, principal, world_from_cam = arrays
    valid = placed & (depth_mm > 0)
    room = backproject_to_room(uv, depth_mm, focal[v], principal[v], world_from_cam[v])
    room = np.where(valid[..., None], room, 0.0)
    kps, boxes = _view_targets(persons)
    labels = label_skeletons(uv, placed, kps, boxes, thresh=thresh)
    return ViewSkeletons(v, int(image_id), uv, placed, room, valid, scores, labels, spurious)


def gt_noisy_frame(
    frame, rng: np.random.Generator, noise, *, label_thresh: float = 0.2, depth_window: int = 5
) -> FrameSkeletons:
    """The ``gt_noisy`` skeletons of one :class:`~mvpose_jax.data.types.MultiViewFrame`."""
    if frame.depth is None:
        raise ValueError(
            f"gt_noisy: frame {frame.frame_id} has no depth images; load the "
            "dataset with its image root"
        )
    arrays = _rig_arrays(frame.rig)
    views = []
    for v in range(frame.num_views):
        depth = np.asarray(frame.depth[v])
        uv, placed, scores, spurious = _noisy_view_skeletons(
            frame.persons2d[v], depth, depth.shape, rng, noise
        )
        d = depth_at_pixels(depth, uv, depth_window) * placed
        views.append(
            _view_result(
                v,
                frame.image_ids[v],
                uv,
                placed,
                d,
                scores,
                spurious,
                frame.persons2d[v],
                arrays,
                label_thresh,
            )
        )
    gt, gv, wfr = _room_ground_truth(frame)
    return FrameSkeletons(frame.frame_id, frame.day, views, gt, gv, wfr)


#: the skeleton sources of the prior experiments (``config.skeletons``).
SKELETON_SOURCES = ("gt_noisy", "pictorial")


class PictorialSource:
    """The detector + single-view pictorial stage as a skeleton source.

    Args:
      detector_dir: a detector export (see :func:`mvpose_jax.detector.load_detector`).
      pictorial_dir: pictorial parameters (see :func:`mvpose_jax.pictorial.load_params`).
      modality, scale: detector input; "" / 0 take the checkpoint's values.
    """

    def __init__(
        self, detector_dir: str, pictorial_dir: str, modality: str = "", scale: float = 0.0
    ):
        self._detector, dcfg = detector.load_detector(detector_dir)
        self._params, _ = pictorial.load_params(pictorial_dir)
        data = dcfg.get("data", {}) if hasattr(dcfg, "get") else {}
        self.modality = modality or str(data.get("modality", "rgbd"))
        self.scale = float(scale) or float(data.get("scale", 1.0))
        self.depth_norm = str(data.get("depth_norm", "metres") or "metres")

    def frame(self, frame, *, label_thresh: float = 0.2) -> FrameSkeletons:
        """The frame's detector + 3DPS skeletons, in the room frame, with their labels."""
        if frame.depth is None or frame.color is None:
            raise ValueError(
                f"pictorial: frame {frame.frame_id} has no images; load the "
                "dataset with its image root"
            )
        inputs = detector.prepare_inputs(
            frame.color, frame.depth, self.modality, self.scale, self.depth_norm
        )
        out = detector.predict_outputs(self._detector, inputs)
        config = dataclasses.replace(self._params.config, input_scale=self.scale)
        sk = jax.device_get(
            pictorial.detect_views(
                self._params,
                out["scores"],
                frame.depth,
                frame.rig,
                config=config,
                limb_fields=out.get("limb_fields"),
            )
        )
        arrays = _rig_arrays(frame.rig)
        focal, principal, world_from_cam = arrays
        views = []
        for v in range(frame.num_views):
            keep = np.asarray(sk.valid[v], bool)
            uv = np.asarray(sk.uv[v], np.float64)[keep]
            jv = np.asarray(sk.joint_valid[v], bool)[keep]
            xyz = np.asarray(sk.xyz_cam[v], np.float64)[keep]
            room = xyz @ world_from_cam[v][:3, :3].T + world_from_cam[v][:3, 3]
            h, w = frame.depth.shape[1:]
            placed = in_image_bounds(uv[..., 0], uv[..., 1], w, h)
            kps, boxes = _view_targets(frame.persons2d[v])
            views.append(
                ViewSkeletons(
                    v,
                    int(frame.image_ids[v]),
                    uv,
                    placed,
                    np.where(jv[..., None], room, 0.0),
                    jv,
                    np.asarray(sk.score[v], np.float64)[keep],
                    label_skeletons(uv, placed, kps, boxes, thresh=label_thresh),
                    np.zeros(int(keep.sum()), bool),
                )
            )
        gt, gv, wfr = _room_ground_truth(frame)
        return FrameSkeletons(frame.frame_id, frame.day, views, gt, gv, wfr)


def collect_skeletons(dataset, config, *, progress: bool = False) -> list[FrameSkeletons]:
    """Runs the configured skeleton source over every frame of an MVOR-layout dataset.

    Args:
      dataset: an :class:`~mvpose_jax.data.mvor.MVORDataset` (or any iterable of
        :class:`~mvpose_jax.data.types.MultiViewFrame`).
      config: ``skeletons`` (one of :data:`SKELETON_SOURCES`), ``seed``, ``noise`` (gt_noisy),
        ``models.detector`` / ``models.pictorial`` / ``detector.modality`` /
        ``detector.scale`` (pictorial), ``label.thresh``.
    """
    name = config.skeletons
    if name not in SKELETON_SOURCES:
        raise ValueError(
            f"collect_skeletons: config.skeletons must be one of {SKELETON_SOURCES}, got {name!r}"
        )
    thresh = float(config.label.thresh)
    source = None
    if name == "pictorial":
        source = PictorialSource(
            config.models.detector,
            config.models.pictorial,
            config.detector.modality,
            config.detector.scale,
        )
    frames = []
    iterator = iter(dataset)
    if progress:
        iterator = tqdm.tqdm(iterator, total=len(dataset), desc=f"skeletons ({name})")
    for index, frame in enumerate(iterator):
        if source is None:
            rng = np.random.default_rng([int(config.seed), index])
            frames.append(gt_noisy_frame(frame, rng, config.noise, label_thresh=thresh))
        else:
            frames.append(source.frame(frame, label_thresh=thresh))
    return frames
