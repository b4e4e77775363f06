"""Figure 4(b): 3D clinician detection PR after cross-view fusion, with/without the prior.

    python -m experiments.detection3d --config=configs/detection3d.py[:smoke] \
        [--workdir=outputs/detection3d]

For every fold (one recording day held out) the prior (flip augmentation on, ``n_layers``
layers, the ``test_layer``-th used) is trained on the other days and applied to the
held-out day; the skeletons it keeps (probability >= ``threshold``) are fused per frame, and
so are all skeletons for the "no prior" curve. A fused skeleton is a true positive when its
head and its neck are both within ``tp_mm`` of a not yet matched ground-truth person
(:func:`mvpose_jax.evaluate.detection_pr`). The fused skeletons are ranked by their
score: the highest single-view detection score of their supporting skeletons ("no prior"
and "prior"), or the highest prior probability of their supporting skeletons ("prior,
ranked by P").
"""

import time

import numpy as np

from experiments import cli, datasets, figures, prior_data
from mvpose_jax import evaluate
from mvpose_jax.data.types import Skeleton3D
from mvpose_jax.files import write_json
from mvpose_jax.multiview.fuse import fuse
from mvpose_jax.prior import crossval
from mvpose_jax.prior.crossval import SkeletonTable


def fuse_frames(frames, keep_fn, *, threshold_mm: float, prob=None):
    """Fuses every frame; ``keep_fn(frame_index, view, index) -> bool`` selects skeletons.

    Returns:
      per frame, a list of dicts with ``joints`` (J, 3) room mm, ``valid``, ``score``
      (highest detection score of the members), ``prob_score`` (highest prior probability
      of the members, or NaN), ``num_support``, ``views``.
    """
    out = []
    for fi, fr in enumerate(frames):
        per_view, probs = [], {}
        for vs in fr.views:
            kept = []
            for i in range(len(vs)):
                if not keep_fn(fi, vs.view, i):
                    continue
                kept.append(
                    Skeleton3D(vs.joints_room[i], vs.valid[i], float(vs.scores[i]), (vs.view,))
                )
                probs[(vs.view, len(kept) - 1)] = np.nan if prob is None else prob(fi, vs.view, i)
            per_view.append(kept)
        fused = fuse(per_view, threshold_mm=threshold_mm)
        out.append(
            [
                {
                    "joints": f.joints,
                    "valid": f.valid,
                    "score": float(f.score),
                    "prob_score": float(max(probs[m] for m in f.members)),
                    "num_support": f.num_support,
                    "views": f.views,
                }
                for f in fused
            ]
        )
    return out


def figure4b(
    frames,
    table: SkeletonTable,
    forest_cfg,
    *,
    n_layers: int,
    test_layer: int,
    threshold: float,
    threshold_mm: float,
    tp_mm: float,
) -> dict:
    """3D detection PR after fusion with and without the prior (see the module docstring)."""
    prob = crossval.prior_probabilities(table, forest_cfg, n_layers=n_layers, test_layer=test_layer)
    lookup = {
        (int(f), int(v), int(i)): p
        for f, v, i, p in zip(table.frame, table.view, table.index, prob)
    }
    keep_all = lambda fi, v, i: True
    keep_prior = lambda fi, v, i: lookup[(fi, v, i)] >= threshold
    get_prob = lambda fi, v, i: lookup[(fi, v, i)]
    fused_none = fuse_frames(frames, keep_all, threshold_mm=threshold_mm, prob=get_prob)
    fused_prior = fuse_frames(frames, keep_prior, threshold_mm=threshold_mm, prob=get_prob)
    truth = [(fr.gt_room, fr.gt_valid) for fr in frames]
    curves = {
        "no_prior": evaluate.detection_pr(truth, fused_none, tp_mm=tp_mm),
        "prior": evaluate.detection_pr(truth, fused_prior, tp_mm=tp_mm),
        "prior_ranked_by_probability": evaluate.detection_pr(
            truth, fused_prior, tp_mm=tp_mm, score_key="prob_score"
        ),
    }
    kept = prob >= threshold
    support = {
        name: np.bincount([d["num_support"] for ds in f for d in ds], minlength=4).tolist()
        for name, f in (("no_prior", fused_none), ("prior", fused_prior))
    }
    return {
        "curves": curves,
        "prior": {
            "threshold": threshold,
            "n_layers": n_layers,
            "test_layer": test_layer,
            "kept_fraction": float(kept.mean()),
            "accuracy": float(np.mean(kept == table.labels)),
            "kept_positive_recall": float(kept[table.labels].mean())
            if table.labels.any()
            else float("nan"),
            "rejected_negative_rate": float((~kept[~table.labels]).mean())
            if (~table.labels).any()
            else float("nan"),
        },
        "support_histogram": support,
        "fused": {"no_prior": fused_none, "prior": fused_prior},
    }


def predictions3d(frames, fused) -> list[dict]:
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
    plt = figures.pyplot()

    workdir, frames, table, info = prior_data.prior_experiment_data(config, workdir)
    t0 = time.perf_counter()
    res = figure4b(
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
    common_recall = min(curves["no_prior"]["max_recall"], curves["prior"]["max_recall"])
    for r in (0.3, 0.5, 0.7, 0.9, common_recall):
        key = f"precision_at_recall_{r:.3f}"
        for name, c in curves.items():
            summary[name][key] = evaluate.precision_at_recall(c, r)
    res["summary"] = summary
    res["common_max_recall"] = common_recall
    for name, f in fused.items():
        write_json(
            workdir / f"predictions3d_{name}.json", {"predictions": predictions3d(frames, f)}
        )
    metrics = {"experiment": "figure4b", "config": config.to_dict(), "data": info, **res}
    try:  # cross-check against the project's evaluator
        ds = datasets.load_dataset(config.data)
        metrics["evaluate_detect3d"] = {
            name: {
                k: v
                for k, v in evaluate.detect3d(ds, predictions3d(frames, f)).items()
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
    write_json(workdir / "metrics.json", metrics)
    print(format_figure4b(metrics))
    return metrics


def format_figure4b(metrics: dict) -> str:
    """The printed Figure 4(b) table: AP and precision at several recalls per setting."""
    d, s = metrics["data"], metrics["summary"]
    common_recall = metrics["common_max_recall"]
    p = metrics["prior"]
    lines = [
        f"Figure 4(b): 3D detection after fusion, {len(d['days'])}-fold leave-one-day-out CV",
        f"  {d['note']}",
        f"  {d['num_frames']} frames, {s['no_prior']['num_gt']} ground-truth persons; "
        f"prior keeps {100 * p['kept_fraction']:.1f}% of {d['num_skeletons']} skeletons "
        f"(accuracy {100 * p['accuracy']:.1f}%)",
        f"  {'setting':30s} {'AP':>6s} {'#det':>6s} {'#TP':>5s} {'max R':>6s} "
        f"{'P@R=.3':>7s} {'P@R=.5':>7s} {f'P@R={common_recall:.2f}':>8s}",
    ]
    for name, v in s.items():
        lines.append(
            f"  {name:30s} {100 * v['ap']:6.1f} {v['num_det']:6d} {v['num_tp']:5d} "
            f"{100 * v['max_recall']:6.1f} "
            f"{100 * v['precision_at_recall_0.300']:7.1f} "
            f"{100 * v['precision_at_recall_0.500']:7.1f} "
            f"{100 * v[f'precision_at_recall_{common_recall:.3f}']:8.1f}"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    cli.run_script(
        run_detection3d,
        "configs/detection3d.py",
        "outputs/detection3d",
        "where metrics.json and figures go",
    )
