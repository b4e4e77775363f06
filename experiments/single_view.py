"""Table 1: single-view pose estimation (Deep3DPS settings, 2D PS, detector argmax), PCK.

    python -m experiments.single_view --config=configs/single_view.py[:smoke] \
        [--workdir=outputs/single_view]

A setting is "<mode>:<modality>[:<decoding>]" with mode in {"3dps", "2dps", "argmax"},
modality one of the detector checkpoints' ("rgbd", "rgb", "depth") and an optional
multi-person decoding ("nms" or "exclusive", :class:`~mvpose_jax.pictorial.PSConfig`) that
overrides ``config.pictorial.decoding`` for that setting (such a setting is never shipped),
and an optional limb option: ``nolimb`` (the limb term off: fit, operating point and test)
or ``truthlimb`` (the limb term fed with fields drawn from the views' own annotations, the
bound of what any limb head can add over the same candidates; never shipped).
For each modality the detector runs once over the training and test views; each 3DPS/2DPS
setting is fitted by the structured SVM (:func:`mvpose_jax.pictorial.learning.fit`) on the
training views; every setting is then run on each test view as a single image and scored
with the MVOR PCK protocol (:func:`mvpose_jax.evaluate.pck2d`). Two ceilings computed from
the test truth follow the table (:mod:`mvpose_jax.evaluate.ceilings`): the annotated
skeletons themselves, and per detector of a 3DPS setting the best skeleton of each person
that its candidates allow.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import pathlib
import time

import numpy as np

from experiments import cli
from experiments.table1_report import (
    draw_detections,
    draw_pr_curves,
    format_by_size,
    format_intervals,
    format_table,
    jsonable,
    pck_by_size,
    pck_differences,
    pck_intervals,
    pck_row,
    worst_views,
    write_table1,
)
from mvpose_jax import detector, evaluate
from mvpose_jax.data import mvor, synthetic
from mvpose_jax.data.shards import dataset_paths, read_manifest
from mvpose_jax.detector.targets import DEFAULT_LIMB_WIDTH
from mvpose_jax.files import write_json
from mvpose_jax.pictorial.config import DECODINGS, PSConfig
from mvpose_jax.pictorial.model import argmax_params, save_params
from mvpose_jax.pipeline import adapt

_MODES = ("3dps", "2dps", "argmax")
#: setting options that change the limb term: off ("nolimb"), or fed with limb fields drawn
#: from the views' own annotations ("truthlimb", a diagnostic upper bound, never shipped).
_LIMB_OPTIONS = {"nolimb": None, "truthlimb": "truth"}


def parse_setting(setting: str) -> tuple[str, str]:
    """ "3dps:rgbd" (or "3dps:rgbd:nms", "3dps:rgbd:nolimb") → ("3dps", "rgbd") with checks."""
    if ":" not in setting:
        raise ValueError(
            f"setting {setting!r} must be '<mode>:<modality>[:<decoding>][:nolimb|:truthlimb]'"
        )
    mode, modality = setting.split(":")[:2]
    setting_options(setting)
    if mode not in _MODES:
        raise ValueError(f"setting {setting!r}: mode must be one of {_MODES}")
    if modality not in detector.MODALITY_CHANNELS:
        raise ValueError(f"setting {setting!r}: modality must be rgbd, rgb or depth")
    return mode, modality


def setting_options(setting: str) -> tuple[str | None, bool]:
    """(decoding or None, limb term) of a setting: "3dps:rgbd:nms" → ("nms", True),
    "3dps:rgbd:nolimb" → (None, False), "3dps:rgbd:truthlimb" → (None, True)."""
    options = setting.split(":")[2:]
    unknown = [o for o in options if o not in DECODINGS and o not in _LIMB_OPTIONS]
    decodings = [o for o in options if o in DECODINGS]
    limbs = [o for o in options if o in _LIMB_OPTIONS]
    if unknown or len(decodings) > 1 or len(limbs) > 1 or len(set(options)) != len(options):
        raise ValueError(
            f"setting {setting!r}: options after the modality must be at most one decoding "
            f"of {DECODINGS} and at most one of {sorted(_LIMB_OPTIONS)}"
        )
    return (decodings[0] if decodings else None), setting_limbs(setting) is not None


def setting_limbs(setting: str) -> str | None:
    """Where a setting's limb fields come from: "detector" (as collected), "truth" (drawn
    from the annotations, ":truthlimb") or None (no limb term, ":nolimb")."""
    for option in setting.split(":")[2:]:
        if option in _LIMB_OPTIONS:
            return _LIMB_OPTIONS[option]
    return "detector"


def setting_decoding(setting: str) -> str | None:
    """The decoding a setting names ("3dps:rgbd:nms" → "nms"), or None."""
    return setting_options(setting)[0]


def setting_name(setting: str) -> str:
    """The table's name of a setting: "3dps:rgbd" → "Deep3DPS (RGB-D)", "3dps:rgbd:nms" →
    "Deep3DPS (RGB-D, nms)", "3dps:rgbd:nolimb" → "Deep3DPS (RGB-D, no limb term)",
    "3dps:rgbd:truthlimb" → "Deep3DPS (RGB-D, truth limb fields)"."""
    mode, modality = parse_setting(setting)
    names = {"rgbd": "RGB-D", "rgb": "RGB", "depth": "Depth"}
    label = {"3dps": "Deep3DPS", "2dps": "Deep2DPS", "argmax": "Argmax"}[mode]
    decoding = setting_options(setting)[0]
    limbs = {"detector": [], None: ["no limb term"], "truth": ["truth limb fields"]}
    extra = ([decoding] if decoding else []) + limbs[setting_limbs(setting)]
    return f"{label} ({', '.join([names[modality]] + extra)})"


def setting_views(setting: str, views: ModalityViews) -> ModalityViews:
    """The views a setting runs on: without their limb fields for a "nolimb" setting (its
    fit, operating point and test then leave the limb term out), with fields drawn from
    their annotations for a "truthlimb" one, else as collected."""
    source = setting_limbs(setting)
    if source == "detector":
        return views
    if source == "truth":
        swap = functools.partial(
            adapt.with_truth_limb_fields, scale=views.scale, width_px=views.limb_width_px
        )
    else:
        swap = adapt.without_limb_fields
    extra = {k: (swap(v), a, r) for k, (v, a, r) in views.extra.items()}
    return dataclasses.replace(
        views, train=swap(views.train), val=swap(views.val), test=swap(views.test), extra=extra
    )


def modality_pictorial(config, modality: str) -> PSConfig:
    """The :class:`PSConfig` of one modality's settings: ``config.pictorial`` with the
    fields of ``config.pictorial_by_modality[modality]`` over it.

    Raises:
      ValueError: an override of a modality Table 1 does not know, or one with a field or
        value PSConfig refuses (checked for every modality, named).
    """
    by_modality = dict(config.get("pictorial_by_modality", {}) or {})
    unknown = sorted(set(by_modality) - set(detector.MODALITY_CHANNELS))
    if unknown:
        raise ValueError(
            f"single_view: config.pictorial_by_modality names unknown modalities {unknown}; "
            f"known: {list(detector.MODALITY_CHANNELS)}"
        )
    base = PSConfig.from_mapping(config.pictorial)
    out = {}
    for name in sorted({modality, *by_modality}):  # every override is checked, used or not
        try:
            out[name] = dataclasses.replace(base, **dict(by_modality.get(name, {}) or {}))
        except (TypeError, ValueError) as err:
            raise ValueError(f"single_view: config.pictorial_by_modality.{name}: {err}") from err
    return out[modality]


def table1_data(config, workdir: pathlib.Path):
    """(test annotation file, fit split, validation split, test split) of ``config.data``.

    With ``data.corpus`` (a corpus manifest): its ``fit``, ``val`` and ``test`` rigs, none of
    which trained the detector. Otherwise days of one MVOR-layout dataset (``train_days``
    fit the model, ``val_days`` choose the operating point, ``test_days`` are the test);
    without an annotation file a synthetic one is generated into ``workdir/data`` once.
    """
    if config.data.get("corpus", ""):
        manifest = read_manifest(config.data.corpus)
        splits = []
        for split in ("fit", "val", "test"):
            ann, root = dataset_paths(manifest, split)
            splits.append((str(ann), mvor.load_mvor(ann, root)))
        return splits[2][0], splits[0][1], splits[1][1], splits[2][1]
    ann = str(config.data.annotations)
    root = str(config.data.root) or None
    if not ann:
        scfg = config.data.synthetic
        data_dir = workdir / "data"
        ann_file = data_dir / "annotations" / "mvor.json"
        if not ann_file.exists():
            print(
                f"generating {scfg.frames} synthetic frames over {scfg.days} days into {data_dir}"
            )
            ann = str(synthetic.generate_dataset(data_dir, scfg))
        ann, root = str(ann_file), str(data_dir)
    dataset = mvor.load_mvor(ann, root)
    days = {
        k: [int(d) for d in config.data.get(f"{k}_days", config.data.train_days)]
        for k in ("train", "val", "test")
    }
    split = {k: dataset.split(v) for k, v in days.items()}
    if any(len(v) == 0 for v in split.values()):
        raise ValueError(
            f"single_view: empty split ({ {k: len(v) for k, v in split.items()} } frames for "
            f"days {days}; dataset days {dataset.days})"
        )
    return ann, split["train"], split["val"], split["test"]


def figure_views(test_views: list[adapt.ViewData], num_views: int) -> list[int]:
    """Image ids of the test views drawn in the figure: a seeded choice among those with
    annotated people."""
    with_people = [i for i, v in enumerate(test_views) if len(v.train.keypoints)]
    rng = np.random.default_rng(0)
    pick = (
        rng.choice(with_people, size=min(int(num_views), len(with_people)), replace=False)
        if with_people
        else []
    )
    return [test_views[i].image_id for i in sorted(pick)]


def fit_setting(setting, cfg: PSConfig, train_views: list[adapt.ViewData], config):
    """(parameters, training history) of one setting, fitted on ``train_views``."""
    mode, modality = parse_setting(setting)
    if mode == "argmax":
        return argmax_params(cfg), {}
    return adapt.fit_views(train_views, cfg, config.train.to_dict(), verbose=True)


def operating_point_samples(params, test_views, skels, sample_ids) -> dict:
    """Figure samples of one setting: per chosen image, (colour, skeletons above the model's
    threshold, annotated keypoints)."""
    op = params.config.threshold
    return {
        v.image_id: (
            v.color,
            dataclasses.replace(sk, valid=np.asarray(sk.valid) & (np.asarray(sk.score) > op)),
            v.train.keypoints,
        )
        for v, sk in zip(test_views, skels)
        if v.image_id in sample_ids
    }


@dataclasses.dataclass
class ModalityViews:
    """The views of one detector modality: fit, validation and test views (with the
    validation and test datasets), the extra datasets' views, the figure's image ids and
    the fits' provenance."""

    train: list[adapt.ViewData]
    val: list[adapt.ViewData]
    test: list[adapt.ViewData]
    val_ds: object
    test_ds: object
    extra: dict
    sample_ids: list[int]
    provenance: dict
    scale: float  # the detector's input scale
    limb_width_px: float  # its recipe's limb half-width, network-input pixels


def choose_operating_point(params, views: ModalityViews, config):
    """Parameters whose threshold and skeleton limit are the validation rigs' best by
    ``config.operating_point.criterion`` (:func:`mvpose_jax.pipeline.adapt.choose_operating_point`),
    and that choice."""
    return adapt.choose_operating_point(
        params,
        views.val,
        views.val_ds,
        limits=tuple(config.operating_point.limits),
        pck_thresh=float(config.eval.pck_thresh),
        criterion=str(config.operating_point.get("criterion", "f1")),
    )


def run_one_setting(setting, base: PSConfig, views: ModalityViews, config):
    """Fits one setting, chooses its operating point on the validation views and scores it
    on the test views (and the extra datasets) at that point.

    Returns:
      (Table 1 row, fit and test record, figure samples, {extra dataset: row}, report).
    """
    mode = parse_setting(setting)[0]
    cfg = dataclasses.replace(base, mode=mode, decoding=setting_decoding(setting) or base.decoding)
    views = setting_views(setting, views)
    pck_thresh = float(config.eval.pck_thresh)
    boot = dict(n_boot=int(config.eval.n_boot), seed=int(config.eval.seed))
    t0 = time.time()
    params, hist = fit_setting(setting, cfg, views.train, config)
    params, op = choose_operating_point(params, views, config)
    if (
        config.ship_dir
        and setting_decoding(setting) is None
        and setting_limbs(setting) == "detector"
    ):
        ship_setting(setting, params, hist, views, config, op)
    fit_s = time.time() - t0
    val_results, _ = adapt.run_views(params, views.val, params.config)
    val_pck = pck_row(evaluate.pck2d(views.val_ds, val_results, thresh=pck_thresh))
    all_cfg = params.config
    if mode != "argmax":
        all_cfg = dataclasses.replace(
            params.config, threshold=adapt.ALL_SKELETONS, max_people=base.max_people
        )
    val_all, _ = adapt.run_views(params, views.val, all_cfg)
    val_pck_all = pck_row(evaluate.pck2d(views.val_ds, val_all, thresh=pck_thresh))
    t0 = time.time()
    results, skels = adapt.run_views(params, views.test, params.config)
    report = evaluate.pck2d(views.test_ds, results, thresh=pck_thresh, return_rows=True)
    row = pck_row(report)
    all_results, _ = adapt.run_views(params, views.test, all_cfg)
    all_report = evaluate.pck2d(views.test_ds, all_results, thresh=pck_thresh)
    pr = evaluate.detect2d(views.test_ds, all_results, pck_thresh)
    at_op = evaluate.detect2d(views.test_ds, results, pck_thresh)
    record = {
        "setting": setting,
        "fit_seconds": fit_s,
        "test_seconds": time.time() - t0,
        "operating_point": op,
        "val_pck": val_pck,
        # every decoded skeleton kept (no threshold, max_people slots): what the F1
        # operating point costs in PCK
        "val_pck_all_decoded": val_pck_all,
        "detections": len(results),
        "persons": report["num_persons"],
        "test_images": len({v.image_id for v in views.test}),
        "pck_interval": pck_intervals(report, **boot),
        "pck_all_decoded": pck_row(all_report),
        "test_precision_recall": {
            "precision": pr["precision"],
            "recall": pr["recall"],
            "scores": pr["scores"],
            "ap": pr["ap"],
            "at_operating_point": {
                "precision": float(at_op["precision"][-1]) if len(results) else 0.0,
                "recall": float(at_op["recall"][-1]) if len(results) else 0.0,
            },
        },
        "final_loss": hist.get("loss", [None])[-1],
        "num_positives": hist.get("num_positives"),
        "positive_coverage": hist.get("positive_coverage"),
        "weights": _weights_summary(params),
        "pck_report": jsonable({k: v for k, v in report.items() if k != "rows"}),
        "failures": evaluate.pck_failures(views.test_ds, results, pck_thresh),
    }
    print(format_table({setting_name(setting): row}, f"[{setting}] PCK@{pck_thresh}"))
    worst = worst_views(report, int(config.figure.num_views))
    record["worst_views"] = worst
    samples = operating_point_samples(params, views.test, skels, set(views.sample_ids) | set(worst))
    extras = {}
    for e_name, (e_views, e_ann, e_root) in views.extra.items():
        e_res, _ = adapt.run_views(params, e_views, params.config)
        e_rep = evaluate.pck2d(mvor.load_mvor(e_ann, e_root), e_res, thresh=pck_thresh)
        extras[e_name] = pck_row(e_rep)
    return row, record, samples, extras, report


def truth_ceiling(test_views: list[adapt.ViewData], test_ds, config) -> tuple[dict, dict]:
    """({name: pck2d report (with rows)}, {score order: :func:`mvpose_jax.evaluate.pck_failures`})
    of the test truth's own skeletons as detections
    (:func:`mvpose_jax.evaluate.truth_detections`, the report in the random order): where
    the matching alone loses points, and how much that rides on the scores' order."""
    thresh, seed = float(config.eval.pck_thresh), int(config.eval.seed)
    kps = [(v.image_id, v.train.keypoints) for v in test_views]
    failures = {}
    for order in evaluate.TRUTH_ORDERS:
        truth = evaluate.truth_detections(kps, seed, order=order)
        failures[order] = evaluate.pck_failures(test_ds, truth, thresh)
        if order == "random":
            report = evaluate.pck2d(test_ds, truth, thresh=thresh, return_rows=True)
    return {"Ceiling: truth skeletons": report}, failures


def candidate_ceiling(
    test_views: list[adapt.ViewData], test_ds, cfg: PSConfig, name, config
) -> dict:
    """{name: pck2d report (with rows)} of the best skeletons of ``cfg``'s candidates on the
    test views' score maps (:func:`mvpose_jax.evaluate.best_candidate_detections`; ``name``:
    the detector's modality)."""
    report = adapt.candidate_ceiling(
        test_views,
        test_ds,
        adapt.view_candidates(test_views, cfg),
        thresh=float(config.eval.pck_thresh),
        seed=int(config.eval.seed),
        return_rows=True,
    )
    return {f"Ceiling: K={cfg.num_candidates} candidates, {name}": report}


def candidate_sweep(val_views, val_ds, cfg: PSConfig, name, config) -> dict:
    """{"K=k, min_score=s": validation candidate ceiling row} for each (candidate count,
    minimum score) pair of ``config.eval.candidate_sweep`` (choices made on the validation
    rigs: the 3DPS cost grows as K², while min_score only masks states); {} when empty."""
    out = {}
    for k, min_score in tuple(config.eval.get("candidate_sweep", ())):
        ck = dataclasses.replace(cfg, num_candidates=int(k), min_score=float(min_score))
        (report,) = candidate_ceiling(val_views, val_ds, ck, name, config).values()
        key = f"K={int(k)}, min_score={float(min_score):g}"
        out[key] = pck_row(report)
        print(f"[{name}] val candidate ceiling, {key}: {out[key]}")
    return out


def _weights_summary(params) -> dict:
    """The learned weights per part: alpha, per edge the mean 3D and displacement weights
    and the limb term's weight (0: off)."""
    if params.config.mode == "argmax":
        return {}
    w = np.asarray(params.w)
    return {
        "alpha": np.asarray(params.alpha).tolist(),
        "w_d3": w[..., 0].mean(axis=(1, 2)).tolist(),
        "w_disp": w[..., 1:].mean(axis=(1, 2)).tolist(),
        "limb": np.asarray(params.limb).tolist(),
    }


def ship_setting(setting, params, hist, views: ModalityViews, config, op) -> None:
    """Saves a fitted setting (with its operating point) under ``config.ship_dir``."""
    mode, modality = parse_setting(setting)
    if mode == "argmax":
        return
    ship = pathlib.Path(str(config.ship_dir))
    out = ship / (f"pictorial_{modality}" if mode == "3dps" else f"pictorial_{mode}_{modality}")
    metadata = {
        "setting": setting,
        **views.provenance,
        "train_views": len(views.train),
        "steps": int(config.train.steps),
        "final_loss": hist["loss"][-1],
        "operating_point": jsonable(op),
    }
    save_params(params, out, metadata=metadata)


def run_table1(config, workdir: str | os.PathLike) -> dict:
    """Fits and evaluates every setting of ``config`` (see ``configs/single_view.py``).

    Returns:
      The metrics dict also written to ``workdir/metrics.json``.
    """
    workdir = pathlib.Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    ann, train_ds, val_ds, test_ds = table1_data(config, workdir)
    extra = [
        (str(e.annotations), str(e.root) or None, str(e.name)) for e in config.get("extra", [])
    ]
    settings = list(config.settings)
    modalities = sorted({parse_setting(s)[1] for s in settings})
    # each modality's state space, checked before any detector runs
    ps_configs = {m: modality_pictorial(config, m) for m in modalities}
    rows, fits, extra_rows, figure_samples, reports = {}, {}, {e[2]: {} for e in extra}, {}, {}
    sample_ids, ceilings, sweeps, truth_failures = None, {}, {}, None
    for modality in modalities:
        views, scale = _modality_views(
            modality, config, (train_ds, val_ds, test_ds), extra, sample_ids, ann
        )
        sample_ids = views.sample_ids
        scaled = dataclasses.replace(ps_configs[modality], input_scale=scale)
        if any(s.startswith(f"3dps:{modality}") for s in settings):
            if not ceilings:  # the truth's ceiling: the same for every detector
                truth_reports, truth_failures = truth_ceiling(views.test, test_ds, config)
                ceilings.update(truth_reports)
            ceilings.update(candidate_ceiling(views.test, test_ds, scaled, modality, config))
            sweeps[modality] = candidate_sweep(views.val, val_ds, scaled, modality, config)
        for setting in [s for s in settings if parse_setting(s)[1] == modality]:
            name = setting_name(setting)
            rows[name], fits[name], figure_samples[name], extras, reports[name] = run_one_setting(
                setting, scaled, views, config
            )
            for e_name, row in extras.items():
                extra_rows[e_name][name] = row
    order = [setting_name(s) for s in settings]
    rows = {n: rows[n] for n in order}
    persons = next(iter(fits.values()))["persons"]
    images = next(iter(fits.values()))["test_images"]
    title = (
        f"Table 1 (single-view PCK@{config.eval.pck_thresh}, %, each setting at its "
        f"operating point chosen on the validation rigs), {len(test_ds)} test frames, "
        f"{images} views, {persons} annotated persons"
    )
    write_table1(workdir, rows, extra_rows, figure_samples, sample_ids, order, title)
    diffs, ceiling_rows, ceiling_intervals, by_size = _report_sections(
        workdir, config, order, fits, reports, ceilings, truth_failures
    )
    _draw_worst_views(workdir, order[0], fits, figure_samples)
    metrics = {
        "table1": rows,
        "intervals": {n: fits[n]["pck_interval"] for n in order},
        "differences": diffs,
        "ceilings": {
            "table": ceiling_rows,
            "intervals": ceiling_intervals,
            "truth_failures": truth_failures,
        },
        "by_size": by_size,
        "candidate_sweep_val": sweeps,
        "extra": extra_rows,
        "settings": fits,
        "data": {
            "description": _data_description(config),
            "test_annotations": ann,
            "fit_frames": len(train_ds),
            "val_frames": len(val_ds),
            "test_frames": len(test_ds),
            "test_views": images,
            "test_persons": persons,
        },
        # each modality's state space (config.pictorial with its pictorial_by_modality)
        "pictorial_config": {m: c.to_dict() for m, c in ps_configs.items()},
        "seconds": time.time() - t_start,
    }
    write_json(workdir / "metrics.json", jsonable(metrics), indent=2)
    return metrics


def _modality_views(modality, config, datasets, extra, sample_ids, ann):
    """(:class:`ModalityViews`, detector input scale) of one modality: its detector run over
    the fit, validation, test and extra views; the figure's views chosen on the first."""
    train_ds, val_ds, test_ds = datasets
    det_dir = str(config.detectors[modality])
    model, dcfg = detector.load_detector(det_dir)
    scale = float(config.detector_scale) or float(dcfg.get("data", {}).get("scale", 1.0))
    kw = dict(depth_norm=str(dcfg.get("data", {}).get("depth_norm", "metres") or "metres"))
    t0 = time.time()
    train_views = adapt.collect_views(train_ds, model, modality, scale, **kw)
    val_views = adapt.collect_views(val_ds, model, modality, scale, **kw)
    test_views = adapt.collect_views(test_ds, model, modality, scale, keep_color=True, **kw)
    print(
        f"[{modality}] detector on {len(train_views)} fit + {len(val_views)} validation + "
        f"{len(test_views)} test views ({time.time() - t0:.0f}s)"
    )
    if sample_ids is None:
        sample_ids = figure_views(test_views, config.figure.num_views)
    extra_views = {
        e_name: (
            adapt.collect_views(mvor.load_mvor(e_ann, e_root), model, modality, scale, **kw),
            e_ann,
            e_root,
        )
        for e_ann, e_root, e_name in extra
    }
    views = ModalityViews(
        train_views,
        val_views,
        test_views,
        val_ds,
        test_ds,
        extra_views,
        sample_ids,
        {"detector": det_dir, "annotations": ann, "data": _data_description(config)},
        scale=scale,
        limb_width_px=float(dcfg.get("train", {}).get("limb_width", DEFAULT_LIMB_WIDTH)),
    )
    return views, scale


def _report_sections(workdir, config, order, fits, reports, ceilings, truth_failures=None):
    """Prints and appends to ``table.txt`` the intervals, the paired differences, the first
    setting's failures, the ceilings and the truth's failures (what the matching alone
    loses); returns (differences, ceiling rows, their
    intervals)."""
    boot = dict(n_boot=int(config.eval.n_boot), seed=int(config.eval.seed))
    intervals = format_intervals(
        {n: fits[n]["pck_interval"] for n in order}, order, "95 % bootstrap intervals over views"
    )
    diffs = {}
    for a, b in config.eval.compare:
        na, nb = setting_name(a), setting_name(b)
        if na in reports and nb in reports:
            diffs[f"{na} - {nb}"] = pck_differences(reports[na], reports[nb], **boot)
    diff_text = format_intervals(diffs, list(diffs), "paired differences (points)")
    sections = [
        intervals + "\n\n" + diff_text,
        evaluate.format_failures(
            fits[order[0]]["failures"], f"Where {order[0]} loses its points on the test rigs"
        ),
    ]
    ceiling_rows = {n: pck_row(r) for n, r in ceilings.items()}
    ceiling_intervals = {n: pck_intervals(r, **boot) for n, r in ceilings.items()}
    if ceilings:
        sections.append(
            format_table(
                ceiling_rows, "Ceilings of the protocol on the test rigs (random score order)"
            )
            + "\n\n"
            + format_intervals(
                ceiling_intervals, list(ceilings), "95 % bootstrap intervals over views"
            )
        )
    by_size = {
        n: pck_by_size(r, tuple(config.eval.size_edges), **boot)
        for n, r in [(n, reports[n]) for n in order if n in reports] + list(ceilings.items())
    }
    sections.append(
        format_by_size(
            by_size,
            "PCK by person size on the test rigs (the PCK normaliser: max side + 1 of the "
            "box of the annotated joints, original pixels), 95 % bootstrap intervals over views",
        )
    )
    if truth_failures is not None:
        neighbour = "neighbour's skeleton"
        sections.append(
            evaluate.format_failures(
                truth_failures["random"],
                "Where the truth's own skeletons lose their points (matching, random order)",
            )
            + "\n  by score order: "
            + "; ".join(
                f"{order}: PCK {f['pck']['mean']:.1f}, neighbour's skeleton "
                f"{100 * f['outcomes'][neighbour]:.1f} %"
                for order, f in truth_failures.items()
            )
        )
    text = "\n\n".join(sections)
    print(text)
    with (workdir / "table.txt").open("a") as f:
        f.write("\n" + text + "\n")
    draw_pr_curves(workdir / "precision_recall.png", fits, order)
    return diffs, ceiling_rows, ceiling_intervals, by_size


def _draw_worst_views(workdir, first, fits, figure_samples) -> None:
    """``worst_views.png``: the first setting's test views with the most wrong joints."""
    worst = [
        (
            figure_samples[first][i][0],
            {first: figure_samples[first][i][1]},
            list(figure_samples[first][i][2]),
        )
        for i in fits[first]["worst_views"]
    ]
    if worst:
        draw_detections(workdir / "worst_views.png", worst)


def _data_description(config) -> str:
    if config.data.get("corpus", ""):
        return f"corpus {config.data.corpus}: fit / val / test rigs"
    d = config.data
    return (
        f"{d.annotations or 'synthetic'}: fit days {tuple(d.train_days)}, validation days "
        f"{tuple(d.get('val_days', d.train_days))}, test days {tuple(d.test_days)}"
    )


if __name__ == "__main__":
    cli.run_script(
        run_table1,
        "configs/single_view.py",
        "outputs/single_view",
        "where metrics.json, table.txt and detections.png go",
    )
