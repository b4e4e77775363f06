"""The paper's protocol on an annotated MVOR-layout dataset, in one command.

    python -m experiments.protocol --config=configs/protocol.py \
        --config.data.annotations=DIR/annotations/mvor.json --config.data.root=DIR \
        --config.data.train_days=1,2,3 --config.data.test_days=4 \
        [--config.data.val_days=3] [--config.detector.train.steps=N] --workdir=W
    python -m experiments.protocol --config=configs/protocol.py \
        --config.data.annotations=... --config.protocol.folds=all --workdir=W

On the training days it fine-tunes the shipped detector (``detector``: a
``configs/detector.py`` config; the validation days set its schedule's checks and fit its
score calibration), learns the 3DPS weights from the shipped ones and their operating point
(``pictorial``: ``configs/single_view.py``'s ``train`` and ``operating_point`` blocks), fits
the prior and the part lengths (``pipeline``: a ``configs/pipeline.py`` config), then runs
the pipeline on the test days with the shipped models, with only the detector adapted, and
with every stage adapted. ``protocol.folds=all`` runs every leave-one-day-out fold (the
validation day of a fold: its last training day) and pools the test days.
``:smoke`` shrinks every stage for tests (seconds per stage).
"""

from __future__ import annotations

import ml_collections

from configs import detector as detector_config
from configs import pipeline as pipeline_config
from configs import single_view as single_view_config


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    smoke = arg == "smoke"
    if arg not in (None, "", "smoke"):
        raise ValueError(f"configs/protocol.py: unknown variant {arg!r} (known: smoke)")
    c = ml_collections.ConfigDict()
    c.data = ml_collections.ConfigDict()
    c.data.annotations = ""  # MVOR-layout annotation JSON (required)
    c.data.root = ""  # its image root (holds dayN/); "" = two levels above the JSON
    c.data.train_days = ()  # the adapted models learn on these days
    c.data.val_days = ()  # among or beside train_days; () = the last training day
    c.data.test_days = ()  # () = every day that is neither a training nor a validation day

    c.protocol = ml_collections.ConfigDict()
    c.protocol.folds = ""  # "" = the days above; "all" = every leave-one-day-out fold
    # A camera whose views have a depth reading on fewer than this share of their pixels is
    # reported before training (mvpose_jax.pipeline.MIN_DEPTH_SHARE).
    c.protocol.min_depth_share = 0.25
    c.protocol.stop_after = ""  # stop after this stage (data, detector, pictorial, runs)

    # The shipped models the adaptation starts from and is compared with.
    c.shipped = ml_collections.ConfigDict()
    c.shipped.detector = "assets/detector_rgbd"
    c.shipped.pictorial = "assets/pictorial_rgbd"
    c.shipped.prior = "assets/prior_rgbd/forest.skops"

    # Detector fine-tuning: the shipped detector's recipe (configs/detector.py:corpus, whose
    # architecture the warm start needs), person-centred crops, a short schedule.
    c.detector = detector_config.get_config("corpus")
    c.detector.data.corpus = ""
    # 1,600 steps: on the validation day of docs/protocol.md's shifted recording the
    # peak-PCK curve of this schedule flattens between 1,200 and 1,600 steps.
    c.detector.train.steps = 1600
    c.detector.train.eval_every = 400  # the validation curve in detector/metrics.jsonl
    c.detector.train.ckpt_every = 200
    c.detector.optim.lr = 1e-3
    c.detector.optim.warmup_steps = 40
    if smoke:  # the shipped architecture (the warm start needs it), a few steps
        c.detector.train.steps = 2
        c.detector.train.batch_size = 2
        c.detector.train.eval_every = 2
        c.detector.train.ckpt_every = 1
        c.detector.train.log_every = 1
        c.detector.train.prefetch = 0
        c.detector.optim.warmup_steps = 1
        c.detector.data.crop = (0, 0)  # whole (tiny) images
        c.detector.data.max_frames = 4

    # 3DPS learning: from the shipped weights (regularised towards them), Table 1's fit.
    sv = single_view_config.get_config("smoke" if smoke else None)
    c.pictorial = ml_collections.ConfigDict()
    c.pictorial.train = sv.train
    c.pictorial.operating_point = sv.operating_point
    c.pictorial.warm_start = True  # False: the neutral start of Table 1
    # Keep whichever of the learned, the re-thresholded shipped and the shipped parameters
    # scores the best validation PCK (False: always the learned ones).
    c.pictorial.select = True

    # The pipeline (prior, fusion, refinement, runner) of both the shipped and adapted runs.
    c.pipeline = pipeline_config.get_config("smoke" if smoke else None)
    c.pipeline.data.max_frames = 0
    c.pipeline.runner.progress = False

    c.eval = ml_collections.ConfigDict()
    c.eval.pck_thresh = 0.2
    c.eval.n_boot = 200 if smoke else 2000
    c.eval.seed = 0
    c.eval.gross_mm = 500.0  # a joint this far off is "gross" (beyond the refinement's reach)
    return c
