"""Result files of pipeline runs and their scores (the runner that writes the records is
:mod:`mvpose_jax.pipeline.runner`)."""

from __future__ import annotations

import json
import pathlib
from collections.abc import Iterable, Sequence

import numpy as np

from mvpose_jax import evaluate
from mvpose_jax.files import write_json_atomic
from mvpose_jax.pipeline.core import STAGES
from mvpose_jax.pipeline.frames import view_quality
from mvpose_jax.pipeline.runner import FramesFailedError, latest_records
from mvpose_jax.skeleton import NUM_JOINTS, mvor10_to_coco17

__all__ = [
    "ERRORS_NAME",
    "evaluate_records",
    "export_predictions",
    "truth_present",
]

#: the failed frames of a run and their errors, written by :func:`evaluate_records`.
ERRORS_NAME = "errors.json"


def export_predictions(records: Iterable[dict], out_dir) -> dict[str, str]:
    """Writes the files the evaluation CLI and other tools read.

    Files (in ``out_dir``):
      predictions3d.json: the final 3D skeletons, the ``errors3d`` / ``detect3d`` format —
        a list of {"image_ids": multi-view id, "keypoints3D": 10 × (X, Y, Z) flat, mm,
        camera-1 frame, "score", "support"} (plus "valid").
      predictions3d_initial.json: the same for the fused skeletons before refinement.
      detections2d.json: every single-view skeleton as a COCO-style keypoint result
        {"image_id", "score", "keypoints": 10 × (u, v, s) flat, "coco_keypoints": 17 ×
        (u, v, 2 or 0) flat} — the ``pck2d`` format; ``coco_keypoints``
        (:func:`mvpose_jax.skeleton.mvor10_to_coco17`) is what MVOR's own
        ``eval_pck_2dpose.py`` reads (its neck is the shoulders' mid-point).
      skeletons_room.json: per frame, the final skeletons in the room frame with support
        and views.

    Returns:
      name → path of every file written.
    """
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    final, initial, dets, room = [], [], [], []
    for rec in sorted(records, key=lambda r: r["frame_id"]):
        if "error" in rec:
            continue
        fid = rec["frame_id"]
        frame_room = []
        for s in rec["skeletons"]:
            base = {
                "image_ids": fid,
                "score": s["score"],
                "support": s["support"],
                "valid": s["valid"],
            }
            final.append({**base, "keypoints3D": s["keypoints3D"]})
            initial.append({**base, "keypoints3D": s["initial3D"]})
            frame_room.append(
                {
                    "keypoints3D": s["keypoints3D_room"],
                    "valid": s["valid"],
                    "score": s["score"],
                    "support": s["support"],
                    "views": s["views"],
                }
            )
        room.append(
            {
                "frame_id": fid,
                "image_ids": rec["image_ids"],
                "missing_views": rec.get("missing_views", []),
                "skeletons": frame_room,
            }
        )
        for d in rec["detections2d"]:
            kp10 = np.asarray(d["keypoints"], np.float64).reshape(NUM_JOINTS, 3)
            dets.append(
                {
                    "image_id": d["image_id"],
                    "category_id": 1,
                    "score": d["score"],
                    "keypoints": d["keypoints"],
                    "coco_keypoints": mvor10_to_coco17(kp10).reshape(-1).tolist(),
                    "prior": d.get("prior"),
                    "kept": d.get("kept", True),
                }
            )
    paths = {}
    for name, obj in (
        ("predictions3d", final),
        ("predictions3d_initial", initial),
        ("detections2d", dets),
        ("skeletons_room", room),
    ):
        paths[name] = str(write_json_atomic(out_dir / f"{name}.json", obj))
    return paths


def truth_present(dataset) -> dict[str, bool]:
    """Which ground truth a dataset holds: {"2d": some image has a person with annotated
    keypoints, "3d": some frame has a 3D person}. A recording of one's own cameras
    (``mvpose_jax.data.importer``) holds neither."""
    has2d = any(
        not p.only_bbox and p.valid.any() for iid in dataset.images for p in dataset.persons2d(iid)
    )
    has3d = any(dataset.persons3d(fid) for fid in dataset.frame_ids)
    return {"2d": bool(has2d), "3d": bool(has3d)}


def _pck_metrics(dataset, detections_path, has_truth: bool) -> dict:
    """The single-view PCK of a run's detections: of the method's own 10 joints (its
    predicted neck; with ``mean_interval``, the mean's 95 % bootstrap interval over views),
    and as MVOR's script reads the same file (``coco_keypoints``: the neck
    at the shoulders' mid-point); None without 2D truth."""
    if not has_truth:
        return {"pck2d": None, "pck2d_coco": None}
    dets = json.loads(pathlib.Path(detections_path).read_text())
    pck = evaluate.pck2d(dataset, dets, keypoints="keypoints", return_rows=True)
    # the mean's 95 % bootstrap interval over views (their people move together)
    pck["mean_interval"] = list(evaluate.pck_intervals({"rows": pck.pop("rows")})["mean"])
    return {
        "pck2d": pck,
        "pck2d_coco": evaluate.pck2d(dataset, dets, keypoints="coco_keypoints"),
    }


def _metrics3d(dataset, paths: dict, has_truth: bool, refined: bool) -> dict:
    """The 3D tables of a run (errors and detection, before and after refinement) and the
    refinement's paired change and spread; None without 3D truth."""
    out = {}
    for key, name in (
        ("errors3d_initial", "predictions3d_initial"),
        ("errors3d", "predictions3d"),
        ("detect3d", "predictions3d"),
        ("detect3d_initial", "predictions3d_initial"),
    ):
        fn = evaluate.errors3d if key.startswith("errors") else evaluate.detect3d
        out[key] = fn(dataset, paths[name]) if has_truth else None
    out["refinement_change"] = None
    out["refinement_spread"] = None
    if has_truth and refined:
        pairs = evaluate.paired_errors3d(
            dataset,
            {"initial": paths["predictions3d_initial"], "refined": paths["predictions3d"]},
            "initial",
        )
        out["refinement_change"] = evaluate.error_intervals(
            pairs, ("initial", "refined"), "initial"
        )
        out["refinement_spread"] = evaluate.error_spread(pairs, ("initial", "refined"))
    return out


def evaluate_records(dataset, records: Sequence[dict], out_dir) -> dict:
    """The paper's metrics of pipeline results on the frames of ``dataset``.

    Writes the predictions files and ``errors.json`` (the failed frames and their errors,
    ``[]`` when none failed) into ``out_dir`` and scores the predictions with
    :mod:`mvpose_jax.evaluate` exactly as its CLI would, where the dataset has the truth
    to score against (:func:`truth_present`): 2D PCK needs annotated 2D keypoints, the 3D
    measures 3D persons; a measure without its truth is None.

    Returns:
      {"pck2d" (the 10 joints), "pck2d_coco" (the same file as MVOR's script reads it:
       ``coco_keypoints``, the neck at the shoulders' mid-point), "view_quality"
       (:func:`~mvpose_jax.pipeline.frames.view_quality`: per camera, dropped views and views
       without depth), "errors3d_initial", "errors3d", "detect3d", "detect3d_initial", "truth",
       "num_frames", "num_failed_frames", "failed_frames", "num_skeletons" (3D, final),
       "num_detections2d" (single-view), "errors_file", "stages", "files",
       "refinement_change" (:func:`mvpose_jax.evaluate.error_intervals` of the skeletons
       before and after refinement, paired; None without refinement or 3D truth),
       "refinement_spread" (:func:`mvpose_jax.evaluate.error_spread` of the same pairs:
       median, 90th percentile and share of joints off by > 50 cm)}.

    Raises:
      FramesFailedError: the records of the dataset's frames are all errors.
    """
    wanted = set(dataset.frame_ids)
    records = [r for r in latest_records(records) if r["frame_id"] in wanted]
    failed = [r for r in records if "error" in r]
    ok = [r for r in records if "error" not in r]
    errors_file = write_json_atomic(
        pathlib.Path(out_dir) / ERRORS_NAME,
        [{"frame_id": r["frame_id"], "error": r["error"]} for r in failed],
        indent=1,
    )
    if failed and not ok:
        raise FramesFailedError(
            f"no frame has a result: all {len(failed)} frames failed. First error, frame "
            f"{failed[0]['frame_id']}: {failed[0]['error']} (every error: {errors_file})"
        )
    paths = export_predictions(records, out_dir)
    stages = sorted({s for r in ok for s in r["stages"]}, key=STAGES.index)
    truth = truth_present(dataset)
    metrics = {
        **_pck_metrics(dataset, paths["detections2d"], truth["2d"]),
        "view_quality": view_quality(ok),
        "truth": truth,
        "num_frames": len(ok),
        "num_failed_frames": len(failed),
        "failed_frames": [r["frame_id"] for r in failed],
        "num_skeletons": sum(len(r["skeletons"]) for r in ok),
        "num_detections2d": sum(len(r["detections2d"]) for r in ok),
        "errors_file": str(errors_file),
        "stages": stages,
        "files": paths,
    }
    metrics.update(_metrics3d(dataset, paths, truth["3d"], "refine" in stages))
    return metrics
