"""The whole pipeline on an MVOR-layout dataset (real MVOR or synthetic).

    python -m experiments.run_pipeline --config=configs/pipeline.py \
        --config.data.annotations=/data/mvor/annotations/camma_mvor_2018.json \
        --config.data.root=/data/mvor --config.output=outputs/pipeline

Variants: ``configs/pipeline.py:smoke`` (a few frames, small refinement schedule).
"""

from __future__ import annotations

import ml_collections


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.seed = 0
    # Where the frames come from (any MVOR-layout dataset).
    c.data = ml_collections.ConfigDict()
    c.data.annotations = ""  # path of the annotation JSON
    c.data.root = ""  # folder holding dayN/camM/{color,depth}; "" = two levels above the JSON
    c.data.days = ()  # restrict to these recording days; () = all
    c.data.max_frames = 0  # 0 = all frames
    c.output = "outputs/pipeline"

    # Shipped models (paths relative to the package when not found as given).
    c.models = ml_collections.ConfigDict()
    c.models.detector = "assets/detector_rgbd"
    c.models.pictorial = "assets/pictorial"
    c.models.prior = "assets/prior/forest.skops"

    c.stages = ml_collections.ConfigDict()
    c.stages.prior = True
    c.stages.refine = True

    c.detector = ml_collections.ConfigDict()
    c.detector.modality = ""  # "" = the checkpoint's modality
    c.detector.scale = 0.0  # 0 = the checkpoint's input scale

    # Keyword arguments of mvpose_jax.pictorial.detect.
    c.pictorial = ml_collections.ConfigDict()

    c.prior = ml_collections.ConfigDict()
    c.prior.threshold = 0.5  # keep a skeleton when P(real) >= threshold
    c.prior.layer = 4  # auto-context layer used at test time (0 = the forest's default)

    c.fuse = ml_collections.ConfigDict()
    c.fuse.threshold_mm = 300.0  # T_s: heads and necks closer than this merge

    c.refine = ml_collections.ConfigDict()
    c.refine.lambdas = (2.0, 0.5)  # (lambda1, lambda2) of Eq. (2)
    # (k, step mm): the paper's {(3, 50), (5, 10), (7, 2), (7, 1)} in cm.
    c.refine.schedule = ((3, 500.0), (5, 100.0), (7, 20.0), (7, 10.0))
    c.refine.part_lengths = ()  # (9,) mm per tree edge; () = training data, else defaults
    c.refine.polish_steps = 0  # continuous Adam stage after the discrete ones (0 = off)
    c.refine.max_skeletons = 8  # skeletons per frame per device program (padded)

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

    c.figures = ml_collections.ConfigDict()
    c.figures.num_frames = 3  # frames drawn (projections into every view, 3D plot)

    if arg == "smoke":
        c.data.max_frames = 2
        c.refine.schedule = ((3, 500.0), (3, 100.0))
        c.runner.batch_frames = 2
        c.figures.num_frames = 1
    elif arg:
        raise ValueError(f"configs/pipeline.py: unknown variant {arg!r} (known: smoke)")
    return c
