"""Figures of a pipeline run: projections into every view, a 3D plot, the PR curve."""

from __future__ import annotations

import pathlib
from collections.abc import Sequence

import numpy as np

from experiments.refine_inputs import gt_room
from mvpose_jax import pipeline, viz
from mvpose_jax.skeleton import NUM_JOINTS


def pyplot():
    """``matplotlib.pyplot`` on the display-free Agg backend (chosen before pyplot loads)."""
    import matplotlib  # the backend must be chosen before pyplot is imported

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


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
