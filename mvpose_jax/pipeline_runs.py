"""Experiments of the whole pipeline: a run on a dataset, the demo, leave-one-day-out CV.

Library side of ``experiments/run_pipeline.py``, ``experiments/demo.py`` and
``experiments/crossval.py`` (the scripts only parse flags). Every run writes into its
workdir:

* ``results.jsonl`` (one line per finished frame; an interrupted run resumes from it),
* ``predictions3d.json`` / ``predictions3d_initial.json`` / ``detections2d.json`` /
  ``skeletons_room.json`` (:func:`mvpose_jax.pipeline.export_predictions`),
* ``metrics.json`` (the numbers below) and figures (``views_<frame>.png``: the 3D skeletons
  projected into every view; ``skeletons3d_<frame>.png``; ``pr_curve.png``).

The metrics are the paper's: single-view PCK (MVOR protocol) of every single-view skeleton
(Table 1's setting), 3D part error by number of supporting views before and after the
refinement (Table 2), and 3D detection precision–recall with AP (Figure 4(b)), all from
:mod:`mvpose_jax.evaluate`.

Training inside an experiment: the random-forest prior is fitted on the training frames'
single-view skeletons (the pipeline's own detector + pictorial output, labelled against the
2D ground truth as in :func:`mvpose_jax.prior.label_skeletons`), and the refinement's mean
part lengths are those of the training frames' 3D ground truth. The detector and the
pictorial-structures parameters are the shipped ones (trained on separate synthetic data).
"""

from __future__ import annotations

import json
import pathlib
import time
from collections.abc import Sequence

import numpy as np

from mvpose_jax import distributed, geometry, pipeline, viz
from mvpose_jax.skeleton import NUM_JOINTS

# --------------------------------------------------------------------------- training


def gt_part_lengths(dataset) -> np.ndarray:
    """(9,) mean part lengths, mm, of a dataset's 3D ground truth (per ``TREE_EDGES`` edge)."""
    from mvpose_jax.multiview.refine import mean_part_lengths

    people = [p for fid in dataset.frame_ids for p in dataset.persons3d(fid)]
    if not people:
        raise ValueError(f"{dataset.source}: no 3D ground truth to measure part lengths on")
    return np.asarray(mean_part_lengths(people), np.float32)


def prior_training_set(records: Sequence[dict], dataset, *, thresh: float = 0.2):
    """Features, labels and frame groups of the single-view skeletons of some results.

    Args:
      records: pipeline results (``detections2d`` with ``keypoints3D_room``).
      dataset: the dataset holding their 2D ground truth.
      thresh: PCK threshold of the labels (fraction of the larger box side).

    Returns:
      (features (N, F), labels (N,) bool, groups (N,) int frame index).
    """
    from mvpose_jax.prior import label_skeletons, skeleton_features

    feats, labels, groups = [], [], []
    for g, rec in enumerate(records):
        if "error" in rec or not rec["detections2d"]:
            continue
        by_image: dict[int, list[dict]] = {}
        for d in rec["detections2d"]:
            by_image.setdefault(int(d["image_id"]), []).append(d)
        for iid, dets in by_image.items():
            uv = np.array([np.reshape(d["keypoints"], (NUM_JOINTS, 3))[:, :2] for d in dets])
            persons = [
                p
                for p in dataset.persons2d(iid)
                if p.role == "clinician" and not p.only_bbox and np.any(p.keypoints[:, 2] > 0)
            ]
            gt_kp = np.array([p.keypoints for p in persons]).reshape(-1, NUM_JOINTS, 3)
            gt_box = np.array([p.bbox for p in persons]).reshape(-1, 4)
            lab = label_skeletons(uv, np.ones(uv.shape[:2], bool), gt_kp, gt_box, thresh=thresh)
            room = np.array([np.reshape(d["keypoints3D_room"], (NUM_JOINTS, 3)) for d in dets])
            valid = np.array([d["joint_valid"] for d in dets], bool)
            score = np.array([d["score"] for d in dets], np.float64)
            feats.append(skeleton_features(room, valid, score))
            labels.append(lab)
            groups.append(np.full(len(dets), g))
    if not feats:
        raise ValueError("prior_training_set: the training frames gave no single-view skeletons")
    return np.concatenate(feats), np.concatenate(labels), np.concatenate(groups)


def fit_prior(records: Sequence[dict], dataset, forest_cfg, *, thresh: float = 0.2):
    """Fits the auto-context forest on the single-view skeletons of training results.

    Args:
      forest_cfg: ``n_layers``, ``test_layer``, ``n_estimators``, ``max_depth``, ``n_folds``,
        ``flip_augment``, ``seed`` (``configs/pipeline.py``'s ``prior.forest``).

    Returns:
      (the fitted :class:`mvpose_jax.prior.AutoContextForest`, a dict of training counts).
    """
    from mvpose_jax.prior import AutoContextForest

    x, y, groups = prior_training_set(records, dataset, thresh=thresh)
    if y.all() or not y.any():
        raise ValueError(
            f"fit_prior: the {len(y)} training skeletons are all "
            f"{'positive' if y.all() else 'negative'}; the prior needs both"
        )
    forest = AutoContextForest(
        n_layers=int(forest_cfg.n_layers),
        n_estimators=int(forest_cfg.n_estimators),
        max_depth=int(forest_cfg.max_depth),
        seed=int(forest_cfg.seed),
        flip_augment=bool(forest_cfg.flip_augment),
        n_folds=int(min(forest_cfg.n_folds, max(2, len(np.unique(groups))))),
        test_layer=int(forest_cfg.test_layer) or None,
    )
    forest.fit(x, y, groups=groups)
    return forest, {
        "num_skeletons": int(len(y)),
        "positive_rate": float(y.mean()),
        "num_frames": int(len(np.unique(groups))),
    }


# --------------------------------------------------------------------------- evaluation


def evaluate_records(dataset, records: Sequence[dict], out_dir) -> dict:
    """The paper's metrics of pipeline results on the frames of ``dataset``.

    Writes the predictions files into ``out_dir`` and scores them with
    :mod:`mvpose_jax.evaluate` exactly as its CLI would.

    Returns:
      {"pck2d", "errors3d_initial", "errors3d", "detect3d", "detect3d_initial",
       "num_frames", "num_failed_frames", "stages", "files"}.
    """
    from mvpose_jax import evaluate

    records = [r for r in records if r["frame_id"] in set(dataset.frame_ids)]
    failed = [r["frame_id"] for r in records if "error" in r]
    paths = pipeline.export_predictions(records, out_dir)
    ok = [r for r in records if "error" not in r]
    stages = sorted({s for r in ok for s in r["stages"]}, key=pipeline.STAGES.index)
    return {
        "pck2d": evaluate.pck2d(dataset, paths["detections2d"]),
        "errors3d_initial": evaluate.errors3d(dataset, paths["predictions3d_initial"]),
        "errors3d": evaluate.errors3d(dataset, paths["predictions3d"]),
        "detect3d": evaluate.detect3d(dataset, paths["predictions3d"]),
        "detect3d_initial": evaluate.detect3d(dataset, paths["predictions3d_initial"]),
        "num_frames": len(ok),
        "num_failed_frames": len(failed),
        "failed_frames": failed,
        "stages": stages,
        "files": paths,
    }


def format_report(metrics: dict, title: str = "") -> str:
    """The paper-style tables of :func:`evaluate_records`'s metrics."""
    from mvpose_jax import evaluate

    refined = "refine" in metrics["stages"]
    lines = []
    if title:
        lines += [title, "=" * len(title)]
    lines.append(
        f"stages run: {' -> '.join(metrics['stages'])}   frames: {metrics['num_frames']}"
        + (f" ({metrics['num_failed_frames']} failed)" if metrics["num_failed_frames"] else "")
    )
    lines += [
        "",
        "Single-view PCK@0.2 (MVOR protocol), every single-view skeleton (Table 1)",
        evaluate.format_pck(metrics["pck2d"]),
        "",
    ]
    lines += [
        "Initial 3D skeletons (after fusion)",
        evaluate.format_errors3d(metrics["errors3d_initial"]),
        "",
    ]
    if refined:
        lines += ["After multi-view refinement", evaluate.format_errors3d(metrics["errors3d"]), ""]
    else:
        lines += ["(refinement did not run: no 'after' table)", ""]
    lines += [
        "3D detection after fusion" + (" and refinement" if refined else ""),
        evaluate.format_detect3d(metrics["detect3d"]),
    ]
    return "\n".join(lines)


def _gt_room(dataset, fid) -> tuple[np.ndarray, np.ndarray]:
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
        gt, gt_valid = _gt_room(dataset, fid)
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


def _write_json(path, data) -> None:
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, default=_json_default))
    tmp.replace(path)


def _json_default(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


def _short_metrics(m: dict) -> dict:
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


# --------------------------------------------------------------------------- runs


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
            forest, info["prior_training"] = fit_prior(train_recs, train_ds, config.prior.forest)
            pl.set_forest(forest)
        except ValueError as exc:
            # Documented degradation: a training set the forest cannot learn from (no
            # skeletons, or only one class) runs the test frames without the prior.
            info["prior_skipped"] = str(exc)
            print(f"[pipeline] prior not trained, test frames run without it: {exc}")
            prior_ok = False
    if train_ds is not None and pl.use_refine and not len(config.refine.part_lengths):
        pl.part_lengths = gt_part_lengths(train_ds)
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
    metrics = evaluate_records(test_ds, records, workdir)
    metrics["run"] = info
    metrics["stage_seconds"] = dict(pl.times.seconds)
    metrics["skipped_stages"] = dict(pl.skipped)
    if not prior_ok:
        metrics["skipped_stages"]["prior"] = info["prior_skipped"]
    return metrics


def run_experiment(config, workdir: str | None = None) -> dict:
    """``experiments/run_pipeline.py``: the pipeline on ``config.data`` with metrics.

    With ``data.train_days`` set, the prior and part lengths are fitted on those days and
    the remaining days (or ``data.days``) are the test frames; otherwise the shipped
    models are used as they are (``models.prior`` must then name a forest, or the prior is
    skipped when ``stages.prior`` is False).
    """
    distributed.initialize_distributed(config.distributed)
    workdir = pathlib.Path(workdir or config.output)
    ds = pipeline.open_dataset(config.data.annotations, config.data.root)
    train_days = [int(d) for d in config.data.train_days]
    test_days = [int(d) for d in (config.data.days or [d for d in ds.days if d not in train_days])]
    if not test_days:
        raise ValueError(
            f"no test days: the dataset has days {ds.days} and train_days {train_days}"
        )
    test_ds = ds.split(test_days)
    train_ds = ds.split(train_days) if train_days else None
    if config.data.max_frames:
        keep = set(test_ds.frame_ids[: int(config.data.max_frames)])
        test_ds = test_ds.subset(keep)
    pl = build_pipeline(config)
    metrics = train_and_test(
        pl, train_ds, test_ds, workdir, config, progress=bool(config.runner.progress)
    )
    if _is_main():
        metrics["dataset"] = {
            "annotations": str(config.data.annotations),
            "test_days": test_days,
            "train_days": train_days,
        }
        metrics["figures"] = make_figures(
            test_ds,
            pipeline.collect_results(workdir),
            workdir,
            metrics,
            num_frames=int(config.figures.num_frames),
        )
        metrics["config"] = config.to_dict()
        _write_json(workdir / "metrics.json", _short_metrics(metrics))
        print(format_report(metrics, f"Pipeline on {config.data.annotations} (days {test_days})"))
    return metrics


def _is_main() -> bool:
    import jax

    return jax.process_index() == 0


def synthetic_dataset(syn_cfg, *, progress: bool = True) -> pathlib.Path:
    """Generates (once) the synthetic dataset of ``syn_cfg``; returns its annotation file.

    An existing dataset in ``syn_cfg.out`` with the same number of frames, days and seed is
    reused.
    """
    from mvpose_jax.data.synthetic import generate_dataset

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
    scfg = pipeline.load_config(_repo_file("configs/synthetic.py"), syn_cfg.variant or None)
    scfg.frames = int(syn_cfg.frames)
    scfg.days = int(syn_cfg.days)
    scfg.seed = int(syn_cfg.seed)
    return pathlib.Path(generate_dataset(out, scfg, progress=progress))


def _repo_file(rel: str) -> pathlib.Path:
    here = pathlib.Path(__file__).resolve().parent.parent
    p = here / rel
    if not p.is_file():
        p = pathlib.Path(rel)
    return p


def run_demo(config, workdir: str | None = None) -> dict:
    """``make demo``: synthetic OR → shipped models → pipeline on the test day → tables."""
    t_all = time.perf_counter()
    workdir = pathlib.Path(workdir or config.output)
    print(
        f"[demo] 1/4 rendering a synthetic operating room ({config.synthetic.frames} frames, "
        f"{config.synthetic.days} days) into {config.synthetic.out}"
    )
    ann = synthetic_dataset(config.synthetic)
    ds = pipeline.open_dataset(str(ann))
    train_ds = ds.split([int(d) for d in config.train_days])
    test_ds = ds.split([int(d) for d in config.test_days])
    print(
        f"[demo] 2/4 loading the shipped models; train days {list(config.train_days)} "
        f"({len(train_ds)} frames), test days {list(config.test_days)} ({len(test_ds)} frames)"
    )
    models, notes = {}, []
    try:
        pipeline.resolve_asset(config.pipeline.models.pictorial)
    except FileNotFoundError as exc:
        from mvpose_jax import pictorial

        # Documented degradation: without trained pictorial-structures parameters the
        # single-view stage is the per-part argmax baseline (one skeleton per view).
        models["pictorial_params"] = pictorial.argmax_params()
        notes.append(
            f"{exc}: single-view skeletons come from the per-part argmax baseline "
            "(one skeleton per view), NOT the trained 3D pictorial structures"
        )
        print(f"[demo] {notes[-1]}")
    try:
        pl = build_pipeline(config.pipeline, **models)
    except FileNotFoundError as exc:
        raise FileNotFoundError(
            f"{exc}. The demo uses the models shipped in mvpose_jax/assets (detector: "
            "experiments/train_detector.py with configs/detector.py:shipped; pictorial "
            "parameters: experiments/single_view.py); point --config.pipeline.models.detector "
            "/ .pictorial at your own to use others"
        ) from None
    print("[demo] 3/4 fitting the prior on the training day, then running the test day")
    metrics = train_and_test(
        pl,
        train_ds,
        test_ds,
        workdir,
        config.pipeline,
        progress=bool(config.pipeline.runner.progress),
    )
    print("[demo] 4/4 figures")
    metrics["figures"] = make_figures(
        test_ds,
        pipeline.collect_results(workdir),
        workdir,
        metrics,
        num_frames=int(config.figures.num_frames),
    )
    metrics["seconds_total"] = time.perf_counter() - t_all
    metrics["notes"] = notes
    metrics["config"] = config.to_dict()
    _write_json(workdir / "metrics.json", _short_metrics(metrics))
    print()
    print(
        format_report(metrics, f"mvpose_jax demo: synthetic OR, test day {list(config.test_days)}")
    )
    for note in notes:
        print(f"NOTE: {note}")
    print(f"\nfigures: {', '.join(metrics['figures'])}")
    print(f"metrics: {workdir / 'metrics.json'}   total {metrics['seconds_total']:.0f} s")
    return metrics


def run_crossval(config, workdir: str | None = None) -> dict:
    """Leave-one-day-out cross-validation of the whole pipeline (the paper's 4 folds).

    Args:
      config: the pipeline config (``configs/pipeline.py``); the dataset is
        ``config.data.annotations``, or, when that is empty, the synthetic one of
        ``config.synthetic``; ``config.crossval.max_frames_per_day`` (0 = all) caps each
        day's frames.

    For each day: the prior and part lengths are fitted on the other days, the pipeline runs
    on the held-out day (``fold_<day>/``). The training days' single-view skeletons come from
    one shared pass (``front/``). The pooled metrics score all folds' predictions together;
    per-fold metrics are kept beside them.
    """
    workdir = pathlib.Path(workdir or config.output)
    if config.data.annotations:
        ds = pipeline.open_dataset(config.data.annotations, config.data.root, config.data.days)
    else:
        ds = pipeline.open_dataset(str(synthetic_dataset(config.synthetic)))
    days = ds.days
    if len(days) < 2:
        raise ValueError(f"cross-validation needs at least 2 days, the dataset has {days}")
    cap = int(config.crossval.max_frames_per_day)
    by_day = {d: ds.split([d]).frame_ids[: cap or None] for d in days}
    pl = build_pipeline(config)
    folds, records = {}, []
    for d in days:
        train_days = [x for x in days if x != d]
        print(f"[crossval] fold: test day {d}, train days {train_days}")
        test_ds = ds.subset(by_day[d])
        train_ds = ds.subset(f for x in train_days for f in by_day[x])
        fold_dir = workdir / f"fold_{d}"
        m = train_and_test(
            pl,
            train_ds,
            test_ds,
            fold_dir,
            config,
            train_dir=workdir / "front",
            progress=bool(config.runner.progress),
        )
        m["train_days"], m["test_day"] = train_days, d
        folds[str(d)] = _short_metrics(m)
        print(format_report(m, f"fold: test day {d}"))
        records += [
            r for r in pipeline.collect_results(fold_dir) if r["frame_id"] in set(by_day[d])
        ]
    tested = ds.subset(r["frame_id"] for r in records)
    pooled = evaluate_records(tested, records, workdir)
    pooled["folds"] = folds
    pooled["config"] = config.to_dict()
    pooled["figures"] = make_figures(
        tested, records, workdir, pooled, num_frames=int(config.figures.num_frames)
    )
    _write_json(workdir / "metrics.json", _short_metrics(pooled))
    print(
        format_report(
            pooled, f"{len(days)}-fold leave-one-day-out cross-validation (pooled over folds)"
        )
    )
    return pooled
