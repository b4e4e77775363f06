"""Library side of ``experiments/multiview.py`` (Table 2) and ``experiments/sweep_lambdas.py``.

Inputs of the refinement per frame come from a named source (``config.init``,
``config.scores``):

* ``init = "perturbed_gt"``: initial 3D skeletons are the ground truth (room frame) with
  Gaussian noise whose scale depends on the number of supporting views ``s``
  (``config.init_sigma_mm[s - 1]`` for the free joints, ``config.head_neck_sigma_mm[s - 1]``
  for head and neck). ``s`` is the number of views that see the person's head and neck
  (``config.support_from = "visible"``; people no view sees are left out, as no detector
  could report them), or drawn from ``config.support_share`` (``"drawn"``, the paper's
  shares, whatever the views see). A stand-in for the fusion output.
* ``scores = "gt_blobs"``: score maps are Gaussian blobs (peak ``blob_peak``, sigma
  ``blob_sigma_cells``) at the ground-truth projections jittered by ``blob_jitter_cells``,
  each part dropped with probability ``blob_miss``, plus ``clutter_blobs`` false blobs per
  part and view; a stand-in for detector score maps.

* ``init = "pipeline"`` with ``scores = "detector"`` (the real chain, :class:`ChainSource`):
  the shipped RGB-D detector's score maps of every view, and initial skeletons from the
  detector → pictorial structures → prior (when ``config.chain.prior`` names a forest) →
  fusion chain of :mod:`mvpose_jax.pipeline`, with the number of supporting views the
  fusion reports. ``errors3d`` matches them to the ground truth (head and neck within
  10 cm, one to one); unmatched predictions and missed people are counted, not scored.
  The energy then reads the score maps at the detector's own stride and cell offset.

The stand-in ``init`` is only combined with the stand-in ``scores`` and the chain ``init``
with the detector's ``scores`` (the other pairings raise ValueError).
Depth is always the dataset's own depth images. The number reported for each run says
which sources produced it (``metrics.json`` → ``sources``). The 3D truth is the dataset's
own (``data.truth = "centres"``) or the same joints re-annotated on the depth surface the
way MVOR's annotation tool placed them (``"surface"``, :func:`with_truth`); every error,
the part lengths and the stand-in inputs then use that truth.
"""

from __future__ import annotations

import time

import jax.numpy as jnp
import numpy as np

from mvpose_jax import geometry
from mvpose_jax.multiview import refine as R
from mvpose_jax.skeleton import HEAD, NECK, NUM_JOINTS

TRUTHS = ("centres", "surface")


def with_truth(dataset, data_config, progress=print):
    """``dataset`` with the 3D truth ``data_config.truth`` names ("centres": as stored;
    "surface": re-annotated on the depth surface, :mod:`mvpose_jax.data.surface`)."""
    truth = data_config.get("truth", "centres")
    if truth not in TRUTHS:
        raise ValueError(f"refine_experiment: data.truth must be one of {TRUTHS}, got {truth!r}")
    if truth == "centres":
        return dataset
    from mvpose_jax.data.surface import surface_annotations

    return surface_annotations(dataset, progress=progress)


def gt_room(frame):
    """(P, J, 3) room-frame ground truth and (P, J) validity of a frame's 3D annotations."""
    if not frame.persons3d:
        return np.zeros((0, NUM_JOINTS, 3)), np.zeros((0, NUM_JOINTS), bool)
    ref = np.stack([p.keypoints for p in frame.persons3d]).astype(np.float32)
    valid = np.stack([p.valid for p in frame.persons3d])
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
        ok = (
            (uv[..., 0] >= 0)
            & (uv[..., 0] <= W - 1)
            & (uv[..., 1] >= 0)
            & (uv[..., 1] <= H - 1)
            & (z > near_mm)
            & valid[:, [HEAD, NECK]]
        )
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


def blob_scores(rig, gt, valid, rng, config, stride=8, offset=3.5):
    """(V, J, h, w) float32 synthetic score maps (module docstring)."""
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
            f"refine_experiment: unknown source pairing init={config.init!r}, "
            f"scores={config.scores!r} (known: {list(SOURCES)})"
        )


def frame_inputs(frame, rng, config):
    """Stand-in inputs of the refinement for one frame, or None when it has no person.

    Returns:
      dict with ``gt`` (P, J, 3) room mm and ``valid`` (P, J) of the annotated people,
      ``init`` (N, J, 3), ``init_valid`` (N, J), ``support`` (N,) of the skeletons to refine
      (here N = P, one per person), ``scores`` (V, J, h, w), ``depth`` (V, H, W), ``rig``
      and the :class:`refine.EnergyConfig` to read the score maps with.
    """
    check_sources(config)
    if config.init != "perturbed_gt":
        raise ValueError(
            f"refine_experiment: frame_inputs makes the stand-in inputs; init "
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
            f"refine_experiment: frame {frame.frame_id} has no depth images "
            f"(load the dataset with its image root)"
        )
    return dict(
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


class ChainSource:
    """Refinement inputs from the real chain (module docstring, ``init = "pipeline"``).

    Args:
      config: the experiment config; reads ``config.chain`` (``detector``, ``pictorial``:
        shipped asset paths; ``prior``: a forest file or "" to run without the prior;
        ``prior_threshold``; ``fuse_threshold_mm``; ``pictorial_threshold``: the root
        max-marginal a skeleton must exceed, None = the pictorial parameters' own).
    """

    def __init__(self, config):
        import importlib

        from mvpose_jax import pipeline

        check_sources(config)
        pc = importlib.import_module("configs.pipeline").get_config()
        ch = config.chain
        pc.models.detector = str(ch.detector)
        pc.models.pictorial = str(ch.pictorial)
        pc.models.prior = str(ch.prior)
        pc.stages.prior = bool(ch.prior)
        pc.stages.refine = False  # the experiment refines, with and without Phi_depth
        pc.prior.threshold = float(ch.prior_threshold)
        pc.fuse.threshold_mm = float(ch.fuse_threshold_mm)
        if ch.get("pictorial_threshold") is not None:
            pc.pictorial.threshold = float(ch.pictorial_threshold)
        self.pipeline = pipeline.Pipeline(pc)
        self.uses_prior = self.pipeline.use_prior
        self._model = self.pipeline.detector_model()

    def energy_config(self) -> R.EnergyConfig:
        """Score cells at the detector's stride and offset in original pixels."""
        from mvpose_jax.detector.inputs import CELL_OFFSET
        from mvpose_jax.detector.model import OUTPUT_STRIDE

        s = self.pipeline.scale
        return R.EnergyConfig(stride=OUTPUT_STRIDE / s, offset=CELL_OFFSET / s)

    def frame_inputs(self, frame):
        """The chain's inputs for one frame, or None when the chain finds no skeleton.

        Returns:
          dict with the keys of :func:`frame_inputs` (``init`` (N, J, 3) the fused
          skeletons, ``support`` (N,) their supporting views, ``gt`` (P, J, 3) every
          annotated person; ``scores``, ``depth`` and ``rig`` of the views that had both
          images) and ``score`` (N,) the fused skeletons' scores.
        """
        from mvpose_jax import detector as det
        from mvpose_jax import pipeline

        fi = pipeline.check_frame(frame)
        rec = self.pipeline.run([fi])[0]
        gt, valid = gt_room(frame)
        sk = rec["skeletons"]
        if not sk:
            return None
        init = np.array([np.reshape(s["initial3D_room"], (NUM_JOINTS, 3)) for s in sk])
        ivalid = np.array([s["valid"] for s in sk], bool)
        support = np.array([s["support"] for s in sk], np.int64)
        images = det.prepare_inputs(fi.color, fi.depth, self.pipeline.modality, self.pipeline.scale)
        scores = np.asarray(det.predict_scores(self._model, images))
        return dict(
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


def pad(x, n, fill):
    x = np.asarray(x)
    if len(x) > n:
        raise ValueError(f"refine_experiment: {len(x)} people exceed max_people={n}")
    return np.concatenate([x, np.full((n - len(x),) + x.shape[1:], fill, x.dtype)])


def refine_frame(inp, rig, lambdas, mu, config, polish_steps=0, schedule=None, maps=None):
    """Refines a frame's skeletons in padded chunks of ``config.max_people``.

    ``schedule`` overrides ``config.schedule`` (a diagnostic column); ``maps`` are the
    frame's :func:`refine.prepare_maps` when the caller already has them.

    Returns:
      (N, J, 3) room mm (unpadded) and the last chunk's :class:`refine.RefineResult`.
    """
    ecfg = inp.get("energy_config", R.EnergyConfig())
    if maps is None:
        maps = R.prepare_maps(inp["scores"], inp["depth"], ecfg)
    m = int(config.max_people)
    out, res = [], None
    for start in range(0, len(inp["init"]), m):
        x = pad(inp["init"][start : start + m].astype(np.float32), m, 0.0)
        v = pad(inp["init_valid"][start : start + m], m, False)
        res = R.refine_batch(
            x,
            v,
            maps,
            rig,
            lambdas,
            part_lengths=mu,
            config=ecfg,
            schedule=tuple(tuple(s) for s in (schedule or config.schedule)),
            polish_steps=polish_steps,
        )
        out.append(np.asarray(res.joints)[: min(m, len(inp["init"]) - start)])
    return np.concatenate(out), res


def to_predictions(frame, joints_room, valid, support, score=None):
    """Results-format 3D predictions (camera-1 frame) of room-frame skeletons (N, J, 3)."""
    from mvpose_jax.evaluate import predictions3d_from_arrays

    ref = np.asarray(geometry.world_to_ref(frame.rig, jnp.asarray(joints_room, jnp.float32)))
    score = np.ones(len(ref)) if score is None else np.asarray(score, np.float64)
    return predictions3d_from_arrays(frame.frame_id, ref, valid, score, support)


def run_table2(dataset, mu, config, progress=print, chain=None):
    """Initial / after opt. / opt. without Phi_depth (/ + polish) predictions and errors3d.

    Args:
      dataset: the test frames (with images).
      mu: (9,) mean part lengths, mm.
      config: ``configs/multiview.py``.
      progress: a print function, or None.
      chain: a :class:`ChainSource` to reuse when ``config.init == "pipeline"`` (default: one
        built from the config).

    Returns:
      (metrics per column, predictions per column, figure examples, seconds).
    """
    from mvpose_jax.evaluate import errors3d

    check_sources(config)
    rng = np.random.default_rng(config.seed)
    if config.init == "pipeline" and chain is None:
        chain = ChainSource(config)
    elif config.init != "pipeline":
        chain = None
    variants = {
        "initial": None,
        "after_opt": (config.lambdas, 0),
        "opt_no_depth": ((config.lambdas[0], 0.0), 0),
    }
    if config.polish_steps > 0:
        variants["after_opt_polish"] = (config.lambdas, config.polish_steps)
    for name, sched in dict(config.get("diagnostic_schedules", {})).items():
        variants[name] = (config.lambdas, 0, sched)
    preds = {k: [] for k in variants}
    examples = []
    t0 = time.perf_counter()
    frame_ids = dataset.frame_ids[: config.max_frames] if config.max_frames else dataset.frame_ids
    for i, fid in enumerate(frame_ids):
        frame = dataset.frame(fid)
        inp = chain.frame_inputs(frame) if chain else frame_inputs(frame, rng, config)
        if inp is None:
            continue
        maps = R.prepare_maps(
            inp["scores"], inp["depth"], inp.get("energy_config", R.EnergyConfig())
        )  # once per frame
        out = {}
        for name, spec in variants.items():
            if spec is None:
                joints = inp["init"]
            else:
                joints, _ = refine_frame(
                    inp,
                    inp["rig"],
                    np.asarray(spec[0], np.float32),
                    mu,
                    config,
                    polish_steps=spec[1],
                    schedule=spec[2] if len(spec) > 2 else None,
                    maps=maps,
                )
            out[name] = joints
            preds[name] += to_predictions(
                frame, joints, inp["init_valid"], inp["support"], inp.get("score")
            )
        if len(examples) < config.num_figures:
            examples.append(dict(frame=frame, inp=inp, out=out))
        if progress and (i + 1) % 10 == 0:
            progress(f"  {i + 1}/{len(frame_ids)} frames, {time.perf_counter() - t0:.0f} s")
    run = dataset.subset(frame_ids)  # missed people counted on the frames run only
    metrics = {k: errors3d(run, p) for k, p in preds.items()}
    if chain is not None:
        for m in metrics.values():
            m["chain"] = dict(prior=chain.uses_prior, prior_file=str(config.chain.prior))
    return metrics, preds, examples, time.perf_counter() - t0


def lambda_grid(config):
    l1 = np.asarray(config.lambda1_values, np.float32)
    l2 = np.asarray(config.lambda2_values, np.float32)
    return l1, l2, np.stack(np.meshgrid(l1, l2, indexing="ij"), -1).reshape(-1, 2)


def run_sweep(dataset, mu, config, progress=print):
    """Mean 3D error (mm, free joints) over a (lambda1, lambda2) grid, vmapped per frame."""
    rng = np.random.default_rng(config.seed)
    l1, l2, grid = lambda_grid(config)
    total = np.zeros(len(grid))
    count = 0
    t0 = time.perf_counter()
    frame_ids = dataset.frame_ids[: config.max_frames]
    for i, fid in enumerate(frame_ids):
        frame = dataset.frame(fid)
        inp = frame_inputs(frame, rng, config)
        if inp is None:
            continue
        n = len(inp["init"])
        maps = R.prepare_maps(inp["scores"], inp["depth"], R.EnergyConfig())
        size = 4 if n <= 4 else config.max_people  # two padded sizes, two compilations
        x = pad(inp["init"].astype(np.float32), size, 0.0)
        v = pad(inp["init_valid"], size, False)
        res = R.refine_grid(
            x,
            v,
            maps,
            frame.rig,
            grid,
            part_lengths=mu,
            schedule=tuple(tuple(s) for s in config.schedule),
        )
        J = np.asarray(res.joints)[:, :n]  # (G, n, J, 3)
        err = np.linalg.norm(J - inp["gt"][None], axis=-1)  # (G, n, J)
        m = inp["valid"].copy()
        m[:, [HEAD, NECK]] = False
        total += (err * m[None]).sum((1, 2))
        count += int(m.sum())
        if progress and (i + 1) % 10 == 0:
            progress(f"  {i + 1}/{len(frame_ids)} frames, {time.perf_counter() - t0:.0f} s")
    mean = (total / max(count, 1)).reshape(len(l1), len(l2))
    best = np.unravel_index(np.argmin(mean), mean.shape)
    return dict(
        lambda1=l1.tolist(),
        lambda2=l2.tolist(),
        mean_error_mm=mean.tolist(),
        best=dict(
            lambda1=float(l1[best[0]]), lambda2=float(l2[best[1]]), mean_error_mm=float(mean[best])
        ),
        joints_evaluated=count,
        frames=len(frame_ids),
        seconds=time.perf_counter() - t0,
    )
