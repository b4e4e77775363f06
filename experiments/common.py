"""Helpers shared by the experiment scripts: flags, configs, datasets, pipeline runs, figures."""

from __future__ import annotations

import importlib.util
import json
import pathlib
import time
from collections.abc import Callable, Sequence

import numpy as np
from absl import app, flags, logging
from ml_collections import config_flags

from configs.synthetic import get_config as synthetic_config
from mvpose_jax import distributed, geometry, pipeline, runtime, viz
from mvpose_jax.data.mvor import load_mvor
from mvpose_jax.data.synthetic import generate_dataset
from mvpose_jax.files import write_json_atomic
from mvpose_jax.skeleton import NUM_JOINTS


def run_script(
    run: Callable, default_config: str, default_workdir: str | None, workdir_help: str
) -> None:
    """The command line of an experiment: ``--config`` (a config file, locked) and
    ``--workdir``; calls ``run(config, workdir)`` under ``absl.app``."""
    config = config_flags.DEFINE_config_file("config", default_config, lock_config=True)
    workdir = flags.DEFINE_string("workdir", default_workdir, workdir_help)

    def main(argv):
        if len(argv) > 1:
            raise app.UsageError(f"unexpected arguments {argv[1:]}")
        runtime.configure()  # CPU-only: no accelerator probe; persistent compilation cache
        logging.set_verbosity(logging.WARNING)  # checkpoint-library chatter
        run(config.value, workdir.value)

    app.run(main)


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


def load_dataset(data_cfg):
    """The configured MVOR-layout dataset, generating the synthetic one when needed."""
    if data_cfg.annotations:
        ann = pathlib.Path(data_cfg.annotations)
        root = pathlib.Path(data_cfg.root) if data_cfg.root else ann.parent.parent
        ds = load_mvor(ann, root=root)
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
        ds = load_mvor(ann, root=ann.parent.parent)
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


def write_json(path, data) -> pathlib.Path:
    """Writes an experiment's JSON output atomically (indented, NumPy values converted)."""
    return write_json_atomic(path, data, indent=1, default=json_default)


def json_default(x):
    """``json.dumps`` fallback: NumPy scalars and arrays as Python values, the rest as str."""
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


def short_metrics(m: dict) -> dict:
    """Metrics without the long per-prediction lists (kept in the evaluate outputs)."""
    out = dict(m)
    for key in ("detect3d", "detect3d_initial"):
        if key in out:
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
    """
    workdir = pathlib.Path(workdir)
    train_dir = workdir / "train" if train_dir is None else pathlib.Path(train_dir)
    info = {}
    prior_ok = True
    t0 = time.perf_counter()
    if train_ds is not None and pl.use_prior:
        pipeline.run_dataset(pl, train_ds, train_dir, progress=progress, prior=False, refine=False)
        distributed.barrier("train_skeletons")  # every process's share is on disk
        wanted = set(train_ds.frame_ids)
        train_recs = [r for r in pipeline.collect_results(train_dir) if r["frame_id"] in wanted]
        try:
            forest, info["prior_training"] = pipeline.fit_prior(
                train_recs, train_ds, config.prior.forest
            )
            pl.set_forest(forest)
        except ValueError as exc:
            # Documented degradation: a training set the forest cannot learn from (no
            # skeletons, or only one class) runs the test frames without the prior.
            info["prior_skipped"] = str(exc)
            print(f"[pipeline] prior not trained, test frames run without it: {exc}")
            prior_ok = False
    if train_ds is not None and pl.use_refine and not len(config.refine.part_lengths):
        pl.set_part_lengths(pipeline.gt_part_lengths(train_ds))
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
    metrics["run"] = info
    metrics["stage_seconds"] = dict(pl.times.seconds)
    metrics["skipped_stages"] = dict(pl.skipped)
    if not prior_ok:
        metrics["skipped_stages"]["prior"] = info["prior_skipped"]
    return metrics


def gt_room(dataset, fid) -> tuple[np.ndarray, np.ndarray]:
    """(P, J, 3) room-frame 3D ground truth (mm) and (P, J) validity of a dataset's frame."""
    rig = dataset.rig_for(fid)
    people = dataset.persons3d(fid)
    if not people:
        return np.zeros((0, NUM_JOINTS, 3)), np.zeros((0, NUM_JOINTS), bool)
    ref = np.array([p.keypoints for p in people], np.float32)
    valid = np.array([p.valid for p in people], bool)
    return np.asarray(geometry.ref_to_world(rig, ref), np.float64), valid


def make_figures(
    dataset, records: Sequence[dict], out_dir, metrics: dict | None = None, *, num_frames: int = 3
) -> list[str]:
    """Figures of a run: projections into every view, a 3D plot, the PR curve.

    Frames drawn: the first ``num_frames`` (in frame-id order) that have both predictions and
    ground truth, else the first ones with predictions.

    Returns:
      The paths written.
    """
    out_dir = pathlib.Path(out_dir)
    ok = [r for r in sorted(records, key=lambda r: r["frame_id"]) if "error" not in r]
    chosen = [r for r in ok if r["skeletons"] and dataset.persons3d(r["frame_id"])]
    chosen += [r for r in ok if r["skeletons"] and r not in chosen]
    paths = []
    for rec in chosen[:num_frames]:
        fid = rec["frame_id"]
        rig = dataset.rig_for(fid)
        fi = pipeline.load_frame(dataset, fid)
        sk = np.array(
            [np.reshape(s["keypoints3D_room"], (NUM_JOINTS, 3)) for s in rec["skeletons"]]
        )
        valid = np.array([s["valid"] for s in rec["skeletons"]], bool)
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
        gt, gt_valid = gt_room(dataset, fid)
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
            labels=labels,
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
