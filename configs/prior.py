"""Figure 4(a): accuracy of the random-forest OR prior vs auto-context layers, +/- flipping.

    python -m experiments.prior --config=configs/prior.py --workdir=outputs/prior
    python -m experiments.prior --config=configs/prior.py:smoke        # minutes -> seconds
    python -m experiments.prior --config=configs/prior.py \
        --config.data.annotations=/data/mvor/annotations/camma_mvor_2018.json \
        --config.skeletons=pictorial

Without ``data.annotations`` the synthetic operating room is generated once into
``data.synthetic.out`` (4 days, so the 4 folds are the 4 days as in the paper).
``skeletons`` picks the single-view skeleton source
(``mvpose_jax.prior.sources.collect_skeletons``): "pictorial" (the shipped detector + 3DPS;
the default) or "gt_noisy" (a simulated detector for development and the ``smoke`` variant;
its numbers are not the method's).
"""

from __future__ import annotations

import ml_collections


def base_config() -> ml_collections.ConfigDict:
    """Data, skeleton source and forest settings shared with configs/detection3d.py."""
    c = ml_collections.ConfigDict()
    c.seed = 0
    c.data = ml_collections.ConfigDict()
    c.data.annotations = ""  # an MVOR-layout annotation JSON; "" = synthetic data
    c.data.root = ""  # image root (holds dayN/); "" = two levels above the JSON
    c.data.days = ()  # restrict to these days; () = all
    c.data.synthetic = ml_collections.ConfigDict()
    c.data.synthetic.out = "outputs/synthetic_or"  # generated once, then reused
    c.data.synthetic.variant = ""  # configs/synthetic.py variant
    c.data.synthetic.frames = 160
    c.data.synthetic.days = 4
    c.data.synthetic.seed = 0

    c.skeletons = "pictorial"  # "pictorial" (shipped detector + 3DPS) | "gt_noisy" (simulated)
    c.models = ml_collections.ConfigDict()
    c.models.detector = "mvpose_jax/assets/detector_rgbd"
    c.models.pictorial = "mvpose_jax/assets/pictorial_rgbd"
    c.detector = ml_collections.ConfigDict()
    c.detector.modality = ""  # "" = the checkpoint's
    c.detector.scale = 0.0  # 0 = the checkpoint's
    c.label = ml_collections.ConfigDict()
    c.label.thresh = 0.2  # PCK threshold (fraction of the larger GT box side)

    # gt_noisy corruption model (fractions of the person's box size where lengths).
    n = c.noise = ml_collections.ConfigDict()
    n.jitter = 0.03  # per-joint Gaussian pixel noise
    n.p_missed = 0.10  # person not detected in a view
    n.p_gross = 0.10  # whole skeleton misplaced by gross_shift
    n.gross_shift = (0.3, 0.9)
    n.p_outlier_joint = 0.04  # a joint placed on another part / background
    n.outlier_shift = (0.2, 0.6)
    n.p_side_swap = 0.30  # left and right exchanged
    n.p_drop_joint = 0.02
    n.spurious_rate = 1.0  # Poisson mean of spurious skeletons per view
    n.score_real = 0.70
    n.score_gross = 0.50
    n.score_spurious = 0.45
    n.score_std = 0.15

    f = c.forest = ml_collections.ConfigDict()
    f.n_estimators = 100  # the paper: 100 shallow trees
    f.max_depth = 10
    f.n_folds = 3  # inner folds for the out-of-fold auto-context column (cost: 1 + 3 per layer)
    f.min_samples_leaf = 1
    f.n_jobs = 1
    f.seed = 0
    return c


def shrink_for_smoke(c: ml_collections.ConfigDict) -> None:
    """The shared part of the ``smoke`` variants: tiny synthetic data, simulated skeletons."""
    c.data.synthetic.out = "outputs/synthetic_or_smoke"
    c.data.synthetic.variant = "smoke"  # 160 x 120 images
    c.data.synthetic.frames = 16
    c.skeletons = "gt_noisy"  # seconds, and independent of the shipped models
    c.forest.n_estimators = 10
    c.forest.n_folds = 3


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    c = base_config()
    c.max_layers = 6  # layers evaluated (the paper shows the 4th as best)
    c.flips = (False, True)
    c.save_model = True  # also fit the paper's setting on all frames -> workdir/forest.skops
    c.final = ml_collections.ConfigDict()
    c.final.n_layers = 4
    c.final.test_layer = 4
    if arg == "smoke":
        shrink_for_smoke(c)
        c.max_layers = 3
        c.final.n_layers = 2
        c.final.test_layer = 2
    elif arg:
        raise ValueError(f"configs/prior.py: unknown variant {arg!r} (known: smoke)")
    return c
