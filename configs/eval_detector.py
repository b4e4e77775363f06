"""Config of the detector evaluation on held-out rigs (``experiments/eval_detector.py``).

    python -m experiments.eval_detector --config=configs/eval_detector.py \
        --workdir=outputs/eval_detector

Per-part peak PCK with 95 % bootstrap intervals over images, paired differences between
the modalities, the reliability of the peak scores and their expected calibration error,
and the learning curves of the training runs named in ``curves``. ``detectors`` maps a name
to a detector (a weights-only export or training workdir, or ``shipped:<modality>``).
"""

import ml_collections


def get_config(arg=None):
    c = ml_collections.ConfigDict()
    c.corpus = "outputs/corpus/corpus.json"
    c.split = "test"
    c.max_frames = -1
    c.detectors = ml_collections.ConfigDict(
        {"rgbd": "shipped:rgbd", "rgb": "shipped:rgb", "depth": "shipped:depth"}
    )
    c.compare = (("rgbd", "rgb"), ("rgbd", "depth"))
    c.curves = ml_collections.ConfigDict()  # name -> training workdir (metrics.jsonl)
    c.bins = 10
    c.n_boot = 2000
    c.seed = 0
    if arg == "smoke":
        c.max_frames = 2
        c.n_boot = 50
    elif arg not in (None, ""):
        raise ValueError(f"configs/eval_detector.py: unknown variant {arg!r}")
    return c
