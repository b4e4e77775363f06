# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # mvpose_jax walkthrough: one multi-view RGB-D frame, stage by stage
#
# This notebook follows one synchronised frame of three RGB-D cameras through the method of
# Kadkhodamohammadi et al. (WACV 2017):
#
# 1. **detector** — a ResNet part detector turns colour + depth into 10 part score maps;
# 2. **pictorial structures** — per view, exact max-product over part candidates with 3D
#    part-length terms gives whole skeletons, in 2D and (through depth) in 3D;
# 3. **prior** — a random forest over room-frame skeletons rejects implausible ones;
# 4. **fusion** — skeletons of different views with close heads and necks merge;
# 5. **refinement** — every part moves to where the detector in all views, the depth maps
#    and the body's part lengths agree (an exact tree min-sum over label cubes).
#
# It renders its own small synthetic operating room, so it runs anywhere. Open it with
# `jupytext --to notebook notebooks/walkthrough.py` (or run it as a script:
# `python notebooks/walkthrough.py`). Set `MVPOSE_SMOKE=1` for tiny images (the test suite
# does), and `MVPOSE_DETECTOR` / `MVPOSE_PICTORIAL` / `MVPOSE_PRIOR` to use other models.

# %%
import os
import pathlib
import sys

import numpy as np

REPO = pathlib.Path.cwd()
while not (REPO / "configs").is_dir() and REPO != REPO.parent:
    REPO = REPO.parent
sys.path.insert(0, str(REPO))

from configs import loader  # noqa: E402
from experiments import datasets, refine_inputs  # noqa: E402
from mvpose_jax import geometry, pipeline, viz  # noqa: E402

SMOKE = os.environ.get("MVPOSE_SMOKE", "") not in ("", "0")
OUT = pathlib.Path(os.environ.get("MVPOSE_OUT", REPO / "outputs" / "walkthrough"))
OUT.mkdir(parents=True, exist_ok=True)

config = loader.load_config(REPO / "configs" / "demo.py", "smoke" if SMOKE else None)
config.synthetic.out = str(OUT / "data")
for key, env in (
    ("detector", "MVPOSE_DETECTOR"),
    ("pictorial", "MVPOSE_PICTORIAL"),
    ("prior", "MVPOSE_PRIOR"),
):
    if os.environ.get(env):
        config.pipeline.models[key] = os.environ[env]
if not SMOKE:
    config.synthetic.frames = 6  # a few frames are enough to look at
cfg = config.pipeline
print("models:", dict(cfg.models))


def show(fig, name):
    """Saves a figure next to the notebook's outputs (and displays it in Jupyter)."""
    path = viz.save_figure(fig, OUT / f"{name}.png")
    print("figure:", path)
    return fig


# %% [markdown]
# ## The data: a synthetic operating room in the MVOR layout
#
# `mvpose_jax.data.synthetic` ray-casts people in gowns around an operating table, seen by
# three ceiling-mounted RGB-D cameras, and writes colour PNGs, 16-bit depth PNGs (mm) and an
# annotation file exactly as the public MVOR dataset does. Real MVOR loads the same way.

# %%
ann = datasets.synthetic_dataset(config.synthetic, progress=False)
ds = pipeline.open_dataset(str(ann))
train_ds = ds.split(list(config.train_days))
test_ds = ds.split(list(config.test_days))
frame_id = test_ds.frame_ids[0]
frame = pipeline.load_frame(ds, frame_id)
rig = frame.rig
print(ds)
print(
    "frame",
    frame_id,
    "views",
    frame.views,
    "image",
    frame.color.shape[1:3],
    "people (3D ground truth):",
    len(ds.persons3d(frame_id)),
)

# %%
fig = viz.overlay_views(
    list(frame.color) + [viz.depth_to_rgb(d) for d in frame.depth],
    titles=[f"colour {v + 1}" for v in frame.views] + [f"depth {v + 1}" for v in frame.views],
    ncols=len(frame.views),
)
show(fig, "00_inputs")

# %% [markdown]
# ## The models
#
# `Pipeline` loads the shipped detector and pictorial-structures parameters named by the
# config. The random-forest prior is fitted below on the training day's skeletons.

# %%
pl = pipeline.Pipeline(cfg)
print("detector modality", pl.modality, "input scale", pl.scale)
print("stages skipped:", pl.skipped or "none")

# %% [markdown]
# ## 1. Part detector → score maps
#
# The network sees the image resized by `scale`; score cell (r, c) is centred on network
# pixel (8c + 3.5, 8r + 3.5).

# %%
from mvpose_jax import detector  # noqa: E402

images = detector.prepare_inputs(frame.color, frame.depth, pl.modality, pl.scale, pl.depth_norm)
model = pl.detector_model()
scores = np.asarray(detector.predict_scores(model, images))
print(
    "network input",
    images.shape,
    "-> scores",
    scores.shape,
    f"range [{scores.min():.2f}, {scores.max():.2f}]",
)
show(
    viz.plot_score_maps(
        scores[0], image=frame.color[0], stride=8 / pl.scale, offset=detector.CELL_OFFSET / pl.scale
    ),
    "01_scores_view1",
)

# %% [markdown]
# ## 2. Single-view 3D pictorial structures
#
# Per view, exact max-product on the tree (rooted at the neck) over the top-K candidates of
# every part × mixture types; every root state above threshold is decoded and overlapping
# skeletons are suppressed. Depth turns each skeleton into camera-frame 3D.

# %%
from mvpose_jax import pictorial  # noqa: E402

sk = pictorial.detect_views(
    pl.pictorial_params, scores, frame.depth, rig, config=pl.pictorial_config
)
valid = np.asarray(sk.valid)
print("skeletons per view:", valid.sum(axis=1).tolist())
show(
    viz.overlay_views(
        frame.color,
        [np.asarray(sk.uv[v])[valid[v]] for v in range(len(valid))],
        titles=[f"view {v + 1}: {int(valid[v].sum())} skeletons" for v in frame.views],
    ),
    "02_single_view",
)

# %% [markdown]
# ## 3. Room frame and the random-forest prior
#
# Camera-frame joints go to the room frame (origin at the operating table). The prior is
# fitted on the single-view skeletons of the training day, labelled positive when head, neck
# and both shoulders are correct under PCK against that view's ground truth.

# %%
room = np.stack(
    [np.asarray(geometry.camera_to_world(rig.camera(v), sk.xyz_cam[v])) for v in range(len(valid))]
)
train_records = pl.run(
    [pipeline.load_frame(ds, f) for f in train_ds.frame_ids], prior=False, refine=False
)
try:
    forest, counts = pipeline.fit_prior(train_records, train_ds, cfg.prior.forest)
    pl.set_forest(forest)
    print("prior fitted on", counts)
except ValueError as exc:  # too few training skeletons of one of the classes
    forest = None
    print("prior not fitted:", exc)

if forest is not None:
    from mvpose_jax.prior import skeleton_features

    vv, pp = np.nonzero(valid)
    feats = skeleton_features(
        room[vv, pp], np.asarray(sk.joint_valid)[vv, pp], np.asarray(sk.score)[vv, pp]
    )
    prob = forest.predict_proba(feats, layer=int(cfg.prior.layer) or None)
    print("P(real clinician) per single-view skeleton:", np.round(prob, 2).tolist())

# %% [markdown]
# ## 4–5. Fusion and refinement: the whole pipeline
#
# `Pipeline.run` runs all stages (the device programs sharded over every local device) and
# returns, per frame, the 3D skeletons in the room and camera-1 frames with their supporting
# views, before (`initial3D`) and after refinement.

# %%
(result,) = pl.run([frame], prior=forest is not None)
print("stages:", result["stages"])
for s in result["skeletons"]:
    print(f"  skeleton: support {s['support']} views {s['views']}, score {s['score']:.2f}")

initial = np.array([np.reshape(s["initial3D_room"], (10, 3)) for s in result["skeletons"]])
final = np.array([np.reshape(s["keypoints3D_room"], (10, 3)) for s in result["skeletons"]])
fvalid = np.array([s["valid"] for s in result["skeletons"]], bool).reshape(-1, 10)

# %%
if len(final):
    uv, vis = viz.project_skeletons(rig, final, fvalid)
    show(
        viz.overlay_views(
            frame.color, uv, valid=vis, titles=[f"view {v + 1}" for v in frame.views]
        ),
        "03_projected",
    )
    gt = refine_inputs.gt_room(ds.frame(frame_id, load_images=False))
    n = len(final)
    show(
        viz.plot_skeletons_3d(
            np.concatenate([initial, final, gt[0]]),
            np.concatenate([fvalid, fvalid, gt[1]]),
            colors=[(0.6, 0.6, 0.6)] * n
            + [viz.person_color(i) for i in range(n)]
            + [(0, 0, 0)] * len(gt[0]),
            styles=[":"] * n + ["-"] * n + ["--"] * len(gt[0]),
            rig=rig,
            title="fused (dotted), refined (solid), ground truth (dashed)",
        ),
        "04_skeletons3d",
    )
else:
    print("no skeleton in this frame")

# %% [markdown]
# ## Scoring: the evaluation protocols
#
# The predictions written by `export_predictions` are what `python -m mvpose_jax.evaluate`
# reads. Here, 3D part errors of this one frame before and after refinement.

# %%
from mvpose_jax import evaluate  # noqa: E402

one = ds.subset([frame_id])
paths = pipeline.export_predictions([result], OUT / "predictions")
before = evaluate.errors3d(one, paths["predictions3d_initial"])
after = evaluate.errors3d(one, paths["predictions3d"])
print("matched", after["num_matched"], "of", after["num_gt"], "ground-truth skeletons")
for name, r in (("after fusion", before), ("after refinement", after)):
    avg = r["all"]["parts"]["avg"]["mean"]
    print(
        f"  {name:>17}: mean error of the refined parts "
        + ("-" if avg is None else f"{avg:.1f} cm")
    )
