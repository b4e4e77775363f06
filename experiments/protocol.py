"""The paper's protocol on one's own annotated recordings: fine-tune, learn, fit, test.

    python -m experiments.protocol --config=configs/protocol.py \
        --config.data.annotations=DIR/annotations/mvor.json --config.data.root=DIR \
        --config.data.train_days=1,2,3 --config.data.test_days=4 \
        [--config.data.val_days=3] [--config.detector.train.steps=N] --workdir=W

Per fold (the given days, or with ``--config.protocol.folds=all`` every leave-one-day-out
split), each stage cached in the workdir so that a rerun continues where it stopped:

1. ``data_report.json``: the days' truth (2D keypoints and 3D persons are required on the
   training days) and, per camera, views whose images are missing or lack depth.
2. ``detector/``: the shipped detector fine-tuned on the fit days (training days less the
   validation days), validated and calibrated on the validation days; resumes from its
   checkpoints.
3. ``models/pictorial_rgbd``: 3DPS weights learned on the fit days from the shipped ones,
   operating point chosen on the validation days.
4. ``runs/{shipped,detector,adapted}/``: the pipeline on the test days with the shipped
   models; with the fine-tuned detector and the shipped 3DPS; with every stage adapted. The
   last two fit the prior and the part lengths on the training days; every run resumes
   from its ``results.jsonl``.

``W/metrics.json`` holds, for each run, single-view PCK per group, 3D error by support
(mean with its interval, median, share of joints off by more than 50 cm), 3D detection AP,
and the paired differences (adapted − shipped, adapted − detector) with 95 % intervals,
pooled over the folds. The adapted models are in ``W/models/`` (one fold) or
``W/fold_*/models/`` and load into ``experiments/run_pipeline.py`` with the overrides the
report prints.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import pathlib
import shutil
import time

import numpy as np

from experiments.cli import run_script
from experiments.protocol_report import RUNS, format_summary, summarise
from experiments.runs import build_pipeline, short_metrics, train_and_test
from mvpose_jax import evaluate, pipeline
from mvpose_jax.data.mvor import load_mvor
from mvpose_jax.detector import load_detector
from mvpose_jax.detector.evaluation import peak_results
from mvpose_jax.detector.train import train_and_evaluate
from mvpose_jax.files import write_json
from mvpose_jax.pictorial.model import load_params, save_params
from mvpose_jax.pipeline import adapt

STAGES = ("data", "detector", "pictorial", "detector_pck", "runs")


@dataclasses.dataclass(frozen=True)
class Fold:
    """One split of the recording days."""

    fit: tuple[int, ...]  # the detector and the 3DPS learn on these
    val: tuple[int, ...]  # the detector's checks and calibration, the 3DPS operating point
    test: tuple[int, ...]

    @property
    def train(self) -> tuple[int, ...]:
        """Every training day (the prior and the part lengths are fitted on them)."""
        return tuple(sorted(set(self.fit) | set(self.val)))

    @property
    def name(self) -> str:
        return "fold_test" + "_".join(str(d) for d in self.test)


def _days(value, what: str) -> tuple[int, ...]:
    try:
        return tuple(int(d) for d in value)
    except (TypeError, ValueError):
        raise ValueError(f"data.{what} must be a list of day numbers, got {value!r}") from None


def make_folds(config, days: list[int]) -> list[Fold]:
    """The folds of ``config.data`` / ``config.protocol.folds`` over the dataset's ``days``.

    Raises:
      ValueError: a day the dataset does not have (the message lists its days), a test day
        that is also a training day, no test day, or no validation day to be had.
    """
    have = sorted(int(d) for d in days)
    if config.protocol.folds == "all":
        if len(have) < 3:
            raise ValueError(
                f"protocol.folds=all needs at least 3 recording days (a fit, a validation and "
                f"a test day per fold); the dataset has days {have}"
            )
        return [
            Fold(
                tuple(d for d in have if d != t)[:-1], (tuple(d for d in have if d != t)[-1],), (t,)
            )
            for t in have
        ]
    if config.protocol.folds:
        raise ValueError(f"protocol.folds must be '' or 'all', got {config.protocol.folds!r}")
    train = _days(config.data.train_days, "train_days")
    val = _days(config.data.val_days, "val_days")
    test = _days(config.data.test_days, "test_days")
    for what, given in (("train_days", train), ("val_days", val), ("test_days", test)):
        unknown = sorted(set(given) - set(have))
        if unknown:
            raise ValueError(
                f"data.{what}: day(s) {unknown} not in the dataset, whose days are {have}"
            )
    if not train:
        raise ValueError(
            f"data.train_days is empty: name the training days (the dataset has {have})"
        )
    if not val:
        if len(train) < 2:
            raise ValueError(
                f"one training day ({list(train)}) and no data.val_days: name a validation day "
                f"(the dataset has days {have})"
            )
        val = train[-1:]
    fit = tuple(d for d in train if d not in val)
    if not fit:
        raise ValueError(f"every training day {list(train)} is a validation day: nothing to fit on")
    test = test or tuple(d for d in have if d not in train and d not in val)
    overlap = sorted(set(test) & (set(train) | set(val)))
    if overlap:
        raise ValueError(f"data.test_days {overlap} are also training or validation days")
    if not test:
        raise ValueError(
            f"no test day: the dataset's days {have} are all training or validation days"
        )
    return [Fold(fit, val, tuple(sorted(test)))]


def recording_report(ds, fold: Fold, min_depth_share: float) -> dict:
    """The truth of the fold's days and, per camera, dropped views and views without depth
    (every depth PNG is read, the colour PNGs only looked for).

    Raises:
      ValueError: the training days lack 2D keypoints or 3D persons (naming which).
    """
    truth = {}
    for what, days in (("train", fold.train), ("test", fold.test)):
        truth[what] = pipeline.truth_present(ds.split(list(days)))
    missing = [k for k in ("2d", "3d") if not truth["train"][k]]
    if missing:
        needs = {
            "2d": "2D keypoints ('annotations' with 'keypoints', not only_bbox): the detector "
            "and the 3DPS learn from them",
            "3d": "3D persons ('annotations3D'): the prior's labels and the part lengths need them",
        }
        raise ValueError(
            f"{ds.source}: the training days {list(fold.train)} have no "
            + "; no ".join(needs[k] for k in missing)
        )
    frames = []
    sub = ds.split(list(fold.train) + list(fold.test))
    for fid in sub.frame_ids:
        views, missing, shares = [], [], []
        for v, iid in enumerate(sub.image_ids_of(fid)):
            try:  # the views the pipeline would drop: a PNG missing or unreadable
                if not sub.color_path(iid).is_file():
                    raise FileNotFoundError(sub.color_path(iid))
                shares.append(pipeline.depth_share(sub.load_depth(iid)))
                views.append(v)
            except (FileNotFoundError, ValueError):
                missing.append(v)
        frames.append({"views": views, "missing_views": missing, "depth_valid": shares})
    quality = pipeline.view_quality(frames, min_depth_share=min_depth_share)
    return {"truth": truth, "view_quality": quality, "frames": len(frames)}


def _stage_done(path: pathlib.Path) -> dict | None:
    return json.loads(path.read_text()) if path.is_file() else None


def finetune_detector(config, ds, fold: Fold, fold_dir: pathlib.Path) -> pathlib.Path:
    """The shipped detector fine-tuned on ``fold.fit``, checked and calibrated on
    ``fold.val``; returns its export. A finished run is reused, an interrupted one resumed."""
    out = fold_dir / "detector"
    shipped_path = pipeline.resolve_asset(config.shipped.detector)
    _, shipped = load_detector(shipped_path)
    cfg = copy.deepcopy(config.detector)
    with cfg.unlocked():
        cfg.data.annotations = str(config.data.annotations)
        cfg.data.root = str(ds.root)
        cfg.data.corpus = ""
        cfg.data.days = fold.train
        cfg.data.val_days = fold.val
        # What the warm start needs to match: the shipped model and its inputs.
        for key in ("modality", "scale", "depth_norm"):
            cfg.data[key] = shipped.data.get(key, cfg.data.get(key))
        for key in ("arch", "width", "locref", "limb_fields"):
            cfg.model[key] = shipped.model.get(key, cfg.model.get(key, False))
        for key in ("limb_width", "limb_weight"):  # the limb head's targets and loss
            cfg.train[key] = shipped.get("train", {}).get(key, cfg.train[key])
        cfg.model.init_from = shipped_path
    done = _stage_done(out / "metrics.json")
    if not (done and done.get("step") == int(cfg.train.steps)):
        print(f"[protocol] {fold.name}: fine-tuning {shipped_path} for {cfg.train.steps} steps")
        train_and_evaluate(cfg, out, progress=False)
    return out / "export"


def detector_peaks(config, ds, fold: Fold, detector_dir, out: pathlib.Path) -> dict:
    """Per test image and part, whether the shipped and the fine-tuned detectors' peak is on
    an annotated joint (peak PCK); saved at ``out`` (reused when there)."""
    saved = _stage_done(out)
    if saved is None:
        test_ds = ds.split(list(fold.test))
        saved = {}
        for name, path in (
            ("shipped", pipeline.resolve_asset(config.shipped.detector)),
            ("adapted", str(detector_dir)),
        ):
            r = peak_results(*load_detector(path), test_ds)
            saved[name] = {"hit": r["hit"].tolist(), "counted": r["counted"].tolist()}
        write_json(out, saved)
    return saved


def learn_pictorial(config, ds, fold: Fold, detector_dir, out: pathlib.Path) -> pathlib.Path:
    """3DPS parameters for the fine-tuned detector, chosen on ``fold.val``; saved at ``out``
    (reused when there).

    Candidates: the weights learned on ``fold.fit`` (from the shipped ones with
    ``pictorial.warm_start``) at their validation operating point, the shipped weights at
    that kind of operating point re-chosen on the validation views, and the shipped
    parameters as they are. With ``pictorial.select`` the one with the highest validation
    PCK is kept (ties: the shipped, then the re-thresholded shipped), else the learned one;
    every candidate's validation PCK is in the saved metadata.
    """
    if (out / "params.json").is_file():
        return out
    model, dcfg = load_detector(detector_dir)
    kw = dict(depth_norm=dcfg.data.get("depth_norm", "metres"))
    modality, scale = dcfg.data.modality, float(dcfg.data.scale)
    fit_ds, val_ds = ds.split(list(fold.fit)), ds.split(list(fold.val))
    fit_views = adapt.collect_views(fit_ds, model, modality, scale, **kw)
    val_views = adapt.collect_views(val_ds, model, modality, scale, **kw)
    shipped, _ = load_params(pipeline.resolve_asset(config.shipped.pictorial))
    op_kw = dict(
        limits=tuple(config.pictorial.operating_point.limits),
        pck_thresh=float(config.eval.pck_thresh),
        criterion=str(config.pictorial.operating_point.get("criterion", "f1")),
    )
    learned, hist, op = adapt.learn_pictorial(
        fit_views,
        val_views,
        val_ds,
        shipped.config,
        config.pictorial.train.to_dict(),
        init=shipped if config.pictorial.warm_start else None,
        **op_kw,
    )
    candidates = {
        "shipped": shipped,
        "shipped_rethresholded": adapt.choose_operating_point(shipped, val_views, val_ds, **op_kw)[
            0
        ],
        "learned": learned,
    }
    val_pck = {}
    for name, params in candidates.items():
        results, _ = adapt.run_views(params, val_views)
        rep = evaluate.pck2d(val_ds, results, float(config.eval.pck_thresh), keypoints="keypoints")
        val_pck[name] = rep["mean"]
    chosen = max(val_pck, key=val_pck.get) if config.pictorial.select else "learned"
    save_params(
        candidates[chosen],
        out,
        metadata={
            "chosen": chosen,
            "val_pck": val_pck,
            "fit_days": list(fold.fit),
            "val_days": list(fold.val),
            "detector": str(detector_dir),
            "warm_start": str(config.shipped.pictorial) if config.pictorial.warm_start else None,
            "train_views": len(fit_views),
            "num_positives": hist.get("num_positives"),
            "final_loss": hist["loss"][-1],
            "learned_operating_point": {
                k: op[k]
                for k in ("threshold", "max_per_image", "f1", "pck", "criterion")
                if k in op
            },
        },
    )
    print(
        f"[protocol] {fold.name}: 3DPS on the validation days, PCK "
        + ", ".join(f"{k} {v:.1f}" for k, v in val_pck.items())
        + f": keeping {chosen}"
    )
    return out


def _save_chain_models(pl, metrics: dict, models_dir: pathlib.Path) -> None:
    """Writes the prior and the part lengths a run fitted on the training days (what
    ``run_pipeline`` loads): ``prior_rgbd/forest.skops`` unless it could not be fitted, and
    ``part_lengths.json``."""
    info = metrics["run"]
    saved = {"part_lengths_mm": np.asarray(pl.part_lengths, np.float64).tolist()}
    if "prior_skipped" in info:
        saved["prior_skipped"] = info["prior_skipped"]
    elif pl.use_prior:
        saved["prior_training"] = info.get("prior_training")
        pl.forest.save(models_dir / "prior_rgbd" / "forest.skops")
    write_json(models_dir / "part_lengths.json", saved)


def run_chain(name, config, ds, fold: Fold, fold_dir, detector_dir, pictorial_dir, models_dir):
    """One pipeline run of :data:`RUNS` on the fold's test days
    (:func:`experiments.runs.train_and_test`: the prior and part lengths fitted on the
    training days where the run adapts them); returns its metrics."""
    adapt_det, adapt_ps, fit_chain = RUNS[name]
    cfg = copy.deepcopy(config.pipeline)
    with cfg.unlocked():
        cfg.models.detector = str(detector_dir) if adapt_det else config.shipped.detector
        cfg.models.pictorial = str(pictorial_dir) if adapt_ps else config.shipped.pictorial
        cfg.models.prior = config.shipped.prior
    run_dir = fold_dir / "runs" / name
    pl = build_pipeline(cfg)
    train_ds = ds.split(list(fold.train)) if fit_chain else None
    metrics = train_and_test(pl, train_ds, ds.split(list(fold.test)), run_dir, cfg, progress=False)
    metrics["prior_skipped"] = metrics["run"].get("prior_skipped")
    if fit_chain:
        _save_chain_models(pl, metrics, models_dir if name == "adapted" else run_dir / "models")
    write_json(run_dir / "metrics.json", short_metrics(metrics))
    return metrics


def _pipeline_overrides(models_dir: pathlib.Path) -> str:
    """The ``run_pipeline`` flags that load the adapted models."""
    saved = json.loads((models_dir / "part_lengths.json").read_text())
    prior = models_dir / "prior_rgbd" / "forest.skops"
    return (
        f"--config.models.detector={models_dir / 'detector_rgbd'} "
        f"--config.models.pictorial={models_dir / 'pictorial_rgbd'} "
        + (f"--config.models.prior={prior} " if prior.is_file() else "--config.stages.prior=False ")
        + f"--config.refine.part_lengths='{tuple(saved['part_lengths_mm'])}'"
    )


def run_fold(config, ds, fold: Fold, workdir: pathlib.Path, models_dir: pathlib.Path) -> dict:
    """Every stage of one fold, each reused when its output is there; returns its record."""
    fold_dir = workdir / fold.name
    fold_dir.mkdir(parents=True, exist_ok=True)
    times_path = fold_dir / "stage_seconds.json"
    times = _stage_done(times_path) or {}

    def timed(stage, fn):
        t0 = time.perf_counter()
        out = fn()
        times.setdefault(stage, time.perf_counter() - t0)  # the first (real) run's time
        write_json(times_path, times)
        if config.protocol.get("stop_after", "") == stage:
            raise SystemExit(f"[protocol] stopped after stage {stage!r} (protocol.stop_after)")
        return out

    def data_stage():
        path = fold_dir / "data_report.json"
        rep = _stage_done(path)
        if rep is None:
            rep = recording_report(ds, fold, float(config.protocol.min_depth_share))
            write_json(path, rep)
        note = pipeline.format_view_quality(rep["view_quality"])
        if note:
            print(f"[protocol] {fold.name}: the recording lacks views or depth\n{note}")
        return rep

    report = timed("data", data_stage)
    export = timed("detector", lambda: finetune_detector(config, ds, fold, fold_dir))
    det_dir = models_dir / "detector_rgbd"
    if not (det_dir / "config.json").is_file():
        shutil.copytree(export, det_dir, dirs_exist_ok=True)
    ps_dir = timed(
        "pictorial",
        lambda: learn_pictorial(config, ds, fold, det_dir, models_dir / "pictorial_rgbd"),
    )
    timed(
        "detector_pck", lambda: detector_peaks(config, ds, fold, det_dir, fold_dir / "peaks.json")
    )

    def runs_stage():
        return {
            r: short_metrics(run_chain(r, config, ds, fold, fold_dir, det_dir, ps_dir, models_dir))
            for r in RUNS
        }

    metrics = timed("runs", runs_stage)
    return {
        "fold": dataclasses.asdict(fold),
        "data_report": report,
        "detector": _stage_done(fold_dir / "detector" / "metrics.json"),
        "pictorial": json.loads((ps_dir / "params.json").read_text()).get("metadata"),
        "runs": {
            r: {
                k: m.get(k)
                for k in ("pck2d", "pck2d_coco", "errors3d", "num_frames", "prior_skipped")
            }
            for r, m in metrics.items()
        },
        "stage_seconds": times,
        "run_pipeline_overrides": _pipeline_overrides(models_dir),
    }


def run_protocol(config, workdir: str | None = None) -> dict:
    """``experiments/protocol.py``: every fold, then the pooled summary in ``metrics.json``."""
    if not config.data.annotations:
        raise ValueError("set config.data.annotations (the dataset's annotation JSON)")
    workdir = pathlib.Path(workdir or "outputs/protocol")
    ann = pathlib.Path(config.data.annotations)
    if not ann.is_file():
        raise FileNotFoundError(f"annotation file not found: {ann}")
    root = pathlib.Path(config.data.root) if config.data.root else ann.resolve().parent.parent
    ds = load_mvor(ann, root=root)
    folds = make_folds(config, list(ds.days))
    t0 = time.perf_counter()
    records = []
    for f in folds:
        models_dir = workdir / ("models" if len(folds) == 1 else f"{f.name}/models")
        records.append(run_fold(config, ds, f, workdir, models_dir))
    summary = summarise(
        ds, {d for f in folds for d in f.test}, [workdir / f.name for f in folds], config
    )
    metrics = {
        "dataset": {"annotations": str(ann), "root": str(root), "days": list(ds.days)},
        "folds": records,
        **summary,
        "seconds_this_run": time.perf_counter() - t0,
        "config": config.to_dict(),
    }
    write_json(workdir / "metrics.json", metrics)
    print(format_summary(summary))
    for r in records:
        ps = r["pictorial"]
        print(
            f"\n{r['fold']}: 3DPS kept: {ps['chosen']} (validation PCK "
            + ", ".join(f"{k} {v:.1f}" for k, v in ps["val_pck"].items())
            + f"); run_pipeline with the adapted models:\n  {r['run_pipeline_overrides']}"
        )
    return metrics


if __name__ == "__main__":
    run_script(run_protocol, "configs/protocol.py", "outputs/protocol", "output folder")
