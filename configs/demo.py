"""`make demo`: a synthetic operating room, the shipped models, the whole pipeline.

    python -m experiments.demo                      # = make demo
    python -m experiments.demo --config=configs/demo.py:smoke   # tiny images, seconds

Renders ``synthetic.frames`` frames of an operating room whose camera rig no shipped model
saw in training, runs the pipeline with the shipped models (detector, 3DPS with its
operating point, prior, refinement settings) on every frame and prints the paper-style
tables with their intervals; figures and ``metrics.json`` go to ``output``. Setting
``train_days`` fits the prior and the part lengths on those days instead.
"""

from __future__ import annotations

import ml_collections

from configs.pipeline import get_config as pipeline_config


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.output = "outputs/demo"
    c.synthetic = ml_collections.ConfigDict()
    c.synthetic.out = "outputs/demo/data"  # generated once, then reused
    c.synthetic.frames = 48
    c.synthetic.days = 1
    c.synthetic.seed = 7
    c.synthetic.variant = ""  # configs/synthetic.py variant ("" = 640 x 480)
    c.train_days = ()  # () = the shipped prior and part lengths; else fitted on these days
    c.test_days = (1,)
    c.pipeline = pipeline_config()
    c.pipeline.output = c.output
    c.figures = ml_collections.ConfigDict()
    c.figures.num_frames = 2
    if arg == "smoke":
        c.output = "outputs/demo_smoke"
        c.synthetic.out = "outputs/demo_smoke/data"
        c.synthetic.frames = 4
        c.synthetic.variant = "smoke"
        c.pipeline = pipeline_config("smoke")
        c.pipeline.output = c.output
        c.figures.num_frames = 1
    elif arg:
        raise ValueError(f"configs/demo.py: unknown variant {arg!r} (known: smoke)")
    return c
