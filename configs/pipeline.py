"""The whole pipeline on an MVOR-layout dataset (real MVOR or synthetic).

    python -m experiments.run_pipeline --config=configs/pipeline.py \
        --config.data.annotations=/data/mvor/annotations/camma_mvor_2018.json \
        --config.data.root=/data/mvor --config.data.train_days=1,2,3 \
        --config.output=outputs/pipeline
    python -m experiments.crossval --config=configs/pipeline.py [--config.data.annotations=...]

``data.train_days`` fits the prior and the part lengths on those days and tests on the
others (or on ``data.days``); without it the prior is ``models.prior`` (by default the
shipped forest, ``mvpose_jax/assets/prior_rgbd``, fitted by ``experiments/fit_prior.py`` on
the shipped detector's and 3DPS's skeletons) and the part lengths the refinement's
defaults, so a recording without any annotation runs as it is.
Variants: ``configs/pipeline.py:smoke`` (a few frames, small refinement schedule and forest).
"""

from __future__ import annotations

import ml_collections

from configs import (
    REFINE_ENERGY,
    REFINE_LAMBDAS,
    REFINE_SCHEDULE,
    SMOKE_SCHEDULE,
    association_config,
    energy_settings,
)


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.seed = 0
    # Where the frames come from (any MVOR-layout dataset).
    c.data = ml_collections.ConfigDict()
    c.data.annotations = ""  # path of the annotation JSON
    c.data.root = ""  # folder holding dayN/camM/{color,depth}; "" = two levels above the JSON
    c.data.days = ()  # test days; () = every day not in train_days
    c.data.train_days = ()  # fit the prior and part lengths on these days; () = shipped models
    c.data.max_frames = 0  # test frames to run (the first ones); 0 = all
    c.output = "outputs/pipeline"

    # Shipped models (paths relative to the package when not found as given).
    c.models = ml_collections.ConfigDict()
    c.models.detector = "assets/detector_rgbd"
    c.models.pictorial = "assets/pictorial_rgbd"
    # The prior's forest (AutoContextForest.save) when no data.train_days are given (with
    # them it is fitted on those days); the shipped one belongs to the shipped detector + 3DPS.
    c.models.prior = "assets/prior_rgbd/forest.skops"

    c.stages = ml_collections.ConfigDict()
    c.stages.prior = True
    c.stages.refine = True

    c.detector = ml_collections.ConfigDict()
    c.detector.modality = ""  # "" = the checkpoint's modality
    c.detector.scale = 0.0  # 0 = the checkpoint's input scale

    # Inference settings overriding the pictorial parameters' own (None = keep theirs).
    ph = ml_collections.config_dict.placeholder
    c.pictorial = ml_collections.ConfigDict()
    c.pictorial.threshold = ph(float)  # root max-marginal a skeleton must exceed
    c.pictorial.max_people = ph(int)  # skeletons per view
    c.pictorial.num_candidates = ph(int)  # candidates per part (state space K x types)
    c.pictorial.nms_overlap = ph(float)  # part-box IoU of suppression
    c.pictorial.decoding = ph(str)  # "nms" or "exclusive" (PSConfig.decoding)

    c.prior = ml_collections.ConfigDict()
    c.prior.threshold = 0.5  # keep a skeleton when P(real) >= threshold
    c.prior.layer = 4  # auto-context layer used at test time (0 = the forest's default)
    # The forest fitted when an experiment trains the prior (paper: 100 trees, depth <= 10,
    # 4 auto-context layers, flip augmentation, the 4th layer at test time).
    c.prior.forest = ml_collections.ConfigDict()
    c.prior.forest.n_layers = 4
    c.prior.forest.test_layer = 4
    c.prior.forest.n_estimators = 100
    c.prior.forest.max_depth = 10
    c.prior.forest.n_folds = 3
    c.prior.forest.flip_augment = True
    c.prior.forest.seed = 0

    c.fuse = ml_collections.ConfigDict()
    c.fuse.threshold_mm = 300.0  # T_s: heads and necks closer than this merge
    # > 0: per joint, views farther than this (mm) from the largest agreeing group are
    # outvoted (two that disagree: the higher part score wins); 0 = the mean of all views.
    c.fuse.robust_mm = 0.0

    c.refine = ml_collections.ConfigDict()
    c.refine.lambdas = REFINE_LAMBDAS  # (lambda1, lambda2) of Eq. (2)
    c.refine.schedule = REFINE_SCHEDULE  # (k, step mm), coarse to fine
    c.refine.energy = energy_settings(**REFINE_ENERGY)  # EnergyConfig fields (None: default)
    c.refine.part_lengths = ()  # (9,) mm per tree edge; () = training data, else defaults
    c.refine.polish_steps = 0  # continuous Adam stage after the discrete ones (0 = off)
    # The first stage's re-association across views (AssociationSettings fields; enabled
    # False: the cube-only schedule).
    c.refine.association = association_config()
    # Widths of the refinement's programs: a frame's fused skeletons fill rows of the widest
    # while more remain, the rest one row of the narrowest that holds them (padded).
    c.refine.row_sizes = (2, 4, 8)

    c.runner = ml_collections.ConfigDict()
    c.runner.batch_frames = 4  # frames loaded and written together (a multiple of the devices)
    c.runner.frames_per_device = 1  # frames per device per program call (1: results exact
    #                                  whatever the batching or device count)
    c.runner.resume = True  # continue an interrupted run from its results.jsonl
    c.runner.progress = True

    # Multi-host: jax.distributed.initialize(...) when enabled; each process takes every
    # num_processes-th frame and writes results.p<i>.jsonl; process 0 merges.
    c.distributed = ml_collections.ConfigDict()
    c.distributed.enabled = False
    c.distributed.coordinator_address = ""
    c.distributed.num_processes = 0
    c.distributed.process_id = -1

    # Synthetic data for experiments without data.annotations (experiments/crossval.py).
    c.synthetic = ml_collections.ConfigDict()
    c.synthetic.out = "outputs/synthetic_or_cv"  # generated once, then reused
    c.synthetic.frames = 48
    c.synthetic.days = 4
    c.synthetic.seed = 1
    c.synthetic.variant = ""  # configs/synthetic.py variant
    c.crossval = ml_collections.ConfigDict()
    c.crossval.max_frames_per_day = 0  # 0 = every frame of each day

    c.figures = ml_collections.ConfigDict()
    c.figures.num_frames = 3  # frames drawn (projections into every view, 3D plot)

    if arg == "smoke":
        c.data.max_frames = 2
        c.prior.layer = 2
        c.prior.forest.n_layers = 2
        c.prior.forest.test_layer = 2
        c.prior.forest.n_estimators = 10
        c.refine.schedule = SMOKE_SCHEDULE
        c.runner.batch_frames = 2
        c.figures.num_frames = 1
        c.synthetic.out = "outputs/synthetic_or_cv_smoke"
        c.synthetic.frames = 8
        c.synthetic.variant = "smoke"
        c.crossval.max_frames_per_day = 2
    elif arg:
        raise ValueError(f"configs/pipeline.py: unknown variant {arg!r} (known: smoke)")
    return c
