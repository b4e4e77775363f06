"""Detector training data: per-view samples, deterministic augmentation, batching (host side)."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from mvpose_jax.detector.inputs import normalize_color, normalize_depth, scaled_size
from mvpose_jax.skeleton import FLIP_PERM, NUM_JOINTS


@dataclasses.dataclass
class DetectorData:
    """Single-view samples at the base training scale.

    Attributes:
      color: (N, H, W, 3) uint8 or None (depth-only data).
      depth: (N, H, W) uint16 mm or None (colour-only data).
      keypoints: (N, P, J, 3) float32 (u, v, vis) in network-input pixels; vis 0 = absent.
      scale: the factor the original images were resized by.
      image_ids: (N,) int64 MVOR image ids (for reporting).
    """

    color: np.ndarray | None
    depth: np.ndarray | None
    keypoints: np.ndarray
    scale: float
    image_ids: np.ndarray

    def __post_init__(self):
        n = self.keypoints.shape[0]
        if self.keypoints.ndim != 4 or self.keypoints.shape[2:] != (NUM_JOINTS, 3):
            raise ValueError(
                f"DetectorData: keypoints must be (N, P, {NUM_JOINTS}, 3), got "
                f"{self.keypoints.shape}"
            )
        if self.color is None and self.depth is None:
            raise ValueError("DetectorData: needs color or depth images")
        for name, a, nd in (("color", self.color, 4), ("depth", self.depth, 3)):
            if a is not None and (a.ndim != nd or a.shape[0] != n):
                raise ValueError(
                    f"DetectorData: {name} must have {nd} dims and {n} samples, got {a.shape}"
                )
        if (
            self.color is not None
            and self.depth is not None
            and self.color.shape[1:3] != self.depth.shape[1:3]
        ):
            raise ValueError(
                f"DetectorData: color {self.color.shape} and depth {self.depth.shape} sizes differ"
            )

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])

    @property
    def image_size(self) -> tuple[int, int]:
        a = self.color if self.color is not None else self.depth
        return int(a.shape[1]), int(a.shape[2])


def keypoint_array(persons, max_persons: int, scale: float = 1.0) -> np.ndarray:
    """(P, J, 3) float32 keypoints of a list of :class:`~mvpose_jax.data.types.Person2D`.

    Persons without keypoints (``only_bbox``) are skipped; beyond ``max_persons`` the rest
    are dropped. Coordinates are multiplied by ``scale``; vis is kept (0 absent, 1, 2).
    """
    out = np.zeros((max_persons, NUM_JOINTS, 3), np.float32)
    k = 0
    for p in persons:
        if p.only_bbox or k >= max_persons:
            continue
        kp = np.asarray(p.keypoints, np.float32).copy()
        kp[:, :2] *= scale
        kp[kp[:, 2] <= 0] = 0.0
        out[k] = kp
        k += 1
    return out


def data_from_mvor(
    dataset, *, scale: float, modality: str, max_persons: int = 8, max_frames: int | None = None
) -> DetectorData:
    """Loads every view of every frame of an MVOR-layout dataset into a :class:`DetectorData`.

    Args:
      dataset: an ``MVORDataset`` with images (``load_mvor(annotations, root)``).
      scale: base training scale (images and keypoints are resized by it once).
      modality: "rgbd", "rgb" or "depth" (decides which images are kept).
      max_persons: persons per image kept for targets.
      max_frames: use only the first frames (for smoke runs).
    """
    colors, depths, kps, ids = [], [], [], []
    n = len(dataset) if max_frames is None else min(len(dataset), int(max_frames))
    for i in range(n):
        frame = dataset[i]
        if frame.color is None and modality in ("rgb", "rgbd"):
            raise ValueError(
                f"data_from_mvor: frame {frame.frame_id} has no colour images; pass "
                "the dataset root to load_mvor"
            )
        if frame.depth is None and modality in ("depth", "rgbd"):
            raise ValueError(
                f"data_from_mvor: frame {frame.frame_id} has no depth images; pass "
                "the dataset root to load_mvor"
            )
        for v in range(frame.num_views):
            ref = frame.color[v] if frame.color is not None else frame.depth[v]
            h, w = scaled_size(ref.shape[0], ref.shape[1], scale)
            if modality in ("rgb", "rgbd"):
                interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
                colors.append(
                    cv2.resize(np.ascontiguousarray(frame.color[v]), (w, h), interpolation=interp)
                )
            if modality in ("depth", "rgbd"):
                depths.append(
                    cv2.resize(
                        np.ascontiguousarray(frame.depth[v]),
                        (w, h),
                        interpolation=cv2.INTER_NEAREST,
                    )
                )
            persons = frame.persons2d[v] if v < len(frame.persons2d) else []
            kps.append(keypoint_array(persons, max_persons, scale))
            ids.append(frame.image_ids[v])
    if not kps:
        raise ValueError("data_from_mvor: the dataset has no frames")
    return DetectorData(
        color=np.stack(colors) if colors else None,
        depth=np.stack(depths) if depths else None,
        keypoints=np.stack(kps),
        scale=float(scale),
        image_ids=np.asarray(ids, np.int64),
    )


def _affine(h, w, s, tx, ty, flip):
    """2x3 map of network-input pixels: zoom by s about the centre, shift, optional mirror."""
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    m = np.array([[s, 0.0, (1 - s) * cx + tx], [0.0, s, (1 - s) * cy + ty]])
    if flip:
        m = np.array([[-1.0, 0.0, w - 1.0], [0.0, 1.0, 0.0]]) @ np.vstack([m, [0, 0, 1]])
    return m


def augment_sample(
    data: DetectorData, index: int, rng: np.random.Generator | None, aug, modality: str
) -> tuple[np.ndarray, np.ndarray]:
    """One normalised network input and its keypoints, augmented when ``rng`` is given.

    Augmentation (config ``aug``): left/right mirror with the joint swap of
    :data:`mvpose_jax.skeleton.FLIP_PERM` (probability ``flip``), zoom by a factor in
    ``[1 - scale_jitter, 1 + scale_jitter]`` with a shift of up to ``shift`` of the size,
    colour jitter (brightness, contrast, per-channel gain by up to ``color_jitter``), depth
    jitter (global scale by N(0, ``depth_scale_jitter``), additive N(0, ``depth_noise_mm``)
    and a fraction ``depth_dropout`` of readings set to missing).

    Returns:
      x: (H, W, C) float32 normalised input; kp: (P, J, 3) float32 keypoints.
    """
    h, w = data.image_size
    kp = data.keypoints[index].copy()
    color = data.color[index] if data.color is not None else None
    depth = data.depth[index] if data.depth is not None else None
    if rng is not None:
        s = rng.uniform(1 - aug.scale_jitter, 1 + aug.scale_jitter)
        tx, ty = rng.uniform(-aug.shift, aug.shift, 2) * np.array([w, h])
        flip = rng.uniform() < aug.flip
        m = _affine(h, w, s, tx, ty, flip)
        if color is not None:
            color = cv2.warpAffine(
                color,
                m,
                (w, h),
                flags=cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=0,
            )
        if depth is not None:
            depth = cv2.warpAffine(
                depth,
                m,
                (w, h),
                flags=cv2.INTER_NEAREST,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=0,
            )
        vis = kp[..., 2] > 0
        uv1 = np.concatenate([kp[..., :2], np.ones_like(kp[..., :1])], -1)
        kp[..., :2] = uv1 @ m.T
        inside = (
            (kp[..., 0] >= 0) & (kp[..., 0] <= w - 1) & (kp[..., 1] >= 0) & (kp[..., 1] <= h - 1)
        )
        kp[~(vis & inside)] = 0.0
        if flip:
            kp = kp[:, FLIP_PERM]
        if color is not None and aug.color_jitter > 0:
            c = aug.color_jitter
            f = color.astype(np.float32)
            gain = rng.uniform(1 - c, 1 + c) * rng.uniform(1 - c / 2, 1 + c / 2, 3)
            contrast = rng.uniform(1 - c, 1 + c)
            mean = f.mean()
            f = (f - mean) * contrast + mean
            color = np.clip(f * gain, 0, 255).astype(np.uint8)
        if depth is not None:
            valid = depth > 0
            f = depth.astype(np.float32) * (1 + rng.normal(0, aug.depth_scale_jitter))
            if aug.depth_noise_mm > 0:
                f = f + rng.normal(0, aug.depth_noise_mm, f.shape)
            if aug.depth_dropout > 0:
                valid &= rng.uniform(size=f.shape) >= aug.depth_dropout
            depth = np.where(valid, np.clip(f, 1, 65535), 0).astype(np.uint16)
    chans = []
    if modality in ("rgb", "rgbd"):
        chans.append(normalize_color(color))
    if modality in ("depth", "rgbd"):
        chans.append(normalize_depth(depth))
    return np.concatenate(chans, -1).astype(np.float32), kp.astype(np.float32)


class BatchIterator:
    """Deterministic, resumable batches of augmented samples.

    Args:
      data: the samples.
      batch_size: samples per batch (epochs are iterated across; a batch may span two).
      seed: data-order seed.
      aug: augmentation config (see :func:`augment_sample`); None disables augmentation.
      modality: "rgbd", "rgb" or "depth".
      epoch, position: the data-order state to start from.
    """

    def __init__(
        self,
        data: DetectorData,
        batch_size: int,
        seed: int,
        aug,
        modality: str,
        epoch: int = 0,
        position: int = 0,
    ):
        if batch_size < 1:
            raise ValueError(f"BatchIterator: batch_size must be >= 1, got {batch_size}")
        if len(data) == 0:
            raise ValueError("BatchIterator: no samples")
        self.data, self.batch_size, self.seed = data, int(batch_size), int(seed)
        self.aug, self.modality = aug, modality
        self.epoch, self.position = int(epoch), int(position)
        self._perm_epoch, self._perm = None, None

    def state(self) -> dict:
        return {"epoch": self.epoch, "position": self.position}

    def _permutation(self) -> np.ndarray:
        if self._perm_epoch != self.epoch:
            self._perm = np.random.default_rng([self.seed, self.epoch]).permutation(len(self.data))
            self._perm_epoch = self.epoch
        return self._perm

    def next(self) -> tuple[np.ndarray, np.ndarray]:
        """Returns (images (B, H, W, C) float32, keypoints (B, P, J, 3) float32)."""
        xs, kps = [], []
        for _ in range(self.batch_size):
            idx = int(self._permutation()[self.position])
            rng = None
            if self.aug is not None:
                rng = np.random.default_rng([self.seed, 1, self.epoch, self.position])
            x, kp = augment_sample(self.data, idx, rng, self.aug, self.modality)
            xs.append(x)
            kps.append(kp)
            self.position += 1
            if self.position >= len(self.data):
                self.epoch, self.position = self.epoch + 1, 0
        return np.stack(xs), np.stack(kps)
