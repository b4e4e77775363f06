"""Helpers shared by the experiment scripts: flags, configs, datasets, pipeline runs, figures."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import pathlib
import time
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import tqdm
from absl import app, flags, logging
from ml_collections import config_flags

from configs.synthetic import get_config as synthetic_config
from mvpose_jax import detector, distributed, geometry, pictorial, pipeline, runtime, viz
from mvpose_jax.data.mvor import load_mvor
from mvpose_jax.data.surface import surface_annotations
from mvpose_jax.data.synthetic import generate_dataset
from mvpose_jax.data.types import stack_persons3d
from mvpose_jax.multiview import refine
from mvpose_jax.prior import crossval, label_skeletons, sources
from mvpose_jax.skeleton import HEAD, NECK, NUM_JOINTS


def run_script(
    run: Callable, default_config: str, default_workdir: str | None, workdir_help: str
) -> None:
    """The command line of an experiment: ``--config`` (a config file, locked) and
    ``--workdir``; calls ``run(config, workdir)`` under ``absl.app``. A run in which every
    frame failed (:class:`mvpose_jax.pipeline.FramesFailedError`) prints its first error and
    exits with status 1."""
    config = config_flags.DEFINE_config_file("config", default_config, lock_config=True)
    workdir = flags.DEFINE_string("workdir", default_workdir, workdir_help)

    def main(argv):
        if len(argv) > 1:
            raise app.UsageError(f"unexpected arguments {argv[1:]}")
        runtime.configure()  # CPU-only: no accelerator probe; persistent compilation cache
        logging.set_verbosity(logging.WARNING)  # checkpoint-library chatter
        try:
            run(config.value, workdir.value)
        except pipeline.FramesFailedError as exc:
            # Not a bug to trace but a run without results: the first error, exit status 1.
            raise SystemExit(f"error: {exc}") from None

    app.run(main)


def pyplot():
    """``matplotlib.pyplot`` on the display-free Agg backend (chosen before pyplot loads)."""
    import matplotlib  # the backend must be chosen before pyplot is imported

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def load_config(path, variant: str | None = None):
    """Loads ``get_config(variant)`` of a config file (``configs/<name>.py``).

    The scripts use absl's ``config_flags``; this is the same for notebooks and tests.
    ``path`` may carry the variant after a colon (``"configs/pipeline.py:smoke"``).
    """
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


def load_dataset(data_cfg, *, images: bool = True):
    """The configured MVOR-layout dataset, generating the synthetic one when needed.

    Args:
      data_cfg: ``annotations`` ("" = the synthetic dataset of ``synthetic``), ``root``
        ("" = two levels above the annotation file, MVOR's layout), ``days``.
      images: whether the caller reads images; True checks the image root now (a root
        without the images' ``dayN/camM/{color,depth}`` folders is refused, naming the
        folder looked for), False opens the annotations without checking it (for
        experiments that read the ground truth only).
    """
    if data_cfg.annotations:
        ann = pathlib.Path(data_cfg.annotations)
        root = pathlib.Path(data_cfg.root) if data_cfg.root else ann.parent.parent
        ds = load_mvor(ann, root=root, check_root=False)
        if images:
            try:
                ds.check_root()
            except ValueError as exc:
                if data_cfg.root:
                    raise
                raise ValueError(
                    f"{exc} (data.root is not set, so the image root was taken as {root}, "
                    "two levels above the annotation file; set data.root)"
                ) from None
    else:
        syn = data_cfg.synthetic
        out = pathlib.Path(syn.out)
        ann = out / "annotations" / "mvor.json"
        if not ann.is_file():
            scfg = synthetic_config(syn.variant or None)
            for key, value in (
                ("frames", syn.frames),
                ("num_frames", syn.frames),
                ("days", syn.days),
                ("num_days", syn.days),
                ("seed", syn.seed),
            ):
                if key in scfg:
                    scfg[key] = value
            ann = pathlib.Path(generate_dataset(out, scfg))
        ds = load_mvor(ann, root=ann.parent.parent, check_root=images)
    if data_cfg.days:
        ds = ds.split(list(data_cfg.days))
    return ds


def synthetic_dataset(syn_cfg, *, progress: bool = True) -> pathlib.Path:
    """Generates (once) the synthetic dataset of ``syn_cfg``; returns its annotation file.

    An existing dataset in ``syn_cfg.out`` with the same number of frames, days and seed is
    reused.
    """
    out = pathlib.Path(syn_cfg.out)
    ann = out / "annotations" / "mvor.json"
    if ann.is_file():
        info = json.loads(ann.read_text()).get("info", {})
        if (info.get("frames"), info.get("days"), info.get("seed")) == (
            int(syn_cfg.frames),
            int(syn_cfg.days),
            int(syn_cfg.seed),
        ):
            return ann
    scfg = synthetic_config(syn_cfg.variant or None)
    scfg.frames = int(syn_cfg.frames)
    scfg.days = int(syn_cfg.days)
    scfg.seed = int(syn_cfg.seed)
    return pathlib.Path(generate_dataset(out, scfg, progress=progress))


def short_metrics(m: dict) -> dict:
    """Metrics without the long per-prediction lists (kept in the evaluate outputs)."""
    out = dict(m)
    for key in ("detect3d", "detect3d_initial"):
        if out.get(key) is not None:
            out[key] = {
                k: v
                for k, v in out[key].items()
                if k not in ("precision", "recall", "scores", "tp")
            }
    return out


def build_pipeline(config, **models):
    """A :class:`Pipeline` for ``config`` (the whole pipeline config), reporting skipped
    stages on stdout."""
    pl = pipeline.Pipeline(config, **models)
    for stage, why in pl.skipped.items():
        print(f"[pipeline] stage {stage!r} skipped: {why}")
    return pl


def prior_mismatch(pl) -> list[str]:
    """Lines on the pipeline's models that its loaded prior was not fitted with (a forest
    judges the skeletons of the chain it was fitted on; ``experiments/fit_prior.py`` refits
    the shipped one); empty when they agree or when it cannot tell."""
    paths = pl.model_paths
    if paths["prior"] is None:
        return []
    models = {k: paths[k] for k in ("detector", "pictorial") if paths[k] is not None}
    lines = pipeline.prior_model_mismatch(paths["prior"], **models)
    if lines:
        lines.append(
            f"the prior {paths['prior']} may misjudge these skeletons: refit it "
            "(python -m experiments.fit_prior --config=configs/fit_prior.py) or give "
            "data.train_days"
        )
    return lines


def train_and_test(
    pl, train_ds, test_ds, workdir, config, *, progress: bool = True, train_dir=None
) -> dict:
    """Fits the prior (and part lengths) on ``train_ds``, runs ``test_ds``, evaluates.

    Args:
      pl: the pipeline.
      train_ds: the training frames, or None to keep the pipeline's forest and part lengths.
      test_ds: the test frames.
      workdir: the test run's folder.
      config: the pipeline config.
      train_dir: where the training frames' single-view skeletons are (or go): a results
        folder of runs with ``prior=False, refine=False``; default ``workdir/train``. Frames
        already there are reused, so folds of a cross-validation share one pass.

    Returns:
      :func:`mvpose_jax.pipeline.evaluate_records`'s metrics (None where the test frames
      lack the truth) with ``run`` (timings, counts, failed frames, where the prior came
      from), ``stage_seconds`` and ``skipped_stages``. Failed frames are counted on stdout
      with the file that lists their errors.

    Raises:
      mvpose_jax.pipeline.FramesFailedError: every training or every test frame failed.
    """
    workdir = pathlib.Path(workdir)
    train_dir = workdir / "train" if train_dir is None else pathlib.Path(train_dir)
    info = {}
    prior_ok = True
    t0 = time.perf_counter()
    if train_ds is None and pl.use_prior:
        info["prior"] = pl.model_paths["prior"] or "given"
        info["prior_notes"] = prior_mismatch(pl)
        for line in info["prior_notes"]:
            print(f"[pipeline] note: {line}")
    if train_ds is not None and pl.use_prior:
        s = pipeline.run_dataset(
            pl, train_ds, train_dir, progress=progress, prior=False, refine=False
        )
        if s.frames_failed:
            print(f"[pipeline] training frames: {s.failure_note()}")
        info["train_frames_failed"] = s.frames_failed
        distributed.barrier("train_skeletons")  # every process's share is on disk
        wanted = set(train_ds.frame_ids)
        train_recs = [r for r in pipeline.collect_results(train_dir) if r["frame_id"] in wanted]
        try:
            forest, info["prior_training"] = pipeline.fit_prior(
                train_recs, train_ds, config.prior.forest
            )
            pl.set_forest(forest)
            info["prior"] = f"fitted on {len(train_ds)} training frames"
        except ValueError as exc:
            # Documented degradation: a training set the forest cannot learn from (no
            # skeletons, or only one class) runs the test frames without the prior.
            info["prior_skipped"] = str(exc)
            print(f"[pipeline] prior not trained, test frames run without it: {exc}")
            prior_ok = False
    if train_ds is not None and pl.use_refine and not len(config.refine.part_lengths):
        if pipeline.truth_present(train_ds)["3d"]:
            pl.set_part_lengths(pipeline.gt_part_lengths(train_ds))
        else:
            print("[pipeline] the training frames have no 3D truth: default part lengths")
        info["part_lengths_mm"] = pl.part_lengths.round(1).tolist()
    info["seconds_train"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    extra = {} if prior_ok else {"prior": False}
    summary = pipeline.run_dataset(
        pl, test_ds, workdir, progress=progress, resume=bool(config.runner.resume), **extra
    )
    distributed.barrier("test_frames")
    info["seconds_test"] = time.perf_counter() - t0
    info["frames_run"] = summary.frames_run
    info["frames_resumed"] = summary.frames_done_before
    records = pipeline.collect_results(workdir)
    metrics = pipeline.evaluate_records(test_ds, records, workdir)
    if metrics["num_failed_frames"]:
        first = next(r for r in records if r["frame_id"] == metrics["failed_frames"][0])
        print(
            f"[pipeline] {pipeline.failure_line(metrics)}; first, frame {first['frame_id']}: "
            f"{first['error']}"
        )
    metrics["run"] = info
    metrics["stage_seconds"] = dict(pl.times.seconds)
    metrics["skipped_stages"] = dict(pl.skipped)
    if not prior_ok:
        metrics["skipped_stages"]["prior"] = info["prior_skipped"]
    return metrics


def make_figures(
    dataset, records: Sequence[dict], out_dir, metrics: dict | None = None, *, num_frames: int = 3
) -> list[str]:
    """Figures of a run: projections into every view, a 3D plot, the PR curve.

    Frames drawn: the first ``num_frames`` (in frame-id order) that have both predictions and
    ground truth, then ones with predictions, then any that ran (a recording without truth
    or without detections still shows its views).

    Returns:
      The paths written.
    """
    out_dir = pathlib.Path(out_dir)
    ok = [r for r in sorted(records, key=lambda r: r["frame_id"]) if "error" not in r]
    chosen = [r for r in ok if r["skeletons"] and dataset.persons3d(r["frame_id"])]
    chosen += [r for r in ok if r["skeletons"] and r not in chosen]
    chosen += [r for r in ok if r not in chosen]
    paths = []
    for rec in chosen[:num_frames]:
        fid = rec["frame_id"]
        rig = dataset.rig_for(fid)
        fi = pipeline.load_frame(dataset, fid)
        sk = np.array(
            [np.reshape(s["keypoints3D_room"], (NUM_JOINTS, 3)) for s in rec["skeletons"]]
        ).reshape(-1, NUM_JOINTS, 3)
        valid = np.array([s["valid"] for s in rec["skeletons"]], bool).reshape(-1, NUM_JOINTS)
        uv, vis = viz.project_skeletons(rig, sk, valid)
        images = [None] * rig.num_views
        for k, v in enumerate(fi.views):
            images[v] = fi.color[k]
        titles = [
            f"view {v + 1}" + ("" if images[v] is not None else " (missing)")
            for v in range(rig.num_views)
        ]
        fig = viz.overlay_views(images, uv, valid=vis, titles=titles)
        fig.suptitle(
            f"frame {fid}: {len(sk)} skeletons (support "
            f"{[s['support'] for s in rec['skeletons']]})",
            fontsize=9,
        )
        fig.tight_layout(rect=(0, 0, 1, 0.92))
        short = fid.split("_")[0]
        paths.append(viz.save_figure(fig, out_dir / f"views_{short}.png"))
        gt, gt_valid = gt_room(dataset.frame(fid, load_images=False))
        allj = np.concatenate([sk, gt]) if len(gt) else sk
        allv = np.concatenate([valid, gt_valid]) if len(gt) else valid
        colors = [viz.person_color(i) for i in range(len(sk))] + [(0.3, 0.3, 0.3)] * len(gt)
        labels = [f"pred {i} ({s['support']} views)" for i, s in enumerate(rec["skeletons"])]
        labels += ["ground truth"] + [""] * (len(gt) - 1) if len(gt) else []
        styles = ["-"] * len(sk) + ["--"] * len(gt)
        fig = viz.plot_skeletons_3d(
            allj,
            allv,
            colors=colors,
            labels=labels or None,  # nothing to draw: no legend
            styles=styles,
            rig=rig,
            title=f"frame {fid} (room frame)",
        )
        paths.append(viz.save_figure(fig, out_dir / f"skeletons3d_{short}.png"))
    if metrics is not None:
        curves = {}
        for key, name in (("detect3d_initial", "after fusion"), ("detect3d", "final")):
            d = metrics.get(key)
            if d and d["num_predictions"]:
                curves[name] = {"recall": d["recall"], "precision": d["precision"], "ap": d["ap"]}
        if "refine" not in metrics.get("stages", []):
            curves.pop("final", None)
        if curves:
            fig = viz.plot_pr_curves(curves, title="3D clinician detection (head & neck < 30 cm)")
            paths.append(viz.save_figure(fig, out_dir / "pr_curve.png"))
    return paths


def run_figures(dataset, workdir, metrics: dict, *, num_frames: int) -> list[str]:
    """:func:`make_figures` of the results a run wrote into ``workdir``."""
    records = pipeline.collect_results(workdir)
    return make_figures(dataset, records, workdir, metrics, num_frames=num_frames)


def skeleton_source_note(config) -> str:
    """What produced the prior experiments' single-view skeletons (printed and saved)."""
    if config.skeletons == "gt_noisy":
        return (
            "skeletons: gt_noisy (annotated 2D skeletons perturbed by a simulated detector "
            "and back-projected with depth; NOT the paper's pictorial-structures input)"
        )
    return "skeletons: pictorial (shipped detector + single-view 3DPS)"


def prior_experiment_data(config, workdir):
    """(workdir, frames, skeleton table, data info) of the Figure 4 experiments: the
    dataset of ``config.data``, its single-view skeletons (``config.skeletons``) and their
    prior features and labels."""
    workdir = pathlib.Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    ds = load_dataset(config.data)
    frames = collect_skeletons(ds, config, progress=False)
    table = crossval.skeleton_table(frames)
    info = {
        "dataset": getattr(ds, "source", "?"),
        "num_frames": len(frames),
        "days": sorted(int(d) for d in np.unique(table.day)),
        "num_skeletons": len(table),
        "positive_rate": float(table.labels.mean()),
        "spurious_generated": int(table.spurious.sum()),
        "skeleton_source": config.skeletons,
        "note": skeleton_source_note(config),
        "seconds_data": time.perf_counter() - t0,
    }
    return workdir, frames, table, info


# ------------------------------------------------------------------ refinement inputs

TRUTHS = ("centres", "surface")


def with_truth(dataset, data_config, progress=print):
    """``dataset`` with the 3D truth ``data_config.truth`` names ("centres": as stored;
    "surface": re-annotated on the depth surface, :mod:`mvpose_jax.data.surface`)."""
    truth = data_config.get("truth", "centres")
    if truth not in TRUTHS:
        raise ValueError(f"multiview experiment: data.truth must be one of {TRUTHS}, got {truth!r}")
    if truth == "centres":
        return dataset
    return surface_annotations(dataset, progress=progress)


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
      dict with ``gt`` (P, J, 3) room mm and ``valid`` (P, J) of the annotated people,
      ``init`` (N, J, 3), ``init_valid`` (N, J), ``support`` (N,) of the skeletons to refine
      (here N = P, one per person), ``scores`` (V, J, h, w), ``depth`` (V, H, W), ``rig``
      and the :class:`refine.EnergyConfig` to read the score maps with.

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
    return dict(
        gt=gt,
        valid=valid,
        init=init,
        init_valid=ivalid,
        support=support,
        scores=scores,
        depth=frame.depth,
        rig=frame.rig,
        energy_config=refine.EnergyConfig(),
    )


def pad(x, n, fill):
    """``x`` padded along its first axis to ``n`` rows of ``fill`` (ValueError beyond n)."""
    x = np.asarray(x)
    if len(x) > n:
        raise ValueError(f"multiview experiment: {len(x)} people exceed max_people={n}")
    return np.concatenate([x, np.full((n - len(x),) + x.shape[1:], fill, x.dtype)])


# ------------------------------------------------------------------ prior experiments' skeletons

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

    def frame(self, frame, *, label_thresh: float = 0.2) -> sources.FrameSkeletons:
        """The frame's detector + 3DPS skeletons, in the room frame, with their labels."""
        if frame.depth is None or frame.color is None:
            raise ValueError(
                f"pictorial: frame {frame.frame_id} has no images; load the "
                "dataset with its image root"
            )
        inputs = detector.prepare_inputs(
            frame.color, frame.depth, self.modality, self.scale, self.depth_norm
        )
        scores = detector.predict_scores(self._detector, inputs)
        config = dataclasses.replace(self._params.config, input_scale=self.scale)
        sk = jax.device_get(
            pictorial.detect_views(self._params, scores, frame.depth, frame.rig, config=config)
        )
        arrays = sources.rig_arrays(frame.rig)
        focal, principal, world_from_cam = arrays
        views = []
        for v in range(frame.num_views):
            keep = np.asarray(sk.valid[v], bool)
            uv = np.asarray(sk.uv[v], np.float64)[keep]
            jv = np.asarray(sk.joint_valid[v], bool)[keep]
            xyz = np.asarray(sk.xyz_cam[v], np.float64)[keep]
            room = xyz @ world_from_cam[v][:3, :3].T + world_from_cam[v][:3, 3]
            h, w = frame.depth.shape[1:]
            placed = geometry.in_image_bounds(uv[..., 0], uv[..., 1], w, h)
            kps, boxes = sources.view_targets(frame.persons2d[v])
            views.append(
                sources.ViewSkeletons(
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
        gt, gv, wfr = sources.room_ground_truth(frame)
        return sources.FrameSkeletons(frame.frame_id, frame.day, views, gt, gv, wfr)


def collect_skeletons(dataset, config, *, progress: bool = False) -> list[sources.FrameSkeletons]:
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
            frames.append(sources.gt_noisy_frame(frame, rng, config.noise, label_thresh=thresh))
        else:
            frames.append(source.frame(frame, label_thresh=thresh))
    return frames
