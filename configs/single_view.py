"""Table 1: single-view PCK of 3DPS (RGB-D / RGB / Depth), 2DPS and detector-argmax settings.

    python -m experiments.single_view --config=configs/single_view.py
    python -m experiments.single_view --config=configs/single_view.py:smoke   # minutes
    python -m experiments.single_view --config=configs/single_view.py \
        --config.data.annotations=/data/mvor/annotations/camma_mvor_2018.json \
        --config.data.root=/data/mvor --config.data.train_days=1,2,3 --config.data.test_days=4

Without ``data.annotations`` a synthetic operating room (``data.synthetic``, see
configs/synthetic.py) is generated once into ``<workdir>/data``; days ``train_days`` train
the structured SVM and days ``test_days`` are the test split, every view a single image.
A detector with the limb head adds the limb term to every 3DPS / 2DPS setting; a setting
ending in ``:nolimb`` leaves it out (fit, operating point and test); one ending in
``:truthlimb`` feeds it limb fields drawn from the annotations instead of the detector's
(an upper bound of the limb term, never shipped).
``ship_dir`` (e.g. ``mvpose_jax/assets``) saves the fitted parameters as
``pictorial_<modality>`` (3DPS) and ``pictorial_2dps_<modality>``.
"""

from __future__ import annotations

import ml_collections

from configs import synthetic


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    smoke = arg == "smoke"
    if arg not in (None, "", "smoke", "corpus"):
        raise ValueError(f"configs/single_view.py: unknown variant {arg!r}")
    c = ml_collections.ConfigDict()
    c.data = ml_collections.ConfigDict()
    c.data.corpus = ""  # a corpus manifest: its fit / val / test rigs replace the days below
    c.data.annotations = ""  # MVOR-layout JSON; "" = synthetic
    c.data.root = ""  # its image root (holds dayN/)
    c.data.train_days = (1,)
    c.data.val_days = (1,)  # the operating point is chosen on these days
    c.data.test_days = (2,)
    c.data.synthetic = synthetic.get_config("smoke" if smoke else None)
    c.data.synthetic.frames = 6 if smoke else 80
    c.data.synthetic.days = 2
    c.data.synthetic.seed = 101

    if arg == "corpus":
        c.data.corpus = "outputs/corpus/corpus.json"
    c.detectors = ml_collections.ConfigDict(
        dict(
            rgbd="mvpose_jax/assets/detector_rgbd",
            rgb="mvpose_jax/assets/detector_rgb",
            depth="mvpose_jax/assets/detector_depth",
        )
    )
    c.detector_scale = 0.0  # 0 = the detector checkpoint's own input scale
    c.settings = (
        "3dps:rgbd",
        "3dps:rgbd:nolimb",  # the same detector's score maps without the limb term
        "3dps:rgb",
        "3dps:depth",
        "2dps:rgbd",
        "argmax:rgbd",
        "3dps:rgbd:nms",  # the same fits decoded the other way (see c.pictorial.decoding)
        "2dps:rgbd:nms",
    )
    if smoke:
        c.settings = ("3dps:rgbd", "2dps:rgbd", "argmax:rgbd")

    # mvpose_jax.pictorial.PSConfig fields (mode and input_scale are set per setting).
    c.pictorial = ml_collections.ConfigDict(
        dict(
            num_types=3,
            # Chosen on the val rigs (3DPS RGB-D val PCK, best-PCK operating point): K = 12
            # gives what K = 24 gives (70.5; at min_score 0.02 a part rarely has more than
            # 12 candidates), in a state space half as large.
            num_candidates=12,
            # Virtual candidates (PSConfig.virtual_candidates): a state for a joint the
            # detector does not see, at its mean offset from each of the parent's best
            # candidates, with this detector score and no depth. Val PCK with K = 12:
            # none 70.5; 12 at score 0.05 / 0.02 / 0.005 / 0.001 / 0.0003: 70.3 / 70.4 /
            # 70.8 / 71.2 / 71.4; 6 at 0.001: 71.2 (fewer states than 12).
            virtual_candidates=6,
            virtual_score=0.0003,
            # Candidates below this detector score are masked out. Chosen on the val rigs
            # with the shipped RGB-D detector: 0.02 raises the candidate ceiling from 75.8 to
            # 76.7 and 3DPS without the limb term from 64.1 to 65.9 (0.05 before).
            min_score=0.02,
            max_people=8,
            num_roots=32,
            threshold=0.0,
            disp_scale_px=32.0,
            missing_depth_m=0.3,
            nms_overlap=0.3,
            part_box_px=32.0,
            # "exclusive": each candidate serves one skeleton. Chosen on the validation rigs
            # with the shipped RGB-D detector: val PCK of 3DPS 62.2 against 60.7 for "nms"
            # (each at its best-F1 operating point; 2DPS 59.8 against 58.9). Table 1's
            # ":nms" settings and their val_pck in metrics.json repeat the comparison.
            decoding="exclusive",
            # points of a (parent, child) segment at which the limb field is read
            limb_samples=10,
        )
    )
    # Per-modality PSConfig fields over c.pictorial (a modality not named takes c.pictorial
    # as is). RGB-D: K = 8. On the val rigs at min_score 0.02 its parts have 3 candidates
    # (median, 7 at the 99th percentile, 10 at most; 0.2 % of parts more than 8), and 3DPS
    # gives 74.6 val PCK at K = 8 as at 12, at the same operating point, in 0.7x the
    # single-view time; with the detector at input scale 0.7, 1.1 % of parts have more than
    # 8 and K = 8 gives the val PCK of K = 12 (75.6). RGB and depth keep 12: 30 % / 18 % of
    # their parts have more than 8.
    c.pictorial_by_modality = ml_collections.ConfigDict(dict(rgbd=dict(num_candidates=8)))
    if smoke:
        c.pictorial.num_types = 2
        c.pictorial.num_candidates = 12
        c.pictorial.disp_scale_px = 8.0
        c.pictorial.part_box_px = 8.0

    # Structured SVM (mvpose_jax.pictorial.learning.fit); candidates = K during training.
    c.train = ml_collections.ConfigDict(
        dict(
            steps=30 if smoke else 200,
            learning_rate=0.02,
            l2=1e-3,
            batch_size=32,
            neg_weight=1.0,
            candidates=8 if smoke else 12,
            seed=0,
            positives="latent",  # or "annotated" (see pictorial.learning.build_examples)
            occluded="annotated",  # or "latent": occluded joints free in the positives
            # or "rooted": the structured hinge also decodes the person's own neck with
            # anyone's limbs (pictorial.learning.build_examples). Val PCK 70.4 against 70.5
            # (K = 24, no virtual candidates): left out.
            neighbours="excluded",
            min_alpha=0.6,  # alpha >= this (projected steps, bound chosen on val); -1e9: free
            # The limb weights' bound, likewise (-1e9: free). Free, the SSVM gives the arms'
            # edges negative weights (val PCK 63.7 with the term, 64.1 without, min_score
            # 0.05); the bound was chosen on the val rigs (min_score 0.02, val PCK of 3DPS
            # RGB-D): none 65.9, 0: 65.4, 1: 65.6, 2: 66.5, 4: 66.6, 8: 67.5, 16: 68.1,
            # 32: 68.2, 64: 67.6. At 32 every edge's weight sits at the bound.
            min_limb=32.0,
        )
    )
    # Every setting is scored at its operating point: the root threshold and skeleton
    # limit with the best mean PCK on the validation views (criterion "pck",
    # mvpose_jax.evaluate.best_pck_operating_point; "f1": the best F1 of 2D person
    # detection, evaluate.best_operating_point), saved with the shipped parameters. PCK is
    # what Table 1 measures: with the shipped RGB-D 3DPS the F1 point (threshold -8.05, 6
    # per view) scored val PCK 68.2 and every decoded skeleton 70.5.
    c.operating_point = ml_collections.ConfigDict(
        dict(limits=(1, 2, 3, 4, 5, 6, 7, 8), criterion="pck")
    )
    c.eval = ml_collections.ConfigDict(
        dict(
            pck_thresh=0.2,
            # validation candidate ceilings at these (K, min_score) (pictorial.num_candidates,
            # pictorial.min_score: the candidates per part and the score below which they
            # are masked)
            candidate_sweep=((12, 0.05),)
            if smoke
            else ((12, 0.02), (24, 0.05), (24, 0.02), (24, 0.01), (48, 0.01), (48, 0.002)),
            n_boot=200 if smoke else 2000,
            seed=0,
            # PCK by person size (the PCK normaliser, original pixels): bins of these edges
            # (an edge of 10,000 px or more is printed as no bound). On the val rigs 46 %
            # of the annotated people are under 100 px.
            size_edges=(0.0, 100.0, 150.0, 10000.0),
            compare=(
                ("3dps:rgbd", "3dps:rgbd:nolimb"),
                ("3dps:rgbd", "2dps:rgbd"),
                ("2dps:rgbd", "argmax:rgbd"),
                ("3dps:rgbd", "3dps:rgb"),
                ("3dps:rgbd", "3dps:depth"),
                ("3dps:rgbd", "3dps:rgbd:nms"),
                ("2dps:rgbd", "2dps:rgbd:nms"),
            ),
        )
    )
    c.figure = ml_collections.ConfigDict(dict(num_views=4 if not smoke else 2))
    # Further MVOR-layout datasets to evaluate on: list of {name, annotations, root}.
    c.extra = []
    c.ship_dir = ""
    return c
