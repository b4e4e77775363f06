"""Detector training data: per-view samples, deterministic augmentation, batching (host side)."""

from __future__ import annotations

import dataclasses
import queue
import threading

import cv2
import numpy as np

from mvpose_jax.data.shards import ViewShard, keypoints_of, resize_view
from mvpose_jax.detector.inputs import normalize_color, normalize_depth, reference_depth
from mvpose_jax.geometry import in_image_bounds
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

    @property
    def depth_ref(self) -> np.ndarray:
        """(N,) float32 median of each view's valid depth readings, mm (0: none)."""
        if self.depth is None:
            raise ValueError("DetectorData.depth_ref: no depth images")
        if getattr(self, "_depth_ref", None) is None:
            self._depth_ref = np.array([reference_depth(d) for d in self.depth], np.float32)
        return self._depth_ref


def data_from_mvor(
    dataset,
    *,
    scale: float,
    modality: str,
    max_persons: int = 8,
    max_frames: int | None = None,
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
            color = frame.color[v] if modality in ("rgb", "rgbd") else None
            depth = frame.depth[v] if modality in ("depth", "rgbd") else None
            c, d = resize_view(color, depth, scale)
            if c is not None:
                colors.append(c)
            if d is not None:
                depths.append(d)
            persons = frame.persons2d[v] if v < len(frame.persons2d) else []
            kps.append(keypoints_of(persons, max_persons, scale))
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


def data_from_shards(shard: ViewShard, modality: str) -> DetectorData:
    """A :class:`DetectorData` of view shards (:mod:`mvpose_jax.data.shards`), at their scale."""
    if modality not in ("rgbd", "rgb", "depth"):
        raise ValueError(f"data_from_shards: modality must be rgbd, rgb or depth, got {modality!r}")
    return DetectorData(
        color=shard.color if modality in ("rgb", "rgbd") else None,
        depth=shard.depth if modality in ("depth", "rgbd") else None,
        keypoints=shard.keypoints,
        scale=float(shard.scale),
        image_ids=shard.image_ids,
    )


def _affine(h, w, s, tx, ty, flip):
    """2x3 map of network-input pixels: zoom by s about the centre, shift, optional mirror."""
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    m = np.array([[s, 0.0, (1 - s) * cx + tx], [0.0, s, (1 - s) * cy + ty]])
    if flip:
        m = np.array([[-1.0, 0.0, w - 1.0], [0.0, 1.0, 0.0]]) @ np.vstack([m, [0, 0, 1]])
    return m


def _warp(color, depth, kp, m, out_hw, flip):
    """Applies the 2x3 map ``m`` to images (into ``out_hw``) and keypoints (lost ones -> 0)."""
    h, w = out_hw
    if color is not None:
        color = cv2.warpAffine(
            color, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
        )
    if depth is not None:
        depth = cv2.warpAffine(
            depth, m, (w, h), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT
        )
    vis = kp[..., 2] > 0
    uv1 = np.concatenate([kp[..., :2], np.ones_like(kp[..., :1])], -1)
    kp = kp.copy()
    kp[..., :2] = uv1 @ m.T
    inside = in_image_bounds(kp[..., 0], kp[..., 1], w, h)
    kp[~(vis & inside)] = 0.0
    if flip:
        kp = kp[:, FLIP_PERM]
    return color, depth, kp


def _jitter_color(color, rng, c: float):
    """Brightness, contrast and per-channel gain by up to ``c``."""
    f = color.astype(np.float32)
    gain = rng.uniform(1 - c, 1 + c) * rng.uniform(1 - c / 2, 1 + c / 2, 3)
    contrast = rng.uniform(1 - c, 1 + c)
    mean = f.mean()
    f = (f - mean) * contrast + mean
    return np.clip(f * gain, 0, 255).astype(np.uint8)


def _jitter_depth(depth, rng, aug, zoom: float = 1.0):
    """Global scale (by N(0, depth_scale_jitter) and 1 / ``zoom``), noise and dropped readings.

    A zoom by ``zoom`` shows the scene as if it were ``zoom`` times nearer, so its depth is
    divided by it: size and depth stay consistent.
    """
    valid = depth > 0
    f = depth.astype(np.float32) * ((1 + rng.normal(0, aug.depth_scale_jitter)) / zoom)
    if aug.depth_noise_mm > 0:
        f = f + rng.normal(0, aug.depth_noise_mm, f.shape)
    if aug.depth_dropout > 0:
        valid &= rng.uniform(size=f.shape) >= aug.depth_dropout
    return np.where(valid, np.clip(f, 1, 65535), 0).astype(np.uint16)


def _network_input(color, depth, modality: str, depth_norm: str, depth_ref_mm):
    chans = []
    if modality in ("rgb", "rgbd"):
        chans.append(normalize_color(color))
    if modality in ("depth", "rgbd"):
        chans.append(normalize_depth(depth, depth_norm, depth_ref_mm))
    return np.concatenate(chans, -1).astype(np.float32)


def augment_sample(
    data: DetectorData,
    index: int,
    rng: np.random.Generator | None,
    aug,
    modality: str,
    depth_norm: str = "metres",
) -> tuple[np.ndarray, np.ndarray]:
    """One normalised whole-image network input and its keypoints (augmented given ``rng``).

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
    ref = data.depth_ref[index] if depth is not None and depth_norm != "metres" else None
    if rng is not None:
        s = rng.uniform(1 - aug.scale_jitter, 1 + aug.scale_jitter)
        tx, ty = rng.uniform(-aug.shift, aug.shift, 2) * np.array([w, h])
        flip = rng.uniform() < aug.flip
        color, depth, kp = _warp(color, depth, kp, _affine(h, w, s, tx, ty, flip), (h, w), flip)
        if color is not None and aug.color_jitter > 0:
            color = _jitter_color(color, rng, aug.color_jitter)
        if depth is not None:
            depth = _jitter_depth(depth, rng, aug)
    return _network_input(color, depth, modality, depth_norm, ref), kp.astype(np.float32)


def crop_sample(
    data: DetectorData,
    index: int,
    rng: np.random.Generator,
    aug,
    modality: str,
    crop_hw: tuple[int, int],
    scale: float,
    depth_norm: str = "metres",
) -> tuple[np.ndarray, np.ndarray]:
    """One augmented training window of ``crop_hw`` network pixels at input scale ``scale``.

    With probability ``aug.person_crop`` the window is centred on a random annotated person
    of the view (the mean of its annotated joints, moved by N(0, ``aug.centre_jitter``) of
    the window size), otherwise on a uniformly drawn point of the image, so that compute
    goes to people while the network still sees empty floor and equipment. The window shows
    the stored view (at ``data.scale``) zoomed by ``scale / data.scale`` times a factor in
    ``[1 - scale_jitter, 1 + scale_jitter]``; depth is divided by that factor (the scene seen
    nearer); mirroring, colour and depth jitter as in :func:`augment_sample`.

    Returns:
      x: (h, w, C) float32 normalised input; kp: (P, J, 3) keypoints in window pixels.
    """
    ch, cw = int(crop_hw[0]), int(crop_hw[1])
    h, w = data.image_size
    kp = data.keypoints[index]
    color = data.color[index] if data.color is not None else None
    depth = data.depth[index] if data.depth is not None else None
    ref = data.depth_ref[index] if depth is not None and depth_norm != "metres" else None
    jitter = rng.uniform(1 - aug.scale_jitter, 1 + aug.scale_jitter)
    zoom = float(scale) / data.scale * jitter
    annotated = np.nonzero((kp[..., 2] > 0).sum(-1) >= 2)[0]
    if len(annotated) and rng.uniform() < aug.person_crop:
        p = kp[rng.choice(annotated)]
        centre = p[p[:, 2] > 0, :2].mean(0)
        centre = centre + rng.normal(0, aug.centre_jitter, 2) * np.array([cw, ch]) / zoom
    else:
        centre = rng.uniform([0, 0], [w - 1, h - 1])
    flip = rng.uniform() < aug.flip
    m = np.array(
        [
            [zoom, 0.0, (cw - 1) / 2 - zoom * centre[0]],
            [0.0, zoom, (ch - 1) / 2 - zoom * centre[1]],
        ]
    )
    if flip:
        m = np.array([[-1.0, 0.0, cw - 1.0], [0.0, 1.0, 0.0]]) @ np.vstack([m, [0, 0, 1]])
    color, depth, kp = _warp(color, depth, kp, m, (ch, cw), flip)
    if color is not None and aug.color_jitter > 0:
        color = _jitter_color(color, rng, aug.color_jitter)
    if depth is not None:
        depth = _jitter_depth(depth, rng, aug, zoom=jitter)
        if ref is not None:
            ref = ref / jitter
    return _network_input(color, depth, modality, depth_norm, ref), kp.astype(np.float32)


class BatchIterator:
    """Deterministic, resumable batches of augmented samples.

    Epoch ``e`` visits the samples in the permutation drawn from ``(seed, e)``; the
    augmentation of the sample at position ``p`` of epoch ``e`` is drawn from
    ``(seed, 1, e, p)``. The data-order state is ``(epoch, position)``.

    Args:
      data: the samples.
      batch_size: samples per batch (epochs are iterated across; a batch may span two).
      seed: data-order seed.
      aug: augmentation config (see :func:`augment_sample`); None disables augmentation.
      modality: "rgbd", "rgb" or "depth".
      epoch, position: the data-order state to start from.
      crop: None for whole images, or (h, w) training windows (:func:`crop_sample`, which
        needs ``aug``) at input scale ``scale``.
      depth_norm: the depth normalisation (:func:`mvpose_jax.detector.inputs.normalize_depth`).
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
        *,
        crop: tuple[int, int] | None = None,
        scale: float | None = None,
        depth_norm: str = "metres",
    ):
        if batch_size < 1:
            raise ValueError(f"BatchIterator: batch_size must be >= 1, got {batch_size}")
        if len(data) == 0:
            raise ValueError("BatchIterator: no samples")
        if crop is not None and aug is None:
            raise ValueError("BatchIterator: training windows (crop) need an augmentation config")
        self.data, self.batch_size, self.seed = data, int(batch_size), int(seed)
        self.aug, self.modality = aug, modality
        self.epoch, self.position = int(epoch), int(position)
        self.crop = None if crop is None else (int(crop[0]), int(crop[1]))
        self.scale = data.scale if scale is None else float(scale)
        self.depth_norm = depth_norm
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
            if self.crop is None:
                x, kp = augment_sample(
                    self.data, idx, rng, self.aug, self.modality, self.depth_norm
                )
            else:
                x, kp = crop_sample(
                    self.data,
                    idx,
                    rng,
                    self.aug,
                    self.modality,
                    self.crop,
                    self.scale,
                    self.depth_norm,
                )
            xs.append(x)
            kps.append(kp)
            self.position += 1
            if self.position >= len(self.data):
                self.epoch, self.position = self.epoch + 1, 0
        return np.stack(xs), np.stack(kps)


class Prefetcher:
    """Builds the batches of a :class:`BatchIterator` ahead, on a background thread.

    The batches and their order are those of the iterator alone (one producer), so a run is
    as deterministic as without prefetching; :meth:`state` is the data-order state after the
    last batch handed out, which is what a checkpoint must store. OpenCV and NumPy release
    the GIL in their loops, so the batch work overlaps the jitted step.

    Args:
      iterator: the batches.
      depth: batches built ahead (>= 1).
    """

    def __init__(self, iterator: BatchIterator, depth: int = 2):
        if depth < 1:
            raise ValueError(f"Prefetcher: depth must be >= 1, got {depth}")
        self._it = iterator
        self._state = iterator.state()
        self._queue: queue.Queue = queue.Queue(maxsize=int(depth))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._produce, daemon=True, name="prefetch")
        self._thread.start()

    def _produce(self):
        try:
            while not self._stop.is_set():
                item = (*self._it.next(), self._it.state())
                while not self._stop.is_set():
                    try:
                        self._queue.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
        except BaseException as e:  # handed to the consumer, raised there
            self._queue.put(e)

    def next(self) -> tuple[np.ndarray, np.ndarray]:
        """The next (images, keypoints), as :meth:`BatchIterator.next` would return them."""
        item = self._queue.get()
        if isinstance(item, BaseException):
            raise item
        images, kps, self._state = item
        return images, kps

    def state(self) -> dict:
        return dict(self._state)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    def __enter__(self) -> Prefetcher:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
