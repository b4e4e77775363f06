"""Runners of the Figure 4 experiments (used by ``experiments/prior.py`` and
``experiments/detection3d.py``): data, skeletons, cross-validation, metrics, figures.

The dataset is any MVOR-layout dataset (``config.data.annotations`` and its image root) or,
when no annotation file is given, the project's synthetic operating room generated once
into ``config.data.synthetic.out`` and reused afterwards.
"""

from __future__ import annotations

import importlib
import json
import pathlib
import time

import numpy as np

from mvpose_jax.prior import crossval
from mvpose_jax.prior.sources import collect_skeletons


def load_dataset(data_cfg):
    """The configured MVOR-layout dataset, generating the synthetic one when needed."""
    from mvpose_jax.data.mvor import load_mvor

    if data_cfg.annotations:
        ann = pathlib.Path(data_cfg.annotations)
        root = pathlib.Path(data_cfg.root) if data_cfg.root else ann.parent.parent
        ds = load_mvor(ann, root=root)
    else:
        syn = data_cfg.synthetic
        out = pathlib.Path(syn.out)
        ann = out / "annotations" / "mvor.json"
        if not ann.is_file():
            from mvpose_jax.data.synthetic import generate_dataset

            scfg = importlib.import_module("configs.synthetic").get_config(syn.variant or None)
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


def _source_note(config) -> str:
    if config.skeletons == "gt_noisy":
        return (
            "skeletons: gt_noisy (annotated 2D skeletons perturbed by a simulated detector "
            "and back-projected with depth; NOT the paper's pictorial-structures input)"
        )
    return "skeletons: pictorial (shipped detector + single-view 3DPS)"


def _prepare(config, workdir):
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
        "note": _source_note(config),
        "seconds_data": time.perf_counter() - t0,
    }
    return workdir, frames, table, info


def _write_json(path: pathlib.Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    tmp.replace(path)


def run_prior(config, workdir) -> dict:
    """Figure 4(a): writes ``metrics.json``, ``figure4a.png`` and a trained forest."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    workdir, frames, table, info = _prepare(config, workdir)
    t0 = time.perf_counter()
    res = crossval.figure4a(
        table,
        config.forest,
        max_layers=config.max_layers,
        flips=tuple(bool(f) for f in config.flips),
    )
    info["seconds_cv"] = time.perf_counter() - t0
    metrics = {"experiment": "figure4a", "config": config.to_dict(), "data": info, **res}

    fig, ax = plt.subplots(figsize=(4.5, 3.4))
    for flip in config.flips:
        ax.plot(
            res["layers"],
            np.array(res["accuracy"][f"flip_{bool(flip)}"]) * 100,
            "o-",
            label="with flipping" if flip else "without flipping",
        )
    ax.axhline(res["majority_baseline"] * 100, color="gray", ls=":", label="majority class")
    ax.set_xlabel("auto-context layer")
    ax.set_ylabel("accuracy (%)")
    ax.set_xticks(res["layers"])
    ax.set_title(f"prior accuracy, {len(info['days'])}-fold CV over days", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(workdir / "figure4a.png", dpi=120)
    plt.close(fig)

    if config.save_model:  # the forest of the paper's setting, on all frames (for pipelines)
        forest = crossval._forest(
            config.forest,
            flip=True,
            n_layers=config.final.n_layers,
            test_layer=config.final.test_layer,
        )
        forest.fit(table.features, table.labels, groups=table.frame)
        metrics["model"] = str(forest.save(workdir / "forest.skops"))
    _write_json(workdir / "metrics.json", metrics)
    print(format_figure4a(metrics))
    return metrics


def format_figure4a(metrics: dict) -> str:
    d = metrics["data"]
    lines = [
        f"Figure 4(a): prior accuracy (%) vs auto-context layer, "
        f"{len(d['days'])}-fold leave-one-day-out CV",
        f"  {d['note']}",
        f"  {d['num_frames']} frames, {d['num_skeletons']} single-view skeletons, "
        f"{100 * d['positive_rate']:.1f}% positive; majority-class accuracy "
        f"{100 * metrics['majority_baseline']:.1f}%",
        "  layer  " + "  ".join(f"{k:>16s}" for k in metrics["accuracy"]),
    ]
    for i, layer in enumerate(metrics["layers"]):
        lines.append(
            f"  {layer:5d}  "
            + "  ".join(f"{100 * v[i]:16.1f}" for v in metrics["accuracy"].values())
        )
    return "\n".join(lines)


def _predictions3d(frames, fused) -> list[dict]:
    """Fused skeletons in the evaluator's format (reference-camera frame, mm)."""
    preds = []
    for fr, ds in zip(frames, fused):
        ref_from_world = np.linalg.inv(fr.world_from_ref)
        for d in ds:
            ref = d["joints"] @ ref_from_world[:3, :3].T + ref_from_world[:3, 3]
            ref = np.where(d["valid"][:, None], ref, 0.0)
            preds.append(
                {
                    "image_ids": fr.frame_id,
                    "keypoints3D": ref.ravel().tolist(),
                    "score": d["score"],
                    "support": int(d["num_support"]),
                }
            )
    return preds


def run_detection3d(config, workdir) -> dict:
    """Figure 4(b): writes ``metrics.json``, ``figure4b.png`` and the 3D predictions."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    workdir, frames, table, info = _prepare(config, workdir)
    t0 = time.perf_counter()
    res = crossval.figure4b(
        frames,
        table,
        config.forest,
        n_layers=config.prior.n_layers,
        test_layer=config.prior.test_layer,
        threshold=config.prior.threshold,
        threshold_mm=config.fuse.threshold_mm,
        tp_mm=config.eval.tp_mm,
    )
    info["seconds_cv"] = time.perf_counter() - t0
    fused = res.pop("fused")
    curves = res["curves"]
    summary = {}
    for name, c in curves.items():
        summary[name] = {
            k: c[k]
            for k in ("ap", "num_gt", "num_det", "num_tp", "max_recall", "precision_at_max_recall")
        }
    common = min(curves["no_prior"]["max_recall"], curves["prior"]["max_recall"])
    for r in (0.3, 0.5, 0.7, 0.9, common):
        key = f"precision_at_recall_{r:.3f}"
        for name, c in curves.items():
            summary[name][key] = crossval.precision_at_recall(c, r)
    res["summary"] = summary
    res["common_max_recall"] = common
    for name, f in fused.items():
        _write_json(
            workdir / f"predictions3d_{name}.json", {"predictions": _predictions3d(frames, f)}
        )
    metrics = {"experiment": "figure4b", "config": config.to_dict(), "data": info, **res}
    try:  # cross-check against the project's evaluator when it is present
        from mvpose_jax import evaluate

        ds = load_dataset(config.data)
        metrics["evaluate_detect3d"] = {
            name: {
                k: v
                for k, v in evaluate.detect3d(ds, _predictions3d(frames, f)).items()
                if np.isscalar(v)
            }
            for name, f in fused.items()
        }
    except Exception as e:  # noqa: BLE001 - recorded, never silent
        metrics["evaluate_detect3d"] = f"not run: {type(e).__name__}: {e}"

    fig, ax = plt.subplots(figsize=(4.5, 3.6))
    styles = {
        "no_prior": ("without prior", "-"),
        "prior": ("with prior", "-"),
        "prior_ranked_by_probability": ("with prior, ranked by P", "--"),
    }
    for name, c in curves.items():
        label, ls = styles[name]
        ax.plot(c["recall"], c["precision"], ls, label=f"{label} (AP {100 * c['ap']:.1f})")
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_title(
        f"3D clinician detection (head & neck < {config.eval.tp_mm / 10:g} cm)", fontsize=9
    )
    ax.legend(fontsize=8, loc="lower left")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(workdir / "figure4b.png", dpi=120)
    plt.close(fig)
    _write_json(workdir / "metrics.json", metrics)
    print(format_figure4b(metrics))
    return metrics


def format_figure4b(metrics: dict) -> str:
    d, s = metrics["data"], metrics["summary"]
    common = metrics["common_max_recall"]
    p = metrics["prior"]
    lines = [
        f"Figure 4(b): 3D detection after fusion, {len(d['days'])}-fold leave-one-day-out CV",
        f"  {d['note']}",
        f"  {d['num_frames']} frames, {s['no_prior']['num_gt']} ground-truth persons; "
        f"prior keeps {100 * p['kept_fraction']:.1f}% of {d['num_skeletons']} skeletons "
        f"(accuracy {100 * p['accuracy']:.1f}%)",
        f"  {'setting':30s} {'AP':>6s} {'#det':>6s} {'#TP':>5s} {'max R':>6s} "
        f"{'P@R=.3':>7s} {'P@R=.5':>7s} {f'P@R={common:.2f}':>8s}",
    ]
    for name, v in s.items():
        lines.append(
            f"  {name:30s} {100 * v['ap']:6.1f} {v['num_det']:6d} {v['num_tp']:5d} "
            f"{100 * v['max_recall']:6.1f} "
            f"{100 * v['precision_at_recall_0.300']:7.1f} "
            f"{100 * v['precision_at_recall_0.500']:7.1f} "
            f"{100 * v[f'precision_at_recall_{common:.3f}']:8.1f}"
        )
    return "\n".join(lines)
