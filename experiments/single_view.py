"""Table 1: single-view pose estimation (Deep3DPS settings, 2D PS, detector argmax), PCK.

    python -m experiments.single_view --config=configs/single_view.py[:smoke] \
        [--workdir=outputs/single_view]

A setting is "<mode>:<modality>" with mode in {"3dps", "2dps", "argmax"} and modality one of
the detector checkpoints' ("rgbd", "rgb", "depth"). For each modality the detector runs once
over the training and test views; each 3DPS/2DPS setting is fitted by the structured SVM
(:func:`mvpose_jax.pictorial.learning.fit`) on the training views; every setting is then
run on each test view as a single image and scored with the MVOR PCK protocol
(:func:`mvpose_jax.evaluate.pck2d`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import time

import jax
import numpy as np

from experiments import common
from mvpose_jax import detector, evaluate
from mvpose_jax.data import mvor, synthetic
from mvpose_jax.pictorial.config import PSConfig
from mvpose_jax.pictorial.inference import detect_views, to_coco_results
from mvpose_jax.pictorial.learning import TrainView, fit
from mvpose_jax.pictorial.model import argmax_params, save_params
from mvpose_jax.skeleton import DRAW_EDGES, NUM_JOINTS

TABLE_GROUPS = ("Head", "Shld", "Elbow", "Wrist", "Hip")
_MODES = ("3dps", "2dps", "argmax")


@dataclasses.dataclass
class ViewData:
    """One view as seen by the single-view stage (host arrays)."""

    image_id: int
    frame_index: int
    view: int
    train: TrainView
    color: np.ndarray | None = None


def parse_setting(setting: str) -> tuple[str, str]:
    """ "3dps:rgbd" → ("3dps", "rgbd") with checks."""
    if ":" not in setting:
        raise ValueError(f"setting {setting!r} must be '<mode>:<modality>'")
    mode, modality = setting.split(":", 1)
    if mode not in _MODES:
        raise ValueError(f"setting {setting!r}: mode must be one of {_MODES}")
    if modality not in ("rgbd", "rgb", "depth"):
        raise ValueError(f"setting {setting!r}: modality must be rgbd, rgb or depth")
    return mode, modality


def setting_name(setting: str) -> str:
    """The table's name of a setting: "3dps:rgbd" → "Deep3DPS (RGB-D)"."""
    mode, modality = parse_setting(setting)
    names = {"rgbd": "RGB-D", "rgb": "RGB", "depth": "Depth"}
    label = {"3dps": "Deep3DPS", "2dps": "Deep2DPS", "argmax": "Argmax"}[mode]
    return f"{label} ({names[modality]})"


def keypoints_of(persons) -> np.ndarray:
    """(P, J, 3) (u, v, visibility) of the annotated (not box-only) people of a view."""
    kps = [np.asarray(p.keypoints, np.float64) for p in persons if not p.only_bbox]
    return np.stack(kps) if kps else np.zeros((0, NUM_JOINTS, 3))


def collect_views(
    dataset,
    model,
    modality: str,
    scale: float,
    *,
    keep_color: bool = False,
    frames: list[int] | None = None,
) -> list[ViewData]:
    """Runs the detector over frames of an MVOR-layout dataset (images loaded lazily)."""
    out = []
    indices = range(len(dataset)) if frames is None else frames
    for fi in indices:
        frame = dataset[fi]
        if frame.color is None or frame.depth is None:
            raise ValueError(f"frame {frame.frame_id} has no images: give the dataset's image root")
        inputs = detector.prepare_inputs(frame.color, frame.depth, modality, scale)
        scores = np.asarray(jax.device_get(detector.predict_scores(model, inputs)))
        for v in range(frame.num_views):
            tv = TrainView(
                scores[v], frame.depth[v], frame.rig.camera(v), keypoints_of(frame.persons2d[v])
            )
            out.append(
                ViewData(int(frame.image_ids[v]), fi, v, tv, frame.color[v] if keep_color else None)
            )
    return out


def run_setting(params, views: list[ViewData], config: PSConfig, *, batch: int = 3):
    """Detections of every view (vmapped over batches of views) → (COCO results, skeletons)."""
    results, skeletons = [], []
    for start in range(0, len(views), batch):
        chunk = views[start : start + batch]
        if len(chunk) < batch:  # pad to keep one compiled shape
            chunk = chunk + [chunk[-1]] * (batch - len(chunk))
        scores = np.stack([v.train.scores for v in chunk])
        depth = np.stack([np.asarray(v.train.depth) for v in chunk])
        cams = jax.tree.map(lambda *x: np.stack(x), *[v.train.camera for v in chunk])
        sk = jax.device_get(detect_views(params, scores, depth, cams, config=config))
        for i, v in enumerate(views[start : start + batch]):
            one = jax.tree.map(lambda x, i=i: x[i], sk)
            skeletons.append(one)
            results += to_coco_results(one, v.image_id)
    return results, skeletons


def pck_row(report: dict) -> dict:
    """Table-1 groups (Head, Shld, Elbow, Wrist, Hip, Avg) from a pck2d report (already in %)."""
    groups = report.get("groups", report)
    aliases = {
        "Head": ("Head",),
        "Shld": ("Shld", "Shou"),
        "Elbow": ("Elbow", "Elbo"),
        "Wrist": ("Wrist", "Wris"),
        "Hip": ("Hip",),
    }
    row = {}
    for name, keys in aliases.items():
        val = next((groups[k] for k in keys if k in groups), None)
        if val is None:
            raise ValueError(f"pck2d report has no group {name} (keys {sorted(groups)})")
        row[name] = float(val)
    row["Avg"] = float(np.mean([row[g] for g in TABLE_GROUPS]))
    return row


def format_table(rows: dict[str, dict], title: str) -> str:
    """The paper's Table 1 layout: one row per setting, PCK per part group and average."""
    lines = [title, f"{'Setting':26s}" + "".join(f"{g:>7s}" for g in TABLE_GROUPS + ("Avg",))]
    for name, row in rows.items():
        lines.append(f"{name:26s}" + "".join(f"{row[g]:7.1f}" for g in TABLE_GROUPS + ("Avg",)))
    return "\n".join(lines)


def draw_detections(path, samples: list[tuple[np.ndarray, dict[str, object], list]], dpi: int = 90):
    """Figure: rows = sample views, columns = settings; skeletons drawn over the image
    (valid ones), annotated joints as white crosses."""
    plt = common.pyplot()

    names = list(samples[0][1]) if samples else []
    fig, axes = plt.subplots(
        len(samples),
        max(len(names), 1),
        squeeze=False,
        figsize=(3.2 * max(len(names), 1), 2.5 * len(samples)),
    )
    colors = plt.cm.tab10.colors
    for r, (img, by_setting, gt) in enumerate(samples):
        for c, name in enumerate(names):
            ax = axes[r, c]
            ax.imshow(img)
            for kp in gt:
                vis = kp[:, 2] > 0
                ax.plot(kp[vis, 0], kp[vis, 1], "w+", ms=4)
            sk = by_setting[name]
            for p in np.flatnonzero(np.asarray(sk.valid)):
                uv = np.asarray(sk.uv[p])
                for a, b in DRAW_EDGES:
                    ax.plot(uv[[a, b], 0], uv[[a, b], 1], "-", color=colors[p % 10], lw=1.5)
            ax.set_axis_off()
            if r == 0:
                ax.set_title(name, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def table1_data(config, workdir: pathlib.Path):
    """(annotation file, MVOR-layout dataset, train split, test split) of ``config.data``;
    without an annotation file the synthetic one is generated into ``workdir/data`` once."""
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
    train_days = [int(d) for d in config.data.train_days]
    test_days = [int(d) for d in config.data.test_days]
    train_ds, test_ds = dataset.split(train_days), dataset.split(test_days)
    if len(train_ds) == 0 or len(test_ds) == 0:
        raise ValueError(
            f"single_view: empty split (train days {train_days}: {len(train_ds)} "
            f"frames, test days {test_days}: {len(test_ds)}; dataset days {dataset.days})"
        )
    return ann, dataset, train_ds, test_ds


def figure_views(test_views: list[ViewData], num_views: int) -> list[int]:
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


def fit_setting(setting, cfg: PSConfig, train_views: list[ViewData], config, provenance: dict):
    """(parameters, training history) of one setting; a fitted one is saved under
    ``config.ship_dir`` when that is set (with ``provenance`` in its metadata)."""
    mode, modality = parse_setting(setting)
    if mode == "argmax":
        return argmax_params(cfg), {}
    tc = config.train
    params, hist = fit(
        [v.train for v in train_views],
        cfg,
        steps=int(tc.steps),
        learning_rate=float(tc.learning_rate),
        l2=float(tc.l2),
        batch_size=int(tc.batch_size),
        seed=int(tc.seed),
        neg_weight=float(tc.neg_weight),
        train_candidates=int(tc.candidates) or None,
        verbose=True,
    )
    if config.ship_dir:
        ship = pathlib.Path(str(config.ship_dir))
        out = ship / (f"pictorial_{modality}" if mode == "3dps" else f"pictorial_{mode}_{modality}")
        metadata = {
            "setting": setting,
            **provenance,
            "train_views": len(train_views),
            "steps": int(tc.steps),
            "final_loss": hist["loss"][-1],
        }
        save_params(params, out, metadata=metadata)
    return params, hist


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


def write_table1(workdir, rows, extra_rows, figure_samples, sample_ids, order, title) -> str:
    """Prints and writes ``table.txt`` (and the extra datasets' tables) and the figure."""
    table = format_table(rows, title)
    for e_name, e_rows in extra_rows.items():
        table += "\n\n" + format_table(
            {n: e_rows[n] for n in order if n in e_rows}, f"Table 1 on {e_name}"
        )
    print(table)
    (workdir / "table.txt").write_text(table + "\n")
    if sample_ids:
        samples = []
        for iid in sample_ids:
            by = {n: figure_samples[n][iid][1] for n in order if iid in figure_samples.get(n, {})}
            first = figure_samples[order[0]][iid]
            samples.append((first[0], by, list(first[2])))
        draw_detections(workdir / "detections.png", samples)
    return table


@dataclasses.dataclass
class ModalityViews:
    """The views of one detector modality: training and test views (with the test
    dataset), the extra datasets' views, the figure's image ids and the fits' provenance."""

    train: list[ViewData]
    test: list[ViewData]
    test_ds: object
    extra: dict
    sample_ids: list[int]
    provenance: dict


def run_one_setting(setting, base: PSConfig, views: ModalityViews, config):
    """Fits one setting and scores it on the test views and the extra datasets.

    Returns:
      (Table 1 row, fit and test record, figure samples, {extra dataset: row}).
    """
    mode = parse_setting(setting)[0]
    cfg = dataclasses.replace(base, mode=mode)
    pck_thresh = float(config.eval.pck_thresh)
    t0 = time.time()
    params, hist = fit_setting(setting, cfg, views.train, config, views.provenance)
    fit_s = time.time() - t0
    t0 = time.time()
    eval_cfg = params.config
    if config.eval.threshold is not None and mode != "argmax":
        eval_cfg = dataclasses.replace(eval_cfg, threshold=float(config.eval.threshold))
    results, skels = run_setting(params, views.test, eval_cfg)
    report = evaluate.pck2d(views.test_ds, results, thresh=pck_thresh)
    row = pck_row(report)
    record = {
        "setting": setting,
        "fit_seconds": fit_s,
        "test_seconds": time.time() - t0,
        "detections": len(results),
        "final_loss": hist.get("loss", [None])[-1],
        "num_positives": hist.get("num_positives"),
        "pck_report": _jsonable(report),
    }
    print(format_table({setting_name(setting): row}, f"[{setting}] PCK@{config.eval.pck_thresh}"))
    samples = operating_point_samples(params, views.test, skels, views.sample_ids)
    extras = {}
    for e_name, (e_views, e_ann, e_root) in views.extra.items():
        e_res, _ = run_setting(params, e_views, eval_cfg)
        e_rep = evaluate.pck2d(mvor.load_mvor(e_ann, e_root), e_res, thresh=pck_thresh)
        extras[e_name] = pck_row(e_rep)
    return row, record, samples, extras


def run_table1(config, workdir: str | os.PathLike) -> dict:
    """Fits and evaluates every setting of ``config`` (see ``configs/single_view.py``).

    Returns:
      The metrics dict also written to ``workdir/metrics.json``.
    """
    workdir = pathlib.Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    ann, _, train_ds, test_ds = table1_data(config, workdir)
    train_days = [int(d) for d in config.data.train_days]
    test_days = [int(d) for d in config.data.test_days]
    extra = [
        (str(e.annotations), str(e.root) or None, str(e.name)) for e in config.get("extra", [])
    ]
    settings = list(config.settings)
    base = PSConfig.from_mapping(config.pictorial)
    rows, fits, extra_rows, figure_samples = {}, {}, {e[2]: {} for e in extra}, {}
    sample_ids = None
    for modality in sorted({parse_setting(s)[1] for s in settings}):
        det_dir = str(config.detectors[modality])
        model, dcfg = detector.load_detector(det_dir)
        scale = float(config.detector_scale) or float(dcfg.get("data", {}).get("scale", 1.0))
        t0 = time.time()
        train_views = collect_views(train_ds, model, modality, scale)
        test_views = collect_views(test_ds, model, modality, scale, keep_color=True)
        print(
            f"[{modality}] detector on {len(train_views)} train + {len(test_views)} test views "
            f"({time.time() - t0:.0f}s)"
        )
        if sample_ids is None:
            sample_ids = figure_views(test_views, config.figure.num_views)
        extra_views = {
            e_name: (
                collect_views(mvor.load_mvor(e_ann, e_root), model, modality, scale),
                e_ann,
                e_root,
            )
            for e_ann, e_root, e_name in extra
        }
        views = ModalityViews(
            train_views,
            test_views,
            test_ds,
            extra_views,
            sample_ids,
            {"detector": det_dir, "annotations": ann, "train_days": train_days},
        )
        scaled = dataclasses.replace(base, input_scale=scale)
        for setting in [s for s in settings if parse_setting(s)[1] == modality]:
            name = setting_name(setting)
            rows[name], fits[name], figure_samples[name], extras = run_one_setting(
                setting, scaled, views, config
            )
            for e_name, row in extras.items():
                extra_rows[e_name][name] = row
    order = [setting_name(s) for s in settings]
    rows = {n: rows[n] for n in order}
    title = (
        f"Table 1 (single-view PCK@{config.eval.pck_thresh}, %), test days {test_days} of "
        f"{ann} ({len(test_ds)} frames, {len(test_ds) * test_ds[0].num_views} views)"
    )
    write_table1(workdir, rows, extra_rows, figure_samples, sample_ids, order, title)
    metrics = {
        "table1": rows,
        "extra": extra_rows,
        "settings": fits,
        "data": {
            "annotations": ann,
            "train_days": train_days,
            "test_days": test_days,
            "train_frames": len(train_ds),
            "test_frames": len(test_ds),
        },
        "pictorial_config": base.to_dict(),
        "seconds": time.time() - t_start,
    }
    (workdir / "metrics.json").write_text(json.dumps(_jsonable(metrics), indent=2))
    return metrics


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if np.isfinite(x) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    return x


if __name__ == "__main__":
    common.run_script(
        run_table1,
        "configs/single_view.py",
        "outputs/single_view",
        "where metrics.json, table.txt and detections.png go",
    )
