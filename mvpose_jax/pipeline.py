"""The whole method as one function of a multi-view RGB-D frame, and a batch runner.

Stages (paper Sections 3.1–3.3), in order::

    detector   colour + depth of V views → part score maps (V, J, h, w)          [jit]
    pictorial  score maps + depth → per-view skeletons (V, P, J) in 2D and 3D    [jit, vmap V]
    prior      random-forest OR prior keeps plausible room-frame skeletons       [host, sklearn]
    fuse       greedy cross-view merging → initial 3D skeletons + support        [host]
    refine     label-cube energy, exact tree min-sum, coarse to fine             [jit, vmap N]

The jitted stages run as three device programs, each mapped over a batch and split over all
devices with :class:`mvpose_jax.distributed.ShardedMap`: the detector and the pictorial
structures are functions of one view (batched over the views of all frames of a batch), the
refinement a function of one frame (its fused skeletons padded to a fixed number and
vmapped). Every program has one fixed shape, so results do not depend on the number of
devices or on how frames were batched. The
prior and the fusion are host code between them (scikit-learn, data-dependent lists).

Which stages run is decided by the config (``stages.prior``, ``stages.refine``) and by
what the installed package provides (:func:`available_stages`); a result always records
the stages that produced it.

Inputs that are not perfect:

* A view whose colour or depth image is missing (None, or absent on disk) is dropped and
  the frame runs with the views that are present; the result lists ``missing_views`` and
  the supporting views of every skeleton are numbered in the full rig. A frame with no view
  at all is an error.
* Views of one frame must share one image size (the rig's); otherwise :class:`ValueError`
  names the views and sizes.

Outputs per frame (a JSON-serialisable dict, one line of ``results.jsonl``; see
:func:`export_predictions` for the files the evaluation CLI reads):

* ``skeletons``: the 3D skeletons after the last 3D stage that ran; each with
  ``keypoints3D`` (camera-1 frame, mm, 10 × 3), ``keypoints3D_room`` (room frame, mm),
  ``initial3D`` / ``initial3D_room`` (after fusion, before refinement), ``valid`` (10 bools),
  ``score``, ``support`` (number of supporting views) and ``views`` (0-based view indices).
* ``detections2d``: every single-view skeleton with ``view``, ``image_id``, ``keypoints``
  (10 × (u, v, s) in pixels with s the part score), ``score``, ``keypoints3D_room``
  (10 × 3, mm, zeros where ``joint_valid`` is False: no depth at the joint), ``prior``
  (probability, None when the prior did not run) and ``kept`` (passed the prior).
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import os
import pathlib
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mvpose_jax import distributed, geometry
from mvpose_jax.geometry import Rig
from mvpose_jax.skeleton import NUM_JOINTS

STAGES = ("detector", "pictorial", "prior", "fuse", "refine")
RESULTS_NAME = "results.jsonl"

# --------------------------------------------------------------------------- stage discovery

_STAGE_IMPORTS = {
    "detector": (
        ("mvpose_jax.detector", ("load_detector", "prepare_inputs", "scores_from_logits")),
    ),
    "pictorial": (
        ("mvpose_jax.pictorial", ("detect", "load_params")),
        ("mvpose_jax.ops", ("tree_max_product", "tree_backtrack")),
    ),
    "prior": (("mvpose_jax.prior", ("skeleton_features", "AutoContextForest")),),
    "fuse": (("mvpose_jax.multiview.fuse", ("fuse",)),),
    "refine": (
        ("mvpose_jax.multiview.refine", ("refine_batch", "prepare_maps")),
        ("mvpose_jax.ops", ("distance_transform_2d", "masked_median_filter")),
    ),
}


def available_stages() -> dict[str, str | None]:
    """Which stages the installed package provides.

    Returns:
      stage name → None when its modules import with all the names the pipeline uses, else
      the reason it does not (the import error or the missing names).
    """
    out = {}
    for stage, deps in _STAGE_IMPORTS.items():
        reason = None
        for module, names in deps:
            try:
                mod = importlib.import_module(module)
            except Exception as exc:  # noqa: BLE001 - reported, not hidden
                reason = f"{module}: {type(exc).__name__}: {exc}"
                break
            missing = [n for n in names if not hasattr(mod, n)]
            if missing:
                reason = f"{module} lacks {missing}"
                break
        out[stage] = reason
    return out


# --------------------------------------------------------------------------- frame checking


@dataclasses.dataclass
class FrameInput:
    """One frame as the pipeline consumes it, after :func:`check_frame`.

    Attributes:
      frame_id: the multi-view id.
      image_ids: the V' image ids of the views present.
      views: (V',) indices of the present views in the full rig.
      num_views: V, the views of the full rig.
      rig: the rig of the present views (``world_from_ref`` of the full rig).
      color: (V', H, W, 3) uint8.
      depth: (V', H, W) uint16 mm, 0 = no reading.
      missing_views: indices of the dropped views.
    """

    frame_id: str
    image_ids: tuple[int, ...]
    views: tuple[int, ...]
    num_views: int
    rig: Rig
    color: np.ndarray
    depth: np.ndarray
    missing_views: tuple[int, ...] = ()
    day: int = 0


def sub_rig(rig: Rig, views: Sequence[int]) -> Rig:
    """The rig of a subset of views (same reference frame)."""
    idx = np.asarray(list(views), np.int64)
    if idx.size == 0:
        raise ValueError("sub_rig: no views")
    if idx.min() < 0 or idx.max() >= rig.num_views:
        raise ValueError(f"sub_rig: views {idx.tolist()} outside the rig's {rig.num_views}")
    return Rig(jax.tree.map(lambda x: x[idx], rig.cameras), rig.world_from_ref)


def _per_view(images, nv: int, what: str, frame_id: str) -> list:
    if images is None:
        return [None] * nv
    if isinstance(images, np.ndarray):
        if images.shape[0] != nv:
            raise ValueError(f"frame {frame_id}: {what} has {images.shape[0]} views, the rig {nv}")
        return [images[v] for v in range(nv)]
    images = list(images)
    if len(images) != nv:
        raise ValueError(f"frame {frame_id}: {what} has {len(images)} views, the rig {nv}")
    return images


def check_frame(frame, *, color=None, depth=None) -> FrameInput:
    """Validates a frame and drops missing views.

    Args:
      frame: a :class:`mvpose_jax.data.types.MultiViewFrame` (or any object with
        ``frame_id``, ``image_ids``, ``rig``, ``color``, ``depth``).
      color, depth: override the frame's images: (V, ...) arrays or lists of V arrays with
        None for a missing view.

    Returns:
      A :class:`FrameInput` of the present views.

    Raises:
      ValueError: no view has both images; views of different sizes; an image of the wrong
        shape or dtype; colour and depth sizes that differ from each other or from the rig.
    """
    fid = str(frame.frame_id)
    rig = frame.rig
    nv = rig.num_views
    image_ids = tuple(int(i) for i in frame.image_ids)
    if len(image_ids) != nv:
        raise ValueError(f"frame {fid}: {len(image_ids)} image ids for a rig of {nv} views")
    colors = _per_view(frame.color if color is None else color, nv, "color", fid)
    depths = _per_view(frame.depth if depth is None else depth, nv, "depth", fid)
    present, missing = [], []
    sizes = {}
    for v in range(nv):
        c, d = colors[v], depths[v]
        if c is None or d is None:
            missing.append(v)
            continue
        c, d = np.asarray(c), np.asarray(d)
        if c.ndim != 3 or c.shape[-1] != 3:
            raise ValueError(f"frame {fid} view {v}: color must be (H, W, 3), got {c.shape}")
        if d.ndim != 2:
            raise ValueError(f"frame {fid} view {v}: depth must be (H, W), got {d.shape}")
        if c.shape[:2] != d.shape:
            raise ValueError(
                f"frame {fid} view {v}: color {c.shape[:2]} and depth {d.shape} sizes differ"
            )
        if c.dtype != np.uint8:
            raise ValueError(f"frame {fid} view {v}: color must be uint8, got {c.dtype}")
        if d.dtype != np.uint16:
            raise ValueError(
                f"frame {fid} view {v}: depth must be uint16 millimetres, got {d.dtype}"
            )
        sizes[v] = d.shape
        present.append(v)
    if not present:
        raise ValueError(f"frame {fid}: no view has both a color and a depth image")
    if len(set(sizes.values())) > 1:
        raise ValueError(
            f"frame {fid}: views have different image sizes "
            + ", ".join(f"view {v}: {h}x{w}" for v, (h, w) in sizes.items())
        )
    (h, w) = next(iter(sizes.values()))
    if (h, w) != tuple(rig.image_size):
        raise ValueError(
            f"frame {fid}: images are {h}x{w} but the rig's cameras are "
            f"{rig.image_size[0]}x{rig.image_size[1]}"
        )
    color_arr = np.stack([np.asarray(colors[v]) for v in present])
    depth_arr = np.stack([np.asarray(depths[v]) for v in present])
    return FrameInput(
        frame_id=fid,
        image_ids=tuple(image_ids[v] for v in present),
        views=tuple(present),
        num_views=nv,
        rig=rig if not missing else sub_rig(rig, present),
        color=color_arr,
        depth=depth_arr,
        missing_views=tuple(missing),
        day=int(getattr(frame, "day", 0) or 0),
    )


# --------------------------------------------------------------------------- the pipeline


@dataclasses.dataclass
class StageTimes:
    """Wall-clock seconds spent per stage (accumulated over calls)."""

    seconds: dict = dataclasses.field(
        default_factory=lambda: {s: 0.0 for s in ("inputs",) + STAGES}
    )
    frames: int = 0

    def add(self, stage: str, dt: float) -> None:
        self.seconds[stage] = self.seconds.get(stage, 0.0) + float(dt)

    def shares(self) -> dict:
        total = sum(self.seconds.values())
        return {k: (v / total if total > 0 else 0.0) for k, v in self.seconds.items()}


def _tolist(x) -> list:
    return np.asarray(x, np.float64).round(3).tolist()


class Pipeline:
    """The composed method, built from a config (see ``configs/pipeline.py``).

    Args:
      config: the ``ConfigDict`` of ``configs/pipeline.py`` (the whole config; this reads
        ``models``, ``stages``, ``detector``, ``pictorial``, ``prior``, ``fuse``, ``refine``
        and ``runner``).
      detector: a pre-loaded ``(model, detector_config)`` pair replacing ``models.detector``.
      pictorial_params: :class:`mvpose_jax.pictorial.PSParams` replacing ``models.pictorial``.
      forest: a fitted :class:`mvpose_jax.prior.AutoContextForest` replacing ``models.prior``.
      part_lengths: (9,) mean part lengths, mm, per ``skeleton.TREE_EDGES`` edge (the training
        data's, :func:`mvpose_jax.multiview.refine.mean_part_lengths`); default
        ``refine.part_lengths`` of the config, else the refinement's built-in defaults.
      mesh: the device mesh of the batched stages (default: all local devices).

    Call :meth:`run` on a list of frames; :meth:`run_one` on one.
    """

    def __init__(
        self,
        config,
        *,
        detector=None,
        pictorial_params=None,
        forest=None,
        part_lengths=None,
        mesh=None,
    ):
        self.config = config
        avail = available_stages()
        for stage in ("detector", "pictorial", "fuse"):
            if avail[stage] is not None:
                raise ValueError(
                    f"Pipeline: required stage {stage!r} is not available: {avail[stage]}"
                )
        self.use_prior = bool(config.stages.prior)
        self.use_refine = bool(config.stages.refine)
        self.skipped = {}
        if self.use_prior and avail["prior"] is not None:
            self.skipped["prior"] = avail["prior"]
            self.use_prior = False
        if self.use_refine and avail["refine"] is not None:
            self.skipped["refine"] = avail["refine"]
            self.use_refine = False
        if not config.stages.prior:
            self.skipped["prior"] = "disabled by config.stages.prior"
        if not config.stages.refine:
            self.skipped["refine"] = "disabled by config.stages.refine"
        self.mesh = distributed.data_mesh() if mesh is None else mesh
        self.per_device = int(config.runner.get("frames_per_device", 1))
        self.times = StageTimes()
        self._load_models(detector, pictorial_params, forest, part_lengths)
        self._detect = None
        self._pictorial = None
        self._back = None
        self._maps = None

    # ------------------------------------------------------------------ models
    def _load_models(self, detector, pictorial_params, forest, part_lengths):
        from mvpose_jax import detector as det_mod
        from mvpose_jax import pictorial as ps_mod

        cfg = self.config
        if detector is None:
            detector, det_cfg = det_mod.load_detector(resolve_asset(cfg.models.detector))
        else:
            detector, det_cfg = detector
        self.detector_config = det_cfg
        self.modality = str(cfg.detector.modality or _cfg_get(det_cfg, "data.modality", "rgbd"))
        self.scale = float(cfg.detector.scale or _cfg_get(det_cfg, "data.scale", 1.0))
        from flax import nnx

        detector.eval()
        self._det_graph, self._det_state = nnx.split(detector)
        if pictorial_params is None:
            pictorial_params, _ = ps_mod.load_params(resolve_asset(cfg.models.pictorial))
        self.pictorial_params = pictorial_params
        # The score maps' geometry is the detector's: override the input scale, keep the
        # rest of the parameters' own inference settings unless the config changes them.
        overrides = {
            "input_scale": self.scale,
            **{k: v for k, v in dict(cfg.pictorial).items() if v is not None},
        }
        self.pictorial_config = dataclasses.replace(pictorial_params.config, **overrides)
        if self.use_refine:
            from mvpose_jax.detector.inputs import CELL_OFFSET
            from mvpose_jax.detector.model import OUTPUT_STRIDE
            from mvpose_jax.multiview import refine as refine_mod

            # Score cell (r, c) is centred at original pixel ((8c + 3.5) / scale, ...).
            self.energy_config = refine_mod.EnergyConfig(
                stride=OUTPUT_STRIDE / self.scale, offset=CELL_OFFSET / self.scale
            )
            if part_lengths is None:
                part_lengths = (
                    refine_mod.DEFAULT_PART_LENGTHS_MM
                    if not len(cfg.refine.part_lengths)
                    else cfg.refine.part_lengths
                )
            self.part_lengths = np.asarray(part_lengths, np.float32)
            if self.part_lengths.shape != (len(refine_mod.TREE_EDGES),):
                raise ValueError(
                    f"Pipeline: part_lengths must have {len(refine_mod.TREE_EDGES)}"
                    f" values (mm, one per tree edge), got {self.part_lengths.shape}"
                )
        self.forest = None
        if self.use_prior:
            if forest is None and cfg.models.prior:
                from mvpose_jax.prior import AutoContextForest

                forest = AutoContextForest.load(resolve_asset(cfg.models.prior))
            self.forest = forest

    def fingerprint(self, **run_kwargs) -> str:
        """A digest of everything that determines results: the settings of every stage, the
        model parameters, the forest and part lengths, and per-call stage switches."""
        import hashlib
        import pickle

        h = hashlib.sha256()
        cfg = {
            k: v
            for k, v in self.config.to_dict().items()
            if k in ("models", "stages", "detector", "pictorial", "prior", "fuse", "refine")
        }
        cfg["runner.frames_per_device"] = self.per_device
        h.update(json.dumps(cfg, sort_keys=True, default=str).encode())
        h.update(json.dumps(sorted(run_kwargs.items()), default=str).encode())
        h.update(repr(self.pictorial_config).encode())
        for leaf in jax.tree.leaves((self._det_state, self.pictorial_params)):
            h.update(np.ascontiguousarray(np.asarray(leaf)).tobytes())
        if self.use_refine:
            h.update(np.asarray(self.part_lengths, np.float32).tobytes())
        if self.forest is not None and run_kwargs.get("prior", True):
            h.update(pickle.dumps(self.forest.layers_))
        return h.hexdigest()

    def detector_model(self):
        """The detector as an ``nnx.Module`` (eval mode), e.g. for ``predict_scores``."""
        from flax import nnx

        return nnx.merge(self._det_graph, self._det_state)

    def set_forest(self, forest) -> None:
        """Replaces the prior's forest (e.g. one fitted on the training days of a fold)."""
        if forest is not None and not forest.is_fitted:
            raise ValueError("set_forest: the forest is not fitted")
        self.forest = forest

    # ------------------------------------------------------------------ device programs
    def _detector_fn(self):
        """Per view: network input (h, w, C) → part scores (J, h/8, w/8)."""
        from flax import nnx

        from mvpose_jax.detector.model import scores_from_logits

        graph = self._det_graph

        def scores_of(det_state, image):
            logits = nnx.merge(graph, det_state)(image[None])["logits"]
            return scores_from_logits(logits)[0]

        return scores_of

    def _pictorial_fn(self):
        """Per view: scores (J, h, w), depth (H, W), camera → Skeletons2D (P, ...)."""
        from mvpose_jax import pictorial as ps_mod

        ps_config = self.pictorial_config

        def skeletons_of(ps_params, scores, depth, camera):
            return ps_mod.detect(ps_params, scores, depth, camera, config=ps_config)

        return skeletons_of

    def _maps_fn(self):
        """Per frame: score maps and depth → the refinement's prepared maps."""
        from mvpose_jax.multiview import refine as refine_mod

        energy_cfg = self.energy_config
        return lambda scores, depth: refine_mod.prepare_maps(scores, depth, energy_cfg)

    def _refine_fn(self):
        """Per frame: padded skeletons (N, J, 3), valid (N, J), prepared maps, rig → refined.

        The maps are prepared by a program of their own (:meth:`_maps_fn`): compiled into
        one program with the refinement, XLA:CPU ran the pair 1.5-2x slower than apart.
        """
        from mvpose_jax.multiview import refine as refine_mod

        rc = self.config.refine
        lambdas = jnp.asarray(tuple(rc.lambdas), jnp.float32)
        schedule = tuple((int(k), float(step)) for k, step in rc.schedule)
        energy_cfg = self.energy_config
        polish = int(rc.polish_steps)

        def refined(mu, joints, valid, maps, rig):
            res = refine_mod.refine_batch(
                joints,
                valid,
                maps,
                rig,
                lambdas,
                part_lengths=mu,
                schedule=schedule,
                config=energy_cfg,
                polish_steps=polish,
            )
            return res.joints, res.energy, res.initial_energy

        return refined

    # ------------------------------------------------------------------ stages
    def run_one(self, frame, **kw) -> dict:
        """Runs the pipeline on one frame; see :meth:`run`."""
        return self.run([frame], **kw)[0]

    def run(
        self, frames: Sequence, *, prior: bool | None = None, refine: bool | None = None
    ) -> list[dict]:
        """Runs the pipeline on frames (batched over devices where shapes agree).

        Args:
          frames: :class:`MultiViewFrame` or :class:`FrameInput` objects with images.
          prior, refine: switch those stages off (False) for this call; None keeps the
            config's choice. (They cannot be switched on when the config or the installed
            package leaves them out.)

        Returns:
          One result dict per frame, in order (format in the module docstring).

        Raises:
          ValueError: the prior is on but no forest was loaded or set.
        """
        saved = (self.use_prior, self.use_refine)
        if prior is not None:
            self.use_prior = self.use_prior and bool(prior)
        if refine is not None:
            self.use_refine = self.use_refine and bool(refine)
        try:
            if self.use_prior and self.forest is None:
                raise ValueError(
                    "Pipeline: the prior is on but has no forest (set "
                    "models.prior, call set_forest, or run with prior=False)"
                )
            return self._run(frames)
        finally:
            self.use_prior, self.use_refine = saved

    def _run(self, frames: Sequence) -> list[dict]:
        t0 = time.perf_counter()
        inputs = [f if isinstance(f, FrameInput) else check_frame(f) for f in frames]
        self.times.add("inputs", time.perf_counter() - t0)
        results: list[dict | None] = [None] * len(inputs)
        groups: dict[tuple, list[int]] = {}
        for i, fi in enumerate(inputs):
            groups.setdefault((fi.color.shape, fi.views), []).append(i)
        for idx in groups.values():
            for i, res in zip(idx, self._run_group([inputs[i] for i in idx])):
                results[i] = res
        self.times.frames += len(inputs)
        return results

    def _run_group(self, inputs: list[FrameInput]) -> list[dict]:
        from mvpose_jax import detector as det_mod

        # The detector and the pictorial structures work view by view: their device programs
        # take one view each, so their shapes do not depend on the number of views.
        t0 = time.perf_counter()
        nv = len(inputs[0].views)
        images = np.concatenate(
            [det_mod.prepare_inputs(fi.color, fi.depth, self.modality, self.scale) for fi in inputs]
        )
        depth_views = np.concatenate([fi.depth for fi in inputs])
        cameras = jax.tree.map(
            lambda *xs: np.concatenate([np.asarray(x) for x in xs]),
            *[fi.rig.cameras for fi in inputs],
        )
        self.times.add("inputs", time.perf_counter() - t0)

        t0 = time.perf_counter()
        if self._detect is None:
            self._detect = distributed.ShardedMap(
                self._detector_fn(), (None, 0), mesh=self.mesh, per_device=self.per_device
            )
        scores_views = self._detect(self._det_state, images)
        self.times.add("detector", time.perf_counter() - t0)

        t0 = time.perf_counter()
        if self._pictorial is None:
            self._pictorial = distributed.ShardedMap(
                self._pictorial_fn(), (None, 0, 0, 0), mesh=self.mesh, per_device=self.per_device
            )
        sk_views = self._pictorial(self.pictorial_params, scores_views, depth_views, cameras)
        self.times.add("pictorial", time.perf_counter() - t0)

        nf = len(inputs)
        scores = scores_views.reshape((nf, nv) + scores_views.shape[1:])
        depth = depth_views.reshape((nf, nv) + depth_views.shape[1:])
        sk = jax.tree.map(lambda x: x.reshape((nf, nv) + x.shape[1:]), sk_views)

        per_frame = []
        for b, fi in enumerate(inputs):
            per_frame.append(self._host_stages(fi, jax.tree.map(lambda x, b=b: x[b], sk)))

        if self.use_refine:
            t0 = time.perf_counter()
            self._refine_group(inputs, per_frame, scores, depth)
            self.times.add("refine", time.perf_counter() - t0)
        return [self._finish(fi, pf) for fi, pf in zip(inputs, per_frame)]

    def _host_stages(self, fi: FrameInput, sk) -> dict:
        """Prior and fusion for one frame (host)."""
        from mvpose_jax.data.types import Skeleton3D
        from mvpose_jax.multiview.fuse import fuse

        t0 = time.perf_counter()
        valid = np.asarray(sk.valid, bool)  # (V', P)
        uv = np.asarray(sk.uv, np.float64)
        xyz = np.asarray(sk.xyz_cam, np.float64)
        jvalid = np.asarray(sk.joint_valid, bool)
        part_scores = np.asarray(sk.part_scores, np.float64)
        score = np.asarray(sk.score, np.float64)
        room = np.zeros_like(xyz)
        for v in range(len(fi.views)):
            room[v] = np.asarray(geometry.camera_to_world(fi.rig.camera(v), xyz[v]))
        dets = []
        for v in range(len(fi.views)):
            for p in np.flatnonzero(valid[v]):
                dets.append((v, int(p)))
        self.times.add("pictorial", time.perf_counter() - t0)

        t0 = time.perf_counter()
        prob = np.full(len(dets), np.nan)
        keep = np.ones(len(dets), bool)
        if self.use_prior and dets:
            from mvpose_jax.prior import skeleton_features

            J = np.stack([room[v, p] for v, p in dets])
            M = np.stack([jvalid[v, p] for v, p in dets])
            S = np.array([score[v, p] for v, p in dets])
            feats = skeleton_features(J, M, S)
            layer = int(self.config.prior.layer) or None
            prob = np.asarray(self.forest.predict_proba(feats, layer=layer), np.float64)
            keep = prob >= float(self.config.prior.threshold)
        self.times.add("prior", time.perf_counter() - t0)

        t0 = time.perf_counter()
        per_view = [[] for _ in fi.views]
        for k, (v, p) in enumerate(dets):
            if keep[k]:
                per_view[v].append(
                    Skeleton3D(
                        joints=room[v, p], valid=jvalid[v, p], score=float(score[v, p]), views=(v,)
                    )
                )
        fused = fuse(per_view, threshold_mm=float(self.config.fuse.threshold_mm))
        self.times.add("fuse", time.perf_counter() - t0)

        det_records = []
        for k, (v, p) in enumerate(dets):
            kp = np.concatenate([uv[v, p], part_scores[v, p][:, None]], axis=1)
            det_records.append(
                {
                    "view": int(fi.views[v]),
                    "image_id": int(fi.image_ids[v]),
                    "keypoints": _tolist(kp.reshape(-1)),
                    "score": float(score[v, p]),
                    "keypoints3D_room": _tolist(
                        np.where(jvalid[v, p][:, None], room[v, p], 0.0).reshape(-1)
                    ),
                    "joint_valid": [bool(x) for x in jvalid[v, p]],
                    "prior": None if np.isnan(prob[k]) else float(prob[k]),
                    "kept": bool(keep[k]),
                }
            )
        fused_j = np.array([np.asarray(f.joints, np.float64) for f in fused]).reshape(
            -1, NUM_JOINTS, 3
        )
        fused_v = np.array([np.asarray(f.valid, bool) for f in fused]).reshape(-1, NUM_JOINTS)
        return {
            "detections2d": det_records,
            "fused": fused,
            "initial_room": fused_j,
            "valid": fused_v,
            "refined_room": None,
            "energy": None,
        }

    def _refine_group(self, inputs, per_frame, scores, depth) -> None:
        """Refines the fused skeletons of every frame of a group (one sharded program)."""
        n_max = int(self.config.refine.max_skeletons)
        if self._back is None:
            self._maps = distributed.ShardedMap(
                self._maps_fn(), (0, 0), mesh=self.mesh, per_device=self.per_device
            )
            self._back = distributed.ShardedMap(
                self._refine_fn(), (None, 0, 0, 0, 0), mesh=self.mesh, per_device=self.per_device
            )
        todo = [b for b, pf in enumerate(per_frame) if len(pf["fused"])]
        if not todo:
            return
        # A frame with more fused skeletons than one program holds runs in several rows.
        rows = []
        for b in todo:
            n = len(per_frame[b]["fused"])
            for start in range(0, n, n_max):
                rows.append((b, start, min(n, start + n_max)))
        J = np.zeros((len(rows), n_max, NUM_JOINTS, 3), np.float32)
        M = np.zeros((len(rows), n_max, NUM_JOINTS), bool)
        for r, (b, s, e) in enumerate(rows):
            J[r, : e - s] = per_frame[b]["initial_room"][s:e]
            M[r, : e - s] = per_frame[b]["valid"][s:e]
            # Padding rows repeat the first skeleton so the solver never sees an empty one.
            J[r, e - s :] = per_frame[b]["initial_room"][s]
            M[r, e - s :] = per_frame[b]["valid"][s]
        rb = [b for b, _, _ in rows]
        rigs = distributed.stack_trees([inputs[b].rig for b in rb])
        # Maps once per frame (a frame of several rows reuses its own).
        frame_maps = self._maps(np.asarray(scores)[todo], depth[todo])
        slot = {b: i for i, b in enumerate(todo)}
        maps = jax.tree.map(lambda x: x[[slot[b] for b in rb]], frame_maps)
        out_j, out_e, _ = self._back(jnp.asarray(self.part_lengths), J, M, maps, rigs)
        for b in todo:
            per_frame[b]["refined_room"] = np.zeros_like(per_frame[b]["initial_room"])
            per_frame[b]["energy"] = np.zeros(len(per_frame[b]["fused"]))
        for r, (b, s, e) in enumerate(rows):
            per_frame[b]["refined_room"][s:e] = out_j[r, : e - s]
            per_frame[b]["energy"][s:e] = out_e[r, : e - s]

    def _finish(self, fi: FrameInput, pf: dict) -> dict:
        rig = fi.rig
        init = pf["initial_room"]
        final = pf["refined_room"] if pf["refined_room"] is not None else init
        init_ref = np.asarray(geometry.world_to_ref(rig, init.astype(np.float32)), np.float64)
        final_ref = np.asarray(geometry.world_to_ref(rig, final.astype(np.float32)), np.float64)
        skeletons = []
        for n, f in enumerate(pf["fused"]):
            valid = pf["valid"][n]
            views = tuple(int(fi.views[v]) for v in f.views)
            skeletons.append(
                {
                    "keypoints3D": _tolist(np.where(valid[:, None], final_ref[n], 0.0).reshape(-1)),
                    "keypoints3D_room": _tolist(
                        np.where(valid[:, None], final[n], 0.0).reshape(-1)
                    ),
                    "initial3D": _tolist(np.where(valid[:, None], init_ref[n], 0.0).reshape(-1)),
                    "initial3D_room": _tolist(np.where(valid[:, None], init[n], 0.0).reshape(-1)),
                    "valid": [bool(x) for x in valid],
                    "score": float(f.score),
                    "support": int(f.num_support),
                    "views": list(views),
                    "energy": None if pf["energy"] is None else float(pf["energy"][n]),
                }
            )
        stages = ["detector", "pictorial"] + (["prior"] if self.use_prior else []) + ["fuse"]
        stages += (
            ["refine"]
            if pf["refined_room"] is not None or (self.use_refine and not pf["fused"])
            else []
        )
        return {
            "frame_id": fi.frame_id,
            "image_ids": [int(i) for i in fi.image_ids],
            "views": list(fi.views),
            "missing_views": list(fi.missing_views),
            "day": fi.day,
            "stages": stages,
            "skeletons": skeletons,
            "detections2d": pf["detections2d"],
        }


def _cfg_get(cfg, dotted: str, default):
    cur = cfg
    for key in dotted.split("."):
        try:
            cur = cur[key]
        except (KeyError, TypeError, AttributeError):
            return default
    return cur


def load_config(path, variant: str | None = None):
    """Loads ``get_config(variant)`` of a config file (``configs/<name>.py``).

    The experiments use absl's ``config_flags``; this is the same for notebooks and tests.
    ``path`` may carry the variant after a colon (``"configs/pipeline.py:smoke"``).
    """
    import importlib.util

    path = str(path)
    if variant is None and ":" in pathlib.Path(path).name:
        path, variant = path.rsplit(":", 1)
    p = pathlib.Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"config file not found: {p}")
    spec = importlib.util.spec_from_file_location(f"_mvpose_config_{p.stem}", p)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.get_config(variant)


def resolve_asset(path: str) -> str:
    """A model path: as given when it exists, else relative to the installed package."""
    if not path:
        raise ValueError("resolve_asset: empty model path")
    p = pathlib.Path(path).expanduser()
    if p.exists():
        return str(p)
    pkg = pathlib.Path(__file__).resolve().parent
    for cand in (pkg / path, pkg.parent / path):
        if cand.exists():
            return str(cand)
    raise FileNotFoundError(
        f"model file or folder {path!r} not found (looked in the current folder and in {pkg})"
    )


# --------------------------------------------------------------------------- batch runner


def read_results(path) -> tuple[list[dict], int]:
    """Reads a results JSONL file, tolerating a torn last line.

    Returns:
      (the records of complete lines, the byte length of the complete prefix). A line that
      is not complete JSON (a run killed while writing it) ends the readable part.
    """
    path = pathlib.Path(path)
    if not path.exists():
        return [], 0
    data = path.read_bytes()
    records, good = [], 0
    pos = 0
    while pos < len(data):
        nl = data.find(b"\n", pos)
        if nl < 0:
            break
        line = data[pos:nl]
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            break
        if not isinstance(rec, dict) or "frame_id" not in rec:
            break
        records.append(rec)
        pos = nl + 1
        good = pos
    return records, good


class ResultsWriter:
    """Appends one JSON line per finished frame, durably (flush + fsync per line).

    Opening an existing file keeps its complete lines and cuts a torn last line, so a run
    killed at any point resumes from exactly the frames it had finished.
    """

    def __init__(self, path):
        self.path = pathlib.Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        records, good = read_results(self.path)
        self.done = {r["frame_id"] for r in records}
        if self.path.exists() and self.path.stat().st_size != good:
            with open(self.path, "r+b") as f:
                f.truncate(good)
                f.flush()
                os.fsync(f.fileno())
        self._f = open(self.path, "ab")

    def write(self, record: dict) -> None:
        line = json.dumps(record, separators=(",", ":")).encode() + b"\n"
        self._f.write(line)
        self._f.flush()
        os.fsync(self._f.fileno())
        self.done.add(record["frame_id"])

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


@dataclasses.dataclass
class RunSummary:
    """What a batch run did."""

    results_path: str
    frames_total: int
    frames_done_before: int
    frames_run: int
    seconds: float
    errors: list = dataclasses.field(default_factory=list)


def run_batch(
    process: Callable[[list[Any]], list[dict]],
    frame_ids: Sequence[str],
    load: Callable[[str], Any],
    results_path,
    *,
    batch_size: int = 1,
    progress: bool = True,
    desc: str = "frames",
    max_frames: int | None = None,
    on_error: str = "raise",
) -> RunSummary:
    """Runs ``process`` over frames in batches, one durable JSON line per finished frame.

    Frames already in ``results_path`` are skipped (resume by frame id); the rest are loaded
    with ``load(frame_id)``, processed ``batch_size`` at a time, and written in input order
    as soon as their batch finishes.

    Args:
      process: list of loaded frames → list of result dicts (each with ``frame_id``).
      frame_ids: the frames to have results for, in order.
      load: frame id → frame.
      results_path: the JSONL file (created or continued).
      batch_size: frames per call of ``process``.
      max_frames: stop after this many newly processed frames (None = all).
      on_error: "raise" stops at the first failing frame (finished frames stay written);
        "record" writes ``{"frame_id", "error"}`` for a frame that fails to load and goes on.

    Returns:
      A :class:`RunSummary`.
    """
    if on_error not in ("raise", "record"):
        raise ValueError(f"run_batch: on_error must be 'raise' or 'record', got {on_error!r}")
    if batch_size < 1:
        raise ValueError(f"run_batch: batch_size must be >= 1, got {batch_size}")
    frame_ids = [str(f) for f in frame_ids]
    if len(set(frame_ids)) != len(frame_ids):
        raise ValueError("run_batch: frame ids are not unique")
    t0 = time.perf_counter()
    errors = []
    with ResultsWriter(results_path) as writer:
        before = len(writer.done & set(frame_ids))
        todo = [f for f in frame_ids if f not in writer.done]
        if max_frames is not None:
            todo = todo[: max(0, int(max_frames))]
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(
                total=len(frame_ids), initial=before, desc=desc, unit="frame", dynamic_ncols=True
            )
        run = 0
        try:
            for start in range(0, len(todo), batch_size):
                ids = todo[start : start + batch_size]
                frames, ok_ids = [], []
                for fid in ids:
                    try:
                        frames.append(load(fid))
                        ok_ids.append(fid)
                    except Exception as exc:
                        if on_error == "raise":
                            raise
                        err = f"{type(exc).__name__}: {exc}"
                        errors.append((fid, err))
                        writer.write({"frame_id": fid, "error": err})
                out = process(frames) if frames else []
                if len(out) != len(frames):
                    raise RuntimeError(
                        f"run_batch: process returned {len(out)} results for {len(frames)} frames"
                    )
                for fid, rec in zip(ok_ids, out):
                    if str(rec.get("frame_id")) != fid:
                        raise RuntimeError(
                            f"run_batch: result for {rec.get('frame_id')!r} "
                            f"where {fid!r} was expected"
                        )
                    writer.write(rec)
                run += len(ids)
                if bar is not None:
                    bar.update(len(ids))
        finally:
            if bar is not None:
                bar.close()
    return RunSummary(
        str(results_path), len(frame_ids), before, run, time.perf_counter() - t0, errors
    )


# --------------------------------------------------------------------------- exports


def export_predictions(records: Iterable[dict], out_dir) -> dict[str, str]:
    """Writes the files the evaluation CLI and other tools read.

    Files (in ``out_dir``):
      predictions3d.json: the final 3D skeletons, the ``errors3d`` / ``detect3d`` format —
        a list of {"image_ids": multi-view id, "keypoints3D": 10 × (X, Y, Z) flat, mm,
        camera-1 frame, "score", "support"} (plus "valid").
      predictions3d_initial.json: the same for the fused skeletons before refinement.
      detections2d.json: every single-view skeleton as a COCO-style keypoint result
        {"image_id", "score", "keypoints": 10 × (u, v, s) flat} — the ``pck2d`` format.
      skeletons_room.json: per frame, the final skeletons in the room frame with support
        and views.

    Returns:
      name → path of every file written.
    """
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    final, initial, dets, room = [], [], [], []
    for rec in sorted(records, key=lambda r: r["frame_id"]):
        if "error" in rec:
            continue
        fid = rec["frame_id"]
        frame_room = []
        for s in rec["skeletons"]:
            base = {
                "image_ids": fid,
                "score": s["score"],
                "support": s["support"],
                "valid": s["valid"],
            }
            final.append({**base, "keypoints3D": s["keypoints3D"]})
            initial.append({**base, "keypoints3D": s["initial3D"]})
            frame_room.append(
                {
                    "keypoints3D": s["keypoints3D_room"],
                    "valid": s["valid"],
                    "score": s["score"],
                    "support": s["support"],
                    "views": s["views"],
                }
            )
        room.append(
            {
                "frame_id": fid,
                "image_ids": rec["image_ids"],
                "missing_views": rec.get("missing_views", []),
                "skeletons": frame_room,
            }
        )
        for d in rec["detections2d"]:
            dets.append(
                {
                    "image_id": d["image_id"],
                    "category_id": 1,
                    "score": d["score"],
                    "keypoints": d["keypoints"],
                    "prior": d.get("prior"),
                    "kept": d.get("kept", True),
                }
            )
    paths = {}
    for name, obj in (
        ("predictions3d", final),
        ("predictions3d_initial", initial),
        ("detections2d", dets),
        ("skeletons_room", room),
    ):
        p = out_dir / f"{name}.json"
        tmp = p.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(obj))
        os.replace(tmp, p)
        paths[name] = str(p)
    return paths


# --------------------------------------------------------------------------- datasets


def open_dataset(annotations: str, root: str = "", days: Sequence[int] = ()):
    """Opens an MVOR-layout dataset for the pipeline.

    Args:
      annotations: the annotation JSON.
      root: the image root (the folder holding ``dayN/``); "" = the folder above the JSON's
        folder (MVOR's and the synthetic generator's layout, ``ROOT/annotations/x.json``).
      days: keep only these recording days (empty = all).

    Raises:
      FileNotFoundError: the annotation file or the image root does not exist.
      ValueError: the dataset (or the selected days) has no frames.
    """
    from mvpose_jax.data.mvor import load_mvor

    if not annotations:
        raise ValueError("no annotation file given (set data.annotations)")
    ann = pathlib.Path(annotations).expanduser()
    if not ann.is_file():
        raise FileNotFoundError(f"annotation file not found: {ann}")
    root_p = pathlib.Path(root).expanduser() if root else ann.resolve().parent.parent
    if not root_p.is_dir():
        raise FileNotFoundError(f"image root not found: {root_p}")
    ds = load_mvor(ann, root=root_p)
    if days:
        ds = ds.split([int(d) for d in days])
    if len(ds) == 0:
        what = f" on days {list(days)}" if days else ""
        raise ValueError(f"{ann}: the recording has no frames{what}")
    return ds


def load_frame(dataset, frame_id: str) -> FrameInput:
    """Loads one frame's images for the pipeline; a view whose PNG is missing is dropped.

    Raises:
      ValueError: no view of the frame has both images, or views differ in size.
    """
    from mvpose_jax.data.types import MultiViewFrame

    ids = dataset.image_ids_of(frame_id)
    colors, depths = [], []
    for iid in ids:
        try:
            c = dataset.load_color(iid)
            d = dataset.load_depth(iid)
        except FileNotFoundError:
            c = d = None
        colors.append(c)
        depths.append(d)
    frame = MultiViewFrame(
        frame_id=frame_id,
        image_ids=ids,
        day=dataset.day_of(frame_id),
        rig=dataset.rig_for(frame_id),
    )
    return check_frame(frame, color=colors, depth=depths)


def results_path(
    out_dir, process_index: int | None = None, process_count: int | None = None
) -> pathlib.Path:
    """``out_dir/results.jsonl``, or ``results.p<i>.jsonl`` when several processes run."""
    pc = jax.process_count() if process_count is None else process_count
    pi = jax.process_index() if process_index is None else process_index
    name = RESULTS_NAME if pc == 1 else f"results.p{pi}.jsonl"
    return pathlib.Path(out_dir) / name


def collect_results(out_dir) -> list[dict]:
    """All complete records of every results file in ``out_dir``, sorted by frame id.

    A frame written by several files (a run repeated with another process count) is taken
    once, from the first file in name order.
    """
    seen, out = set(), []
    for p in sorted(pathlib.Path(out_dir).glob("results*.jsonl")):
        for rec in read_results(p)[0]:
            if rec["frame_id"] not in seen:
                seen.add(rec["frame_id"])
                out.append(rec)
    return sorted(out, key=lambda r: r["frame_id"])


def run_dataset(
    pipeline: Pipeline,
    dataset,
    out_dir,
    *,
    frame_ids: Sequence[str] | None = None,
    resume: bool = True,
    progress: bool = True,
    batch_frames: int | None = None,
    max_frames: int | None = None,
    on_error: str = "record",
    **run_kwargs,
) -> RunSummary:
    """Runs the pipeline over a dataset's frames, durably and resumably.

    Each process (``jax.process_count()`` > 1 under ``jax.distributed``) takes every
    P-th frame and writes its own results file; see :func:`results_path`.

    Args:
      pipeline: the :class:`Pipeline`.
      dataset: an ``MVORDataset`` with an image root.
      out_dir: where ``results*.jsonl`` go.
      frame_ids: the frames (default: all of the dataset's).
      resume: keep and skip frames already in the results file; False starts afresh.
      batch_frames: frames per device call (default ``config.runner.batch_frames``).
      max_frames: stop after this many newly processed frames.
      on_error: "record" writes an error line for a frame that cannot be loaded (every view
        missing, unreadable PNG) and goes on; "raise" stops.
      run_kwargs: passed to :meth:`Pipeline.run` (``prior=False``, ``refine=False``).

    Returns:
      The :class:`RunSummary` of this process.
    """
    ids = list(dataset.frame_ids if frame_ids is None else frame_ids)
    if not ids:
        raise ValueError("run_dataset: no frames to run (an empty recording)")
    ids = distributed.process_shard(ids)
    path = results_path(out_dir)
    if not resume and path.exists():
        path.unlink()
    # Results of other models or settings are never mixed into a resumed run: a results file
    # written under another fingerprint is moved aside and the run starts afresh.
    fp = pipeline.fingerprint(**run_kwargs)
    info_path = path.with_name(path.stem + ".info.json")
    if path.exists():
        old = json.loads(info_path.read_text()).get("fingerprint") if info_path.exists() else None
        if old != fp:
            stale = path.with_name(f"{path.stem}.stale-{(old or 'unknown')[:8]}.jsonl.old")
            os.replace(path, stale)
            print(
                f"[pipeline] {path} was written by other models or settings; moved to "
                f"{stale.name}, starting afresh"
            )
    path.parent.mkdir(parents=True, exist_ok=True)
    info_path.write_text(json.dumps({"fingerprint": fp, "run": run_kwargs}))
    bs = int(batch_frames or pipeline.config.runner.batch_frames)
    process = (lambda frames: pipeline.run(frames, **run_kwargs)) if run_kwargs else pipeline.run
    return run_batch(
        process,
        ids,
        lambda fid: load_frame(dataset, fid),
        path,
        batch_size=bs,
        progress=progress,
        max_frames=max_frames,
        on_error=on_error,
        desc="pipeline",
    )
