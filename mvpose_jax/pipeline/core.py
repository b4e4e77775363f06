"""The pipeline: the five stages composed into one function of multi-view RGB-D frames."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from mvpose_jax import detector as det_mod
from mvpose_jax import distributed, geometry
from mvpose_jax import pictorial as ps_mod
from mvpose_jax.data.types import Skeleton3D
from mvpose_jax.detector.inputs import CELL_OFFSET
from mvpose_jax.detector.model import OUTPUT_STRIDE, forward_outputs, scores_from_logits
from mvpose_jax.multiview import associate
from mvpose_jax.multiview import refine as refine_mod
from mvpose_jax.multiview.fuse import fuse
from mvpose_jax.pipeline.assets import resolve_asset
from mvpose_jax.pipeline.frames import FrameInput, check_frame
from mvpose_jax.prior import AutoContextForest, skeleton_features
from mvpose_jax.skeleton import NUM_JOINTS

__all__ = ["STAGES", "Pipeline", "StageTimes", "refine_rows", "score_map_energy_config"]

STAGES = ("detector", "pictorial", "prior", "fuse", "refine")


def score_map_energy_config(scale: float, **settings) -> refine_mod.EnergyConfig:
    """The refinement's reading of detector score maps made at input ``scale``.

    Score cell (r, c) is centred at original-image pixel ((8c + 3.5) / scale,
    (8r + 3.5) / scale): the detector's stride and cell offset in original pixels.
    ``settings`` are further :class:`~mvpose_jax.multiview.energy.EnergyConfig` fields
    (None values are left at their defaults).
    """
    extra = {k: (tuple(v) if isinstance(v, list) else v) for k, v in settings.items()}
    return refine_mod.EnergyConfig(
        stride=OUTPUT_STRIDE / scale,
        offset=CELL_OFFSET / scale,
        **{k: v for k, v in extra.items() if v is not None},
    )


@dataclasses.dataclass(frozen=True)
class _Stages:
    """The optional stages one call of :meth:`Pipeline.run` runs."""

    prior: bool
    refine: bool


@dataclasses.dataclass
class StageTimes:
    """Wall-clock seconds spent per stage (accumulated over calls)."""

    seconds: dict = dataclasses.field(
        default_factory=lambda: {s: 0.0 for s in ("inputs",) + STAGES}
    )

    def add(self, stage: str, dt: float) -> None:
        self.seconds[stage] = self.seconds.get(stage, 0.0) + float(dt)


def check_row_sizes(sizes) -> tuple[int, ...]:
    """``config.refine.row_sizes`` as a tuple of increasing positive ints (ValueError
    naming the key otherwise)."""
    where = "config.refine.row_sizes"
    try:
        out = tuple(int(w) for w in sizes)
    except (TypeError, ValueError):
        raise ValueError(f"{where} must be a sequence of ints, got {sizes!r}") from None
    if not out or any(w < 1 for w in out) or any(a >= b for a, b in zip(out, out[1:])):
        raise ValueError(f"{where} must be increasing positive ints, got {sizes!r}")
    return out


def refine_rows(counts: dict[int, int], sizes: Sequence[int]) -> list[tuple[int, int, int, int]]:
    """How the refinement packs each frame's fused skeletons into programs.

    A frame of ``n`` skeletons fills rows of the largest width while more than it remain,
    and the rest one row of the smallest width that holds them, so the solver's work follows
    the count instead of a fixed padding, and a frame's rows depend on the frame alone (its
    results do not change with the frames batched beside it).

    Args:
      counts: {frame index: number of fused skeletons (> 0)}.
      sizes: increasing row widths (:func:`check_row_sizes`).

    Returns:
      (frame, first skeleton, end skeleton, row width) per row, frame by frame.
    """
    widest = sizes[-1]
    rows = []
    for b, n in counts.items():
        start = 0
        while n - start > widest:
            rows.append((b, start, start + widest, widest))
            start += widest
        rows.append((b, start, n, next(w for w in sizes if w >= n - start)))
    return rows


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

    Call :meth:`run` on a list of frames; :meth:`run_one` on one. ``model_paths`` says which
    file each model ("detector", "pictorial", "prior") was loaded from (None for one passed
    in or set later); ``skipped`` which stages and terms are off, and why (e.g. the 3DPS limb
    term with a detector that has no limb head).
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
        self.use_prior = bool(config.stages.prior)
        self.use_refine = bool(config.stages.refine)
        self.skipped = {}
        if not self.use_prior:
            self.skipped["prior"] = "disabled by config.stages.prior"
        if not self.use_refine:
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
        cfg = self.config
        # Where each model came from (None: passed in as an object), e.g. to check that a
        # saved prior was fitted on this detector's skeletons (prior_model_mismatch).
        self.model_paths = {"detector": None, "pictorial": None, "prior": None}
        if detector is None:
            self.model_paths["detector"] = resolve_asset(cfg.models.detector)
            detector, det_cfg = det_mod.load_detector(self.model_paths["detector"])
        else:
            detector, det_cfg = detector
        self.detector_config = det_cfg
        self.modality = str(cfg.detector.modality or _cfg_get(det_cfg, "data.modality", "rgbd"))
        self.scale = float(cfg.detector.scale or _cfg_get(det_cfg, "data.scale", 1.0))
        self.depth_norm = str(_cfg_get(det_cfg, "data.depth_norm", "metres") or "metres")
        detector.eval()
        self.detector_has_limbs = getattr(detector, "limb_head", None) is not None
        self._det_graph, self._det_state = nnx.split(detector)
        if pictorial_params is None:
            self.model_paths["pictorial"] = resolve_asset(cfg.models.pictorial)
            pictorial_params, _ = ps_mod.load_params(self.model_paths["pictorial"])
        self.pictorial_params = pictorial_params
        # The score maps' geometry is the detector's: override the input scale, keep the
        # rest of the parameters' own inference settings unless the config changes them.
        overrides = {
            "input_scale": self.scale,
            **{k: v for k, v in dict(cfg.pictorial).items() if v is not None},
        }
        self.pictorial_config = dataclasses.replace(pictorial_params.config, **overrides)
        if not self.uses_limb_fields:
            why = (
                "the detector has no limb head"
                if not self.detector_has_limbs
                else "the pictorial parameters have no limb weights"
            )
            self.skipped["limb term"] = why
            logging.info("Pipeline: the 3DPS limb term is off (%s)", why)
        if self.use_refine:
            self.row_sizes = check_row_sizes(cfg.refine.row_sizes)
            self.energy_config = score_map_energy_config(
                self.scale, **dict(cfg.refine.get("energy", {}))
            )
            if part_lengths is None:
                part_lengths = (
                    refine_mod.DEFAULT_PART_LENGTHS_MM
                    if not len(cfg.refine.part_lengths)
                    else cfg.refine.part_lengths
                )
            self.set_part_lengths(part_lengths)
        self.forest = None
        if self.use_prior:
            if forest is None and cfg.models.prior:
                self.model_paths["prior"] = resolve_asset(cfg.models.prior)
                forest = AutoContextForest.load(self.model_paths["prior"])
            self.forest = forest

    def fingerprint(self, **run_kwargs) -> str:
        """A digest of everything that determines results: the settings of every stage, the
        model parameters, the forest and part lengths, and per-call stage switches."""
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
            h.update(self.forest.digest().encode())
        return h.hexdigest()

    def detector_model(self):
        """The detector as an ``nnx.Module`` (eval mode), e.g. for ``predict_scores``."""
        return nnx.merge(self._det_graph, self._det_state)

    def set_forest(self, forest) -> None:
        """Replaces the prior's forest (e.g. one fitted on the training days of a fold)."""
        if forest is not None and not forest.is_fitted:
            raise ValueError("set_forest: the forest is not fitted")
        self.forest = forest
        self.model_paths["prior"] = None

    def set_part_lengths(self, part_lengths) -> None:
        """Replaces the refinement's mean part lengths: (9,) mm, one per ``TREE_EDGES`` edge
        (e.g. those of the training data, :func:`mvpose_jax.pipeline.gt_part_lengths`)."""
        lengths = np.asarray(part_lengths, np.float32)
        if lengths.shape != (len(refine_mod.TREE_EDGES),):
            raise ValueError(
                f"Pipeline: part_lengths must have {len(refine_mod.TREE_EDGES)}"
                f" values (mm, one per tree edge), got {lengths.shape}"
            )
        self.part_lengths = lengths

    # ------------------------------------------------------------------ device programs
    @property
    def uses_limb_fields(self) -> bool:
        """Whether the single-view stage has the limb term: the detector has the limb head
        and the pictorial parameters have non-zero limb weights (otherwise the fields are
        neither computed nor read)."""
        return bool(self.detector_has_limbs and self.pictorial_params.limb_on)

    def _detector_fn(self):
        """Per view: network input (h, w, C) → {"scores": (J, h/8, w/8)} and, with the limb
        term, {"limb_fields": (E, 2, h/8, w/8)}."""
        graph = self._det_graph
        limbs = self.uses_limb_fields

        def outputs_of(det_state, image):
            out = forward_outputs(graph, (det_state,), image[None])
            res = {"scores": scores_from_logits(out["logits"])[0]}
            if limbs:
                res["limb_fields"] = out["limb_fields"][0]
            return res

        return outputs_of

    def _pictorial_fn(self):
        """Per view: scores (J, h, w), depth (H, W), camera, limb fields or None →
        Skeletons2D (P, ...)."""
        ps_config = self.pictorial_config

        def skeletons_of(ps_params, scores, depth, camera, fields):
            return ps_mod.detect(
                ps_params, scores, depth, camera, config=ps_config, limb_fields=fields
            )

        return skeletons_of

    def _maps_fn(self):
        """Per frame: score maps and depth → the refinement's prepared maps."""
        energy_cfg = self.energy_config
        return lambda scores, depth: refine_mod.prepare_maps(scores, depth, energy_cfg)

    def refine_settings(self) -> refine_mod.RefineSettings:
        """The refinement's :class:`~mvpose_jax.multiview.refine.RefineSettings` of this
        pipeline: ``config.refine``'s schedule and polish steps, the energy's reading of the
        detector's score maps, the current part lengths."""
        rc = self.config.refine
        return refine_mod.RefineSettings(
            part_lengths=self.part_lengths,
            schedule=tuple((int(k), float(step)) for k, step in rc.schedule),
            config=self.energy_config,
            polish_steps=int(rc.polish_steps),
            association=associate.from_config(rc.get("association", {})),
        )

    def _refine_fn(self):
        """Per frame: padded skeletons (N, J, 3), valid (N, J), prepared maps, rig → refined.

        The maps are prepared by a program of their own (:meth:`_maps_fn`; see
        docs/pipeline.md for why the two are not one program).
        """
        lambdas = jnp.asarray(tuple(self.config.refine.lambdas), jnp.float32)
        settings = self.refine_settings()

        def refined(mu, joints, valid, maps, rig):
            # the part lengths travel as data (set_part_lengths changes them, not the program)
            res = refine_mod.refine_batch(
                joints, valid, maps, rig, lambdas, settings.replace(part_lengths=mu)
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
          One result dict per frame, in order (format in docs/pipeline.md).

        Raises:
          ValueError: the prior is on but no forest was loaded or set.
        """
        stages = _Stages(
            prior=self.use_prior and (prior is None or bool(prior)),
            refine=self.use_refine and (refine is None or bool(refine)),
        )
        if stages.prior and self.forest is None:
            raise ValueError(
                "Pipeline: the prior is on but has no forest (set "
                "models.prior, call set_forest, or run with prior=False)"
            )
        t0 = time.perf_counter()
        inputs = [f if isinstance(f, FrameInput) else check_frame(f) for f in frames]
        self.times.add("inputs", time.perf_counter() - t0)
        results: list[dict | None] = [None] * len(inputs)
        groups: dict[tuple, list[int]] = {}
        for i, fi in enumerate(inputs):
            groups.setdefault((fi.color.shape, fi.views), []).append(i)
        for idx in groups.values():
            for i, res in zip(idx, self._run_group([inputs[i] for i in idx], stages)):
                results[i] = res
        return results

    def _run_group(self, inputs: list[FrameInput], stages: _Stages) -> list[dict]:
        # The detector and the pictorial structures work view by view: their device programs
        # take one view each, so their shapes do not depend on the number of views.
        t0 = time.perf_counter()
        nv = len(inputs[0].views)
        images = np.concatenate(
            [
                det_mod.prepare_inputs(
                    fi.color, fi.depth, self.modality, self.scale, self.depth_norm
                )
                for fi in inputs
            ]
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
        det_out = self._detect(self._det_state, images)
        scores_views = det_out["scores"]
        self.times.add("detector", time.perf_counter() - t0)

        t0 = time.perf_counter()
        if self._pictorial is None:
            self._pictorial = distributed.ShardedMap(
                self._pictorial_fn(),
                (None, 0, 0, 0, 0),
                mesh=self.mesh,
                per_device=self.per_device,
            )
        sk_views = self._pictorial(
            self.pictorial_params, scores_views, depth_views, cameras, det_out.get("limb_fields")
        )
        self.times.add("pictorial", time.perf_counter() - t0)

        nf = len(inputs)
        scores = scores_views.reshape((nf, nv) + scores_views.shape[1:])
        depth = depth_views.reshape((nf, nv) + depth_views.shape[1:])
        sk = jax.tree.map(lambda x: x.reshape((nf, nv) + x.shape[1:]), sk_views)

        per_frame = []
        for b, fi in enumerate(inputs):
            per_frame.append(
                self._host_stages(fi, jax.tree.map(lambda x, b=b: x[b], sk), stages.prior)
            )

        if stages.refine:
            t0 = time.perf_counter()
            self._refine_group(inputs, per_frame, scores, depth)
            self.times.add("refine", time.perf_counter() - t0)
        return [self._finish(fi, pf, stages) for fi, pf in zip(inputs, per_frame)]

    def _host_stages(self, fi: FrameInput, sk, use_prior: bool) -> dict:
        """Prior and fusion for one frame (host)."""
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
        if use_prior and dets:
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
                        joints=room[v, p],
                        valid=jvalid[v, p],
                        score=float(score[v, p]),
                        views=(v,),
                        joint_scores=part_scores[v, p],
                    )
                )
        robust = float(self.config.fuse.get("robust_mm", 0.0))
        fused = fuse(
            per_view,
            threshold_mm=float(self.config.fuse.threshold_mm),
            robust_mm=robust if robust > 0 else None,
        )
        self.times.add("fuse", time.perf_counter() - t0)

        det_records = [
            _detection_record(
                fi,
                v,
                uv[v, p],
                part_scores[v, p],
                score[v, p],
                room[v, p],
                jvalid[v, p],
                prob[k],
                keep[k],
            )
            for k, (v, p) in enumerate(dets)
        ]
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
        """Refines the fused skeletons of every frame of a group: one sharded program per
        row width of :func:`refine_rows` (a frame's rows depend on the frame alone)."""
        if self._back is None:
            self._maps = distributed.ShardedMap(
                self._maps_fn(), (0, 0), mesh=self.mesh, per_device=self.per_device
            )
            self._back = distributed.ShardedMap(
                self._refine_fn(), (None, 0, 0, 0, 0), mesh=self.mesh, per_device=self.per_device
            )
        counts = {b: len(pf["fused"]) for b, pf in enumerate(per_frame) if len(pf["fused"])}
        if not counts:
            return
        todo = list(counts)
        # Maps once per frame (a frame of several rows reuses its own).
        frame_maps = self._maps(np.asarray(scores)[todo], depth[todo])
        slot = {b: i for i, b in enumerate(todo)}
        for b in todo:
            per_frame[b]["refined_room"] = np.zeros_like(per_frame[b]["initial_room"])
            per_frame[b]["energy"] = np.zeros(counts[b])
        rows = refine_rows(counts, self.row_sizes)
        for width in sorted({w for *_, w in rows}):
            group = [(b, s, e) for b, s, e, w in rows if w == width]
            J = np.zeros((len(group), width, NUM_JOINTS, 3), np.float32)
            M = np.zeros((len(group), width, NUM_JOINTS), bool)
            for r, (b, s, e) in enumerate(group):
                J[r, : e - s] = per_frame[b]["initial_room"][s:e]
                M[r, : e - s] = per_frame[b]["valid"][s:e]
                # Padding slots repeat the row's first skeleton: the solver never sees an
                # empty one.
                J[r, e - s :] = per_frame[b]["initial_room"][s]
                M[r, e - s :] = per_frame[b]["valid"][s]
            rb = [b for b, _, _ in group]
            rigs = distributed.stack_trees([inputs[b].rig for b in rb])
            maps = jax.tree.map(lambda x, rb=rb: x[[slot[b] for b in rb]], frame_maps)
            out_j, out_e, _ = self._back(jnp.asarray(self.part_lengths), J, M, maps, rigs)
            for r, (b, s, e) in enumerate(group):
                per_frame[b]["refined_room"][s:e] = out_j[r, : e - s]
                per_frame[b]["energy"][s:e] = out_e[r, : e - s]

    def _finish(self, fi: FrameInput, pf: dict, run: _Stages) -> dict:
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
        stages = ["detector", "pictorial"] + (["prior"] if run.prior else []) + ["fuse"]
        stages += (
            ["refine"] if pf["refined_room"] is not None or (run.refine and not pf["fused"]) else []
        )
        return {
            "frame_id": fi.frame_id,
            "image_ids": [int(i) for i in fi.image_ids],
            "views": list(fi.views),
            "missing_views": list(fi.missing_views),
            "depth_valid": [float(x) for x in fi.depth_valid],
            "day": fi.day,
            "stages": stages,
            "skeletons": skeletons,
            "detections2d": pf["detections2d"],
        }


def _detection_record(fi, v, uv, part_scores, score, room, jvalid, prob, kept) -> dict:
    """One single-view skeleton of a result record (``detections2d``)."""
    kp = np.concatenate([uv, part_scores[:, None]], axis=1)
    return {
        "view": int(fi.views[v]),
        "image_id": int(fi.image_ids[v]),
        "keypoints": _tolist(kp.reshape(-1)),
        "score": float(score),
        "keypoints3D_room": _tolist(np.where(jvalid[:, None], room, 0.0).reshape(-1)),
        "joint_valid": [bool(x) for x in jvalid],
        "prior": None if np.isnan(prob) else float(prob),
        "kept": bool(kept),
    }


def _cfg_get(cfg, dotted: str, default):
    cur = cfg
    for key in dotted.split("."):
        try:
            cur = cur[key]
        except (KeyError, TypeError, AttributeError):
            return default
    return cur
