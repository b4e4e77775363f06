"""Inputs of the refinement experiments (Table 2, the energy audit, the λ sweep): the
stand-in inputs built from the truth (``init = "perturbed_gt"``, ``scores = "gt_blobs"``)
or the real chain's (:class:`ChainSource`), and the variants of the energy they run."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from configs.pipeline import get_config as pipeline_config
from mvpose_jax import detector, geometry, pipeline
from mvpose_jax.data.types import stack_persons3d
from mvpose_jax.evaluate import match_frame3d
from mvpose_jax.multiview import refine as R
from mvpose_jax.skeleton import HEAD, NECK, NUM_JOINTS


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["gt", "valid", "init", "init_valid", "support", "scores", "depth", "rig", "score"],
    meta_fields=["energy_config"],
)
@dataclasses.dataclass(frozen=True)
class FrameInputs:
    """One frame's refinement inputs, whichever source made them (a pytree; the energy
    config is static).

    Attributes:
      gt: (P, J, 3) room mm of the annotated people; valid: (P, J) bool.
      init: (N, J, 3) room mm, the skeletons to refine; init_valid: (N, J) bool;
        support: (N,) their supporting views.
      scores: (V, J, h, w) score maps in [0, 1]; depth: (V, H, W) mm; rig: the V cameras.
      energy_config: the :class:`~mvpose_jax.multiview.refine.EnergyConfig` that reads the
        score maps (their stride and offset).
      score: (N,) the skeletons' detection scores, or None (the stand-ins: none).
    """

    gt: np.ndarray
    valid: np.ndarray
    init: np.ndarray
    init_valid: np.ndarray
    support: np.ndarray
    scores: np.ndarray
    depth: np.ndarray
    rig: geometry.Rig
    energy_config: R.EnergyConfig
    score: np.ndarray | None = None

    def __post_init__(self):
        n = len(self.init)
        if self.init_valid.shape != self.init.shape[:-1] or len(self.support) != n:
            raise ValueError(
                f"FrameInputs: init {self.init.shape}, init_valid {self.init_valid.shape} and "
                f"support {np.shape(self.support)} disagree"
            )
        if self.valid.shape != self.gt.shape[:-1]:
            raise ValueError(f"FrameInputs: gt {self.gt.shape} but valid {self.valid.shape}")
        if self.score is not None and len(self.score) != n:
            raise ValueError(f"FrameInputs: {n} skeletons but {len(self.score)} scores")

    def replace(self, **changes) -> FrameInputs:
        return dataclasses.replace(self, **changes)


def gt_room(frame):
    """(P, J, 3) room-frame ground truth and (P, J) validity of a frame's 3D annotations."""
    ref, valid = stack_persons3d(frame.persons3d)
    if not len(ref):
        return ref, valid
    ref = ref.astype(np.float32)
    room = np.asarray(geometry.ref_to_world(frame.rig, jnp.asarray(ref)), np.float64)
    return room, valid


def views_seeing(rig, gt, valid, near_mm=100.0):
    """(P,) number of views whose image holds a person's head and neck (both valid).

    A view can only detect (support) a person whose head and neck it sees: both project
    inside its image, at least ``near_mm`` in front of the camera.
    """
    H, W = rig.image_size
    seen = np.zeros(len(gt), np.int64)
    for v in range(rig.num_views):
        uv, z = geometry.project(rig.camera(v), jnp.asarray(gt[:, [HEAD, NECK]], jnp.float32))
        uv, z = np.asarray(uv), np.asarray(z)
        ok = geometry.in_image_bounds(uv[..., 0], uv[..., 1], W, H)
        ok &= (z > near_mm) & valid[:, [HEAD, NECK]]
        seen += np.all(ok, -1)
    return seen


def perturbed_init(gt, valid, rng, config, seen=None):
    """Initial skeletons from the ground truth; returns joints, valid, support (N,).

    ``config.support_from`` says where the number of supporting views comes from:
    ``"visible"`` (default) is ``seen`` (P,), the views that see the person
    (:func:`views_seeing`, at most the length of ``config.support_share``); ``"drawn"``
    draws it with the shares ``config.support_share`` regardless of what the views see.
    """
    n = len(gt)
    share = np.asarray(config.support_share, np.float64)
    mode = config.get("support_from", "visible")
    if mode == "visible":
        if seen is None or len(seen) != n or np.any(np.asarray(seen) < 1):
            raise ValueError(
                "perturbed_init: support_from='visible' needs seen (P,) >= 1 "
                "(people seen by no view are not refined)"
            )
        support = np.minimum(np.asarray(seen, np.int64), len(share))
    elif mode == "drawn":
        support = rng.choice(np.arange(1, len(share) + 1), size=n, p=share / share.sum())
    else:
        raise ValueError(f"perturbed_init: support_from must be 'visible' or 'drawn', got {mode!r}")
    sig = np.asarray(config.init_sigma_mm, np.float64)[support - 1]
    sig_hn = np.asarray(config.head_neck_sigma_mm, np.float64)[support - 1]
    noise = rng.normal(size=gt.shape) * sig[:, None, None]
    noise[:, [HEAD, NECK]] = rng.normal(size=(n, 2, 3)) * sig_hn[:, None, None]
    return gt + noise, valid.copy(), support


def blob_scores(rig, gt, valid, rng, config, stride=8, offset=detector.CELL_OFFSET):
    """(V, J, h, w) float32 stand-in score maps (``scores = "gt_blobs"``).

    Gaussian blobs (peak ``config.blob_peak``, sigma ``config.blob_sigma_cells``) at the
    ground-truth projections jittered by ``config.blob_jitter_cells``, each part dropped
    with probability ``config.blob_miss``, plus ``config.clutter_blobs`` false blobs per
    part and view; cell (r, c) is centred on pixel (stride c + offset, stride r + offset).
    """
    H, W = rig.image_size
    h, w = H // stride, W // stride
    rr, cc = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    out = np.zeros((rig.num_views, NUM_JOINTS, h, w), np.float32)
    s2 = 2 * config.blob_sigma_cells**2

    def blob(cx, cy):
        return np.exp(-((cc - cx) ** 2 + (rr - cy) ** 2) / s2)

    for v in range(rig.num_views):
        cam = rig.camera(v)
        for p in range(len(gt)):
            uv, z = geometry.project(cam, jnp.asarray(gt[p], jnp.float32))
            uv, z = np.asarray(uv), np.asarray(z)
            for j in range(NUM_JOINTS):
                if not valid[p, j] or z[j] <= 0 or rng.random() < config.blob_miss:
                    continue
                cx = (uv[j, 0] - offset) / stride + rng.normal() * config.blob_jitter_cells
                cy = (uv[j, 1] - offset) / stride + rng.normal() * config.blob_jitter_cells
                out[v, j] = np.maximum(out[v, j], config.blob_peak * blob(cx, cy))
        for j in range(NUM_JOINTS):
            for _ in range(config.clutter_blobs):
                out[v, j] = np.maximum(
                    out[v, j], rng.uniform(0.3, 0.8) * blob(rng.uniform(0, w), rng.uniform(0, h))
                )
    return out


SOURCES = (("perturbed_gt", "gt_blobs"), ("pipeline", "detector"))


def check_sources(config) -> None:
    """Raises ValueError unless ``(config.init, config.scores)`` is a known pairing."""
    if (config.init, config.scores) not in SOURCES:
        raise ValueError(
            f"multiview experiment: unknown source pairing init={config.init!r}, "
            f"scores={config.scores!r} (known: {list(SOURCES)})"
        )


def frame_inputs(frame, rng, config):
    """Stand-in inputs of the refinement for one frame, or None when it has no person.

    Returns:
      :class:`FrameInputs` with one skeleton to refine per annotated person whose head and
      neck some view sees (N = P), the default energy config, no scores.

    ``init = "perturbed_gt"``: the initial skeletons are the ground truth (room frame) with
    Gaussian noise whose scale depends on the number of supporting views (see
    :func:`perturbed_init`), a stand-in for the fusion output; the score maps are
    :func:`blob_scores`, a stand-in for detector score maps.
    """
    check_sources(config)
    if config.init != "perturbed_gt":
        raise ValueError(
            f"multiview experiment: frame_inputs makes the stand-in inputs; init "
            f"{config.init!r} comes from ChainSource"
        )
    gt, valid = gt_room(frame)
    if len(gt) == 0:
        return None
    keep = valid[:, HEAD] & valid[:, NECK]
    seen = views_seeing(frame.rig, gt, valid)
    if config.get("support_from", "visible") == "visible":
        keep &= seen > 0  # no view could have detected these people
    gt, valid, seen = gt[keep], valid[keep], seen[keep]
    if len(gt) == 0:
        return None
    init, ivalid, support = perturbed_init(gt, valid, rng, config, seen)
    scores = blob_scores(frame.rig, gt, valid, rng, config)
    if frame.depth is None:
        raise ValueError(
            f"multiview experiment: frame {frame.frame_id} has no depth images "
            f"(load the dataset with its image root)"
        )
    return FrameInputs(
        gt=gt,
        valid=valid,
        init=init,
        init_valid=ivalid,
        support=support,
        scores=scores,
        depth=frame.depth,
        rig=frame.rig,
        energy_config=R.EnergyConfig(),
    )


def pad(x, n, fill):
    """``x`` padded along its first axis to ``n`` rows of ``fill`` (ValueError beyond n)."""
    x = np.asarray(x)
    if len(x) > n:
        raise ValueError(f"multiview experiment: {len(x)} people exceed max_people={n}")
    return np.concatenate([x, np.full((n - len(x),) + x.shape[1:], fill, x.dtype)])


class ChainSource:
    """Refinement inputs from the real chain (``init = "pipeline"``, ``scores = "detector"``).

    The shipped RGB-D detector's score maps of every view, and initial skeletons from the
    detector → pictorial structures → prior (when ``config.chain.prior`` names a forest) →
    fusion chain of :mod:`mvpose_jax.pipeline`, with the number of supporting views the
    fusion reports. The energy reads the score maps at the detector's stride and offset.

    Args:
      config: the experiment config; reads ``config.chain`` (``detector``, ``pictorial``:
        shipped asset paths; ``prior``: a forest file or "" to run without the prior;
        ``prior_threshold``; ``fuse_threshold_mm``; ``pictorial_threshold``: the root
        max-marginal a skeleton must exceed, None = the pictorial parameters' own).
    """

    def __init__(self, config):
        check_sources(config)
        pc = pipeline_config()
        ch = config.chain
        pc.models.detector = str(ch.detector)
        pc.models.pictorial = str(ch.pictorial)
        pc.models.prior = str(ch.prior)
        pc.stages.prior = bool(ch.prior)
        pc.stages.refine = False  # the experiment refines, with and without Phi_depth
        pc.prior.threshold = float(ch.prior_threshold)
        pc.fuse.threshold_mm = float(ch.fuse_threshold_mm)
        pc.fuse.robust_mm = float(ch.get("fuse_robust_mm", 0.0))
        if ch.get("pictorial_threshold") is not None:
            pc.pictorial.threshold = float(ch.pictorial_threshold)
        self.pipeline = pipeline.Pipeline(pc)
        self.uses_prior = self.pipeline.use_prior
        self._model = self.pipeline.detector_model()

    def energy_config(self) -> R.EnergyConfig:
        """Score cells at the detector's stride and offset in original pixels."""
        return pipeline.score_map_energy_config(self.pipeline.scale)

    def frame_inputs(self, frame):
        """The chain's inputs for one frame, or None when the chain finds no skeleton.

        Returns:
          :class:`FrameInputs`: ``init`` (N, J, 3) the fused skeletons, ``support`` (N,)
          their supporting views, ``score`` (N,) their scores, ``gt`` (P, J, 3) every
          annotated person; ``scores``, ``depth`` and ``rig`` of the views that had both
          images.
        """
        fi = pipeline.check_frame(frame)
        rec = self.pipeline.run([fi])[0]
        gt, valid = gt_room(frame)
        sk = rec["skeletons"]
        if not sk:
            return None
        init = np.array([np.reshape(s["initial3D_room"], (NUM_JOINTS, 3)) for s in sk])
        ivalid = np.array([s["valid"] for s in sk], bool)
        support = np.array([s["support"] for s in sk], np.int64)
        pl = self.pipeline
        images = detector.prepare_inputs(fi.color, fi.depth, pl.modality, pl.scale, pl.depth_norm)
        scores = np.asarray(detector.predict_scores(self._model, images))
        return FrameInputs(
            gt=gt,
            valid=valid,
            init=init,
            init_valid=ivalid,
            support=support,
            scores=scores,
            depth=fi.depth,
            rig=fi.rig,
            energy_config=self.energy_config(),
            score=np.array([s["score"] for s in sk]),
        )


def energy_of(inp, settings) -> R.EnergyConfig:
    """The inputs' reading of their score maps (stride, offset) with the energy ``settings``
    (EnergyConfig fields; None values keep the reading's own)."""
    base = inp.energy_config
    extra = {k: (tuple(v) if isinstance(v, list) else v) for k, v in dict(settings).items()}
    return dataclasses.replace(base, **{k: v for k, v in extra.items() if v is not None})


def energy_variant(base: R.EnergyConfig, spec) -> tuple[R.EnergyConfig, tuple, tuple]:
    """(energy config, λ, schedule) of one named variant (energy fields over ``base``)."""
    energy = {k: v for k, v in dict(spec.get("energy", {})).items() if v is not None}
    unknown = set(energy) - {f.name for f in dataclasses.fields(R.EnergyConfig)}
    if unknown:
        raise ValueError(f"audit variant: unknown energy settings {sorted(unknown)}")
    for k in ("dt_a", "dt_b"):
        if k in energy:
            energy[k] = tuple(energy[k])
    cfg = dataclasses.replace(base, **energy)
    lambdas = tuple(float(x) for x in spec["lambdas"])
    return cfg, lambdas, tuple(tuple(s) for s in spec["schedule"])


def matched_inputs(inp: FrameInputs) -> FrameInputs | None:
    """The frame's skeletons that match a truth (errors3d's rule), each with its truth as
    ``gt`` / ``valid`` (so P = N, in matching order); None when none matches."""
    score = inp.score if inp.score is not None else np.ones(len(inp.init))
    pairs = match_frame3d(inp.init, inp.init_valid, score, inp.gt, inp.valid)
    if not pairs:
        return None
    p = np.array([a for a, _ in pairs])
    g = np.array([b for _, b in pairs])
    return inp.replace(
        init=inp.init[p],
        init_valid=inp.init_valid[p],
        support=inp.support[p],
        score=None if inp.score is None else inp.score[p],
        gt=inp.gt[g],
        valid=inp.valid[g],
    )
