"""Candidates from the location-refinement head: joint recall, candidate ceiling and 3DPS
PCK on the validation rigs, with the part maps as they are and with
:func:`mvpose_jax.detector.votes.vote_maps` (configs/locref_candidates.py).

Every number is on the validation rigs (a choice, not a test): the 3DPS parameters are fitted
on the fit rigs per variant and scored at the operating point chosen on the validation rigs,
as Table 1 does. Writes ``metrics.json`` into the workdir.
"""

from __future__ import annotations

import dataclasses
import pathlib
import time

import numpy as np

from experiments import cli
from experiments.table1_report import pck_row
from mvpose_jax import detector, evaluate
from mvpose_jax.data import mvor
from mvpose_jax.data.shards import dataset_paths, read_manifest
from mvpose_jax.detector import votes
from mvpose_jax.files import write_json
from mvpose_jax.pictorial.config import PSConfig
from mvpose_jax.pipeline import adapt
from mvpose_jax.skeleton import JOINT_NAMES, NUM_JOINTS


def view_offsets(dataset, model, scale: float, depth_norm: str) -> list[np.ndarray]:
    """(h, w, J, 2) location-refinement offsets of every view, in ``collect_views`` order."""
    out = []
    for fi in range(len(dataset)):
        frame = dataset[fi]
        inputs = detector.prepare_inputs(frame.color, frame.depth, "rgbd", scale, depth_norm)
        out.extend(votes.predict_locref(model, inputs))
    return out


def finer_views(views, offsets, up: int, sigma: float) -> list[adapt.ViewData]:
    """The views with :func:`~mvpose_jax.detector.votes.vote_maps` part maps (and limb
    fields on the same grid); ``up`` = 0 leaves them as they are."""
    if up == 0:
        return list(views)
    out = []
    for v, off in zip(views, offsets, strict=True):
        t = v.train
        fields = None if t.limb_fields is None else votes.upsample_fields(t.limb_fields, up)
        scores = np.asarray(votes.vote_maps(t.scores, off, up=up, sigma=sigma))
        out.append(
            dataclasses.replace(v, train=dataclasses.replace(t, scores=scores, limb_fields=fields))
        )
    return out


def joint_recall(views, candidates, thresh: float) -> tuple[dict, float]:
    """({part: share of annotated joints with a valid candidate within the PCK radius}, valid
    candidates per part and view) of the views' candidates (:func:`adapt.view_candidates`)."""
    hits, counts, n_cand = np.zeros(NUM_JOINTS), np.zeros(NUM_JOINTS), 0
    for v, (uv, ok) in zip(views, candidates, strict=True):
        n_cand += int(ok.sum())
        for kp in v.train.keypoints:
            ann = evaluate.annotated_joints(kp)
            if not ann.any():
                continue
            radius = thresh * evaluate.person_size(kp)
            near = ok & (np.linalg.norm(uv - kp[:, None, :2], axis=-1) <= radius)
            hits += ann & near.any(axis=1)
            counts += ann
    recall = {name: 100.0 * h / max(c, 1) for name, h, c in zip(JOINT_NAMES, hits, counts)}
    recall["all"] = 100.0 * hits.sum() / max(counts.sum(), 1)
    return recall, n_cand / max(len(views), 1) / NUM_JOINTS


def run(config, workdir) -> dict:
    workdir = pathlib.Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    if not config.data.get("corpus", ""):
        raise ValueError("locref_candidates: data.corpus (a corpus manifest) is required")
    manifest = read_manifest(config.data.corpus)
    fit_ds, val_ds = (mvor.load_mvor(*dataset_paths(manifest, s)) for s in ("fit", "val"))
    model, dcfg = detector.load_detector(str(config.detector))
    scale = float(config.detector_scale) or float(dcfg.get("data", {}).get("scale", 1.0))
    norm = str(dcfg.get("data", {}).get("depth_norm", "metres") or "metres")
    fit_views = adapt.collect_views(fit_ds, model, "rgbd", scale, depth_norm=norm)
    val_views = adapt.collect_views(val_ds, model, "rgbd", scale, depth_norm=norm)
    fit_off = view_offsets(fit_ds, model, scale, norm)
    val_off = view_offsets(val_ds, model, scale, norm)
    thresh = float(config.eval.pck_thresh)
    base = dataclasses.replace(
        PSConfig.from_mapping(config.pictorial), mode="3dps", input_scale=scale
    )
    results = {}
    for up, sigma in config.variants:
        t0 = time.time()
        up, sigma = int(up), float(sigma)
        name = "stride-8 maps" if up == 0 else f"vote maps, stride {8 // up}, sigma {sigma:g}"
        cfg = base if up == 0 else votes.fine_config(base, up)
        fv, vv = (
            finer_views(fit_views, fit_off, up, sigma),
            finer_views(val_views, val_off, up, sigma),
        )
        cands = adapt.view_candidates(vv, cfg)
        recall, per_part = joint_recall(vv, cands, thresh)
        seed = int(config.eval.seed)
        ceiling = pck_row(adapt.candidate_ceiling(vv, val_ds, cands, thresh=thresh, seed=seed))
        params, _ = adapt.fit_views(fv, cfg, config.train.to_dict())
        params, op = adapt.choose_operating_point(
            params,
            vv,
            val_ds,
            limits=tuple(config.operating_point.limits),
            pck_thresh=thresh,
            criterion=str(config.operating_point.get("criterion", "f1")),
        )
        res, _ = adapt.run_views(params, vv, params.config)
        results[name] = {
            "up": up,
            "sigma": sigma,
            "val_joint_recall": recall,
            "val_candidates_per_part": per_part,
            "val_candidate_ceiling": ceiling,
            "val_pck_3dps": pck_row(evaluate.pck2d(val_ds, res, thresh=thresh)),
            "operating_point": {"threshold": op["threshold"], "max_per_image": op["max_per_image"]},
            "seconds": time.time() - t0,
        }
        r = results[name]
        print(
            f"{name}: joint recall {recall['all']:.1f} ({per_part:.1f} candidates per part), "
            f"candidate ceiling {r['val_candidate_ceiling']['Avg']:.1f} (wrists "
            f"{r['val_candidate_ceiling']['Wrist']:.1f}), 3DPS {r['val_pck_3dps']['Avg']:.1f} "
            f"(wrists {r['val_pck_3dps']['Wrist']:.1f})",
            flush=True,
        )
    metrics = {"variants": results, "val_views": len(val_views), "fit_views": len(fit_views)}
    write_json(workdir / "metrics.json", metrics, indent=2)
    return metrics


if __name__ == "__main__":
    cli.run_script(
        run, "configs/locref_candidates.py", "outputs/locref_candidates", "where metrics.json goes"
    )
