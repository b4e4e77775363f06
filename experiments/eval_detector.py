"""Evaluates detectors on held-out rigs: peak PCK with intervals, calibration, learning curves.

    python -m experiments.eval_detector --config=configs/eval_detector.py \
        --workdir=outputs/eval_detector

Writes ``metrics.json``, ``reliability.png`` and (with ``config.curves``)
``learning_curves.png`` under the workdir and prints the tables.
"""

from __future__ import annotations

import pathlib

import numpy as np
from matplotlib.figure import Figure

from experiments.cli import run_script
from mvpose_jax import viz
from mvpose_jax.data.mvor import load_mvor
from mvpose_jax.data.shards import dataset_paths, read_manifest
from mvpose_jax.detector import load_detector, load_shipped_detector
from mvpose_jax.detector.calibration import (
    apply_calibration,
    expected_calibration_error,
    reliability,
)
from mvpose_jax.detector.evaluation import PEAK_PCK_COLUMNS as COLUMNS
from mvpose_jax.detector.evaluation import peak_pck_columns, peak_results
from mvpose_jax.detector.train import read_metrics
from mvpose_jax.files import write_json
from mvpose_jax.stats import bootstrap_ratio, bootstrap_ratio_difference, format_ci


def _load(spec: str):
    if spec.startswith("shipped:"):
        return load_shipped_detector(spec.split(":", 1)[1])
    return load_detector(spec)


def run(config, workdir):
    workdir = pathlib.Path(workdir)
    manifest = read_manifest(config.corpus)
    ann, root = dataset_paths(manifest, config.split)
    dataset = load_mvor(ann, root=root)
    boot = dict(n_boot=int(config.n_boot), seed=int(config.seed))
    results, metrics = {}, {"split": config.split, "corpus": str(config.corpus), "models": {}}
    for name, spec in config.detectors.items():
        model, cfg = _load(spec)
        r = peak_results(model, cfg, dataset, int(config.max_frames), float(cfg.train.radius))
        results[name] = r
        cols = peak_pck_columns(r["hit"], r["counted"])
        probs = apply_calibration(r["peak"], (1.0, 0.0))  # logits already carry the calibration
        rel = reliability(probs, r["event"], int(config.bins))
        metrics["models"][name] = {
            "detector": spec,
            "images": r["images"],
            "annotated_parts": int(r["counted"].sum()),
            "pck": {c: bootstrap_ratio(*cols[c], **boot) for c in COLUMNS},
            "ece": expected_calibration_error(probs, r["event"], int(config.bins)),
            "calibration": list(cfg.model.get("calibration", (1.0, 0.0))),
            "reliability": {k: np.asarray(v).tolist() for k, v in rel.items()},
            "events": int(r["event"].size),
            "event_rate": float(r["event"].mean()),
        }
    diffs = {}
    for a, b in config.compare:
        if a in results and b in results:
            ca = peak_pck_columns(results[a]["hit"], results[a]["counted"])
            cb = peak_pck_columns(results[b]["hit"], results[b]["counted"])
            diffs[f"{a} - {b}"] = {
                c: bootstrap_ratio_difference(*ca[c], *cb[c], **boot) for c in COLUMNS
            }
    metrics["differences"] = diffs
    _print_tables(metrics)
    fig = Figure(figsize=(5, 4.5))
    ax = fig.add_subplot()
    ax.plot([0, 1], [0, 1], "k--", lw=1, label="ideal")
    for k, (name, m) in enumerate(metrics["models"].items()):
        rel = m["reliability"]
        conf, freq = np.asarray(rel["confidence"]), np.asarray(rel["frequency"])
        ok = np.asarray(rel["count"]) > 0
        ax.plot(
            conf[ok],
            freq[ok],
            "o-",
            color=viz.person_color(k),
            label=f"{name} (ECE {m['ece']:.3f})",
        )
    ax.set_xlabel("peak score")
    ax.set_ylabel("fraction with a true joint within the positive radius")
    ax.set_title(f"reliability of the peak scores, {config.split} rigs")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=9)
    viz.save_figure(fig, workdir / "reliability.png")
    if config.curves:
        metrics["curves"] = _plot_curves(config.curves, workdir / "learning_curves.png")
    write_json(workdir / "metrics.json", metrics)
    return metrics


def _plot_curves(curves, path) -> dict:
    fig = Figure(figsize=(6, 4.5))
    ax = fig.add_subplot()
    out = {}
    for k, (name, wd) in enumerate(curves.items()):
        recs = [r for r in read_metrics(wd) if r.get("kind") == "val"]
        steps = [r["step"] for r in recs]
        pck = [100 * r["pck/mean"] for r in recs]
        out[name] = {"step": steps, "val_pck_mean": pck}
        ax.plot(steps, pck, "o-", color=viz.person_color(k), label=name)
    ax.set_xlabel("training step")
    ax.set_ylabel("validation per-part peak PCK (%)")
    ax.set_title("learning curves (validation rigs)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=9)
    viz.save_figure(fig, path)
    return out


def _print_tables(metrics) -> None:
    print(f"per-part peak PCK (%) on the {metrics['split']} rigs, 95 % bootstrap intervals")
    print(f"{'model':<10}{'images':>7}  " + "  ".join(f"{c:>20}" for c in COLUMNS) + "   ECE")
    for name, m in metrics["models"].items():
        cells = "  ".join(f"{format_ci(*m['pck'][c]):>20}" for c in COLUMNS)
        print(f"{name:<10}{m['images']:>7}  {cells}  {m['ece']:.3f}")
    for name, d in metrics["differences"].items():
        cells = "  ".join(f"{format_ci(*d[c]):>20}" for c in COLUMNS)
        print(f"{name:<17}  {cells}")


if __name__ == "__main__":
    run_script(run, "configs/eval_detector.py", "outputs/eval_detector", "output folder")
