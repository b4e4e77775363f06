"""The single-view stage learned on annotated views: detector views, 3DPS fit, operating point.

The pieces the paper's protocol runs on each training split, shared by Table 1
(``experiments/single_view.py``) and the one-command protocol (``experiments/protocol.py``):

* :func:`collect_views` — the detector's score maps of every view of some frames, with the
  view's depth, camera and annotated people (:class:`ViewData`).
* :func:`run_views` — every view's skeletons under some pictorial parameters (batched,
  one compiled shape), as COCO-style results.
* :func:`choose_operating_point` — the score threshold and skeleton limit with the best
  F1 or PCK on validation views.
* :func:`view_candidates`, :func:`candidate_ceiling` — every view's candidates under a
  pictorial config, and the PCK of the best skeletons they allow.
* :func:`fit_views` — the structured SVM fit (:func:`mvpose_jax.pictorial.learning.fit`)
  with a config block's settings, from given parameters or the neutral start;
  :func:`learn_pictorial` — that fit, then the operating point.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import jax
import numpy as np

from mvpose_jax import detector, evaluate
from mvpose_jax.detector.targets import limb_field_maps
from mvpose_jax.pictorial.candidates import extract_candidates
from mvpose_jax.pictorial.inference import detect_views, to_coco_results
from mvpose_jax.pictorial.learning import TrainView, fit, views_have_limb_fields
from mvpose_jax.pictorial.model import PSParams
from mvpose_jax.skeleton import NUM_JOINTS

__all__ = [
    "ALL_SKELETONS",
    "ViewData",
    "candidate_ceiling",
    "choose_operating_point",
    "collect_views",
    "fit_views",
    "has_limb_fields",
    "keypoints_of",
    "learn_pictorial",
    "run_views",
    "view_candidates",
    "with_truth_limb_fields",
    "without_limb_fields",
]

#: a threshold below every root score: every decoded skeleton is kept.
ALL_SKELETONS = -1e9
#: what :func:`choose_operating_point` maximises on the validation views.
OP_CRITERIA = ("f1", "pck")


@dataclasses.dataclass
class ViewData:
    """One view as the single-view stage sees it (host arrays)."""

    image_id: int
    frame_index: int
    view: int
    train: TrainView
    color: np.ndarray | None = None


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
    frames: Sequence[int] | None = None,
    depth_norm: str = "metres",
) -> list[ViewData]:
    """Runs the detector over frames of an MVOR-layout dataset (images loaded lazily).

    A detector with the limb head also gives each view its limb fields
    (:attr:`~mvpose_jax.pictorial.TrainView.limb_fields`), which :func:`fit_views` and
    :func:`run_views` then use.

    Args:
      dataset: an ``MVORDataset`` with its image root.
      model: the detector (eval mode); modality, scale, depth_norm: its inputs.
      keep_color: keep each view's colour image (for figures).
      frames: frame indices (default: all).

    Raises:
      ValueError: a frame without images (the image root is missing).
    """
    out = []
    indices = range(len(dataset)) if frames is None else frames
    for fi in indices:
        frame = dataset[fi]
        if frame.color is None or frame.depth is None:
            raise ValueError(f"frame {frame.frame_id} has no images: give the dataset's image root")
        inputs = detector.prepare_inputs(frame.color, frame.depth, modality, scale, depth_norm)
        outputs = jax.device_get(detector.predict_outputs(model, inputs))
        scores = np.asarray(outputs["scores"])
        fields = outputs.get("limb_fields")
        for v in range(frame.num_views):
            tv = TrainView(
                scores[v],
                frame.depth[v],
                frame.rig.camera(v),
                keypoints_of(frame.persons2d[v]),
                None if fields is None else np.asarray(fields[v]),
            )
            out.append(
                ViewData(int(frame.image_ids[v]), fi, v, tv, frame.color[v] if keep_color else None)
            )
    return out


def has_limb_fields(views: Sequence[ViewData]) -> bool:
    """Whether the views carry limb fields: all of them (True) or none (False)
    (:func:`mvpose_jax.pictorial.learning.views_have_limb_fields`; mixed views raise)."""
    return views_have_limb_fields([v.train for v in views])


def without_limb_fields(views: Sequence[ViewData]) -> list[ViewData]:
    """The views with their limb fields dropped (the single-view stage without the limb
    term, e.g. Table 1's "no limb term" rows)."""
    return [
        dataclasses.replace(v, train=dataclasses.replace(v.train, limb_fields=None)) for v in views
    ]


def with_truth_limb_fields(
    views: Sequence[ViewData], scale: float, width_px: float
) -> list[ViewData]:
    """The views with limb fields drawn from their own annotations instead of a detector's:
    :func:`mvpose_jax.detector.targets.make_limb_targets` of each view's annotated people on
    its score cells. With them the limb term sees perfect limb evidence over the same
    candidates, which bounds what any limb head can add (a diagnostic, e.g. Table 1's
    "truth limb fields" row; never shipped).

    Args:
      views: views of :func:`collect_views` (keypoints in image pixels).
      scale: the detector's input scale (image pixels → network-input pixels).
      width_px: half-width of a limb in network-input pixels (the detector recipe's
        ``train.limb_width``).
    """
    if not scale > 0 or not width_px > 0:
        raise ValueError(
            f"with_truth_limb_fields: scale and width_px must be > 0, got {scale}, {width_px}"
        )
    out = []
    for v in views:
        kp = np.array(v.train.keypoints, np.float32).reshape(-1, NUM_JOINTS, 3)
        kp[..., :2] *= np.float32(scale)
        fields = limb_field_maps(kp, np.asarray(v.train.scores).shape[1:], float(width_px))
        out.append(dataclasses.replace(v, train=dataclasses.replace(v.train, limb_fields=fields)))
    return out


def run_views(params: PSParams, views: Sequence[ViewData], config=None, *, batch: int = 3):
    """Detections of every view (vmapped over batches of views) → (COCO results, skeletons).

    ``config`` (a :class:`~mvpose_jax.pictorial.PSConfig`) defaults to the parameters' own.
    Views with limb fields (:func:`collect_views` of a detector with the limb head) add the
    limb term with the parameters' limb weights; drop them (:func:`without_limb_fields`)
    to run without it.
    """
    config = params.config if config is None else config
    limbs = has_limb_fields(views)
    results, skeletons = [], []
    for start in range(0, len(views), batch):
        chunk = list(views[start : start + batch])
        if len(chunk) < batch:  # pad to keep one compiled shape
            chunk = chunk + [chunk[-1]] * (batch - len(chunk))
        scores = np.stack([v.train.scores for v in chunk])
        depth = np.stack([np.asarray(v.train.depth) for v in chunk])
        cams = jax.tree.map(lambda *x: np.stack(x), *[v.train.camera for v in chunk])
        fields = np.stack([v.train.limb_fields for v in chunk]) if limbs else None
        sk = jax.device_get(
            detect_views(params, scores, depth, cams, config=config, limb_fields=fields)
        )
        for i, v in enumerate(views[start : start + batch]):
            one = jax.tree.map(lambda x, i=i: x[i], sk)
            skeletons.append(one)
            results += to_coco_results(one, v.image_id)
    return results, skeletons


_candidates_jit = jax.jit(extract_candidates, static_argnames=("config",))


def view_candidates(views: Sequence[ViewData], config) -> list[tuple[np.ndarray, np.ndarray]]:
    """Every view's candidates under a :class:`~mvpose_jax.pictorial.PSConfig`
    (:func:`~mvpose_jax.pictorial.candidates.extract_candidates`) as host arrays (pixels
    (J, K, 2), validity (J, K)); one compiled program per config and map size."""
    out = []
    for v in views:
        t = v.train
        cand = jax.device_get(
            _candidates_jit(np.asarray(t.scores), np.asarray(t.depth), t.camera, config=config)
        )
        out.append((np.asarray(cand.uv), np.asarray(cand.valid)))
    return out


def candidate_ceiling(
    views: Sequence[ViewData],
    dataset,
    candidates: Sequence[tuple[np.ndarray, np.ndarray]],
    *,
    thresh: float = 0.2,
    seed: int = 0,
    return_rows: bool = False,
) -> dict:
    """The :func:`mvpose_jax.evaluate.pck2d` report of the best skeletons that the views'
    ``candidates`` (:func:`view_candidates`) allow
    (:func:`mvpose_jax.evaluate.best_candidate_detections`, in a ``seed``-ed score order)."""
    items = [
        (v.image_id, v.train.keypoints, uv, ok)
        for v, (uv, ok) in zip(views, candidates, strict=True)
    ]
    best = evaluate.best_candidate_detections(items, thresh, seed)
    return evaluate.pck2d(dataset, best, thresh=thresh, return_rows=return_rows)


def choose_operating_point(
    params: PSParams,
    val_views: Sequence[ViewData],
    val_ds,
    *,
    limits: Sequence[int] = (1, 2, 3, 4, 5, 6, 7, 8),
    pck_thresh: float = 0.2,
    criterion: str = "f1",
):
    """Parameters whose threshold and skeleton limit are the validation views' best, and
    that choice: ``criterion`` "f1", the best F1 of 2D person detection
    (:func:`mvpose_jax.evaluate.best_operating_point`), or "pck", the best mean PCK
    (:func:`mvpose_jax.evaluate.best_pck_operating_point`).

    The argmax baseline keeps its one skeleton per view.
    """
    if criterion not in OP_CRITERIA:
        raise ValueError(
            f"choose_operating_point: criterion must be one of {OP_CRITERIA}, got {criterion!r}"
        )
    if params.config.mode == "argmax":
        return params, {"threshold": None, "max_per_image": 1, "criterion": "one per view"}
    limits = tuple(int(x) for x in limits)
    cfg = dataclasses.replace(params.config, threshold=ALL_SKELETONS, max_people=max(limits))
    results, _ = run_views(params, val_views, cfg)
    choose = (
        evaluate.best_pck_operating_point if criterion == "pck" else evaluate.best_operating_point
    )
    op = choose(val_ds, results, limits=limits, thresh=float(pck_thresh))
    chosen = dataclasses.replace(
        params.config, threshold=op["threshold"], max_people=op["max_per_image"]
    )
    return dataclasses.replace(params, config=chosen), op


def fit_views(
    train_views: Sequence[ViewData],
    config,
    train: Mapping,
    *,
    init: PSParams | None = None,
    verbose: bool = False,
):
    """(parameters, history) of the structured SVM fit on annotated views.

    Args:
      train_views: the fit views.
      config: the :class:`~mvpose_jax.pictorial.PSConfig` (structure, decoding).
      train: the fit's settings (``steps``, ``learning_rate``, ``l2``, ``batch_size``,
        ``seed``, ``neg_weight``, ``candidates`` (0 = the config's K), optional
        ``positives``, ``occluded``, ``neighbours``, ``min_alpha`` and ``min_limb``
        (<= -1e8: free)), as in ``configs/single_view.py``'s ``train`` block.
      init: parameters to start from (and to regularise towards), e.g. shipped ones; default
        the neutral start.
    """
    if not train_views:
        raise ValueError("fit_views: no training views")
    min_alpha = float(train.get("min_alpha", -1e9))
    min_limb = float(train.get("min_limb", -1e9))
    return fit(
        [v.train for v in train_views],
        config,
        steps=int(train["steps"]),
        learning_rate=float(train["learning_rate"]),
        l2=float(train["l2"]),
        batch_size=int(train["batch_size"]),
        seed=int(train["seed"]),
        neg_weight=float(train["neg_weight"]),
        init=init,
        train_candidates=int(train["candidates"]) or None,
        positives=str(train.get("positives", "latent")),
        occluded=str(train.get("occluded", "annotated")),
        neighbours=str(train.get("neighbours", "excluded")),
        min_alpha=None if min_alpha <= -1e8 else min_alpha,
        min_limb=None if min_limb <= -1e8 else min_limb,
        verbose=verbose,
    )


def learn_pictorial(
    train_views: Sequence[ViewData],
    val_views: Sequence[ViewData],
    val_ds,
    config,
    train: Mapping,
    *,
    init: PSParams | None = None,
    limits: Sequence[int] = (1, 2, 3, 4, 5, 6, 7, 8),
    pck_thresh: float = 0.2,
    criterion: str = "f1",
    verbose: bool = False,
):
    """Fits pictorial parameters on training views (:func:`fit_views`), then their operating
    point on validation views (:func:`choose_operating_point`).

    Returns:
      (parameters at their operating point, fit history, operating point).
    """
    if not val_views:
        raise ValueError("learn_pictorial: no validation views")
    params, hist = fit_views(train_views, config, train, init=init, verbose=verbose)
    params, op = choose_operating_point(
        params, val_views, val_ds, limits=limits, pck_thresh=pck_thresh, criterion=criterion
    )
    return params, hist, op
