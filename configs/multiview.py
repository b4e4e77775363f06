"""Table 2: 3D part errors by supporting views, initial / after opt. / opt. without Phi_depth.

    python -m experiments.multiview --config=configs/multiview.py [--workdir=outputs/multiview]
    python -m experiments.multiview --config=configs/multiview.py:smoke
    python -m experiments.multiview --config=configs/multiview.py:surface \
        --workdir=outputs/multiview_surface     # truth on the depth surface, as MVOR's
    python -m experiments.multiview --config=configs/multiview.py:chain \
        --workdir=outputs/multiview_chain     # the real chain (:chain_smoke: 1 frame)

Without ``data.annotations`` the synthetic operating room (``outputs/synthetic_or``, 4 days)
is generated once; the test split is ``data.test_days`` and the part lengths come from
``data.train_days``. ``init`` and ``scores`` name the sources of the refinement's inputs
(see ``experiments/multiview.py`` and ``experiments/refine_inputs.py``).
"""

from __future__ import annotations

import ml_collections

from configs import (
    PAPER_ENERGY,
    PAPER_LAMBDAS,
    PAPER_SCHEDULE,
    REFINE_ENERGY,
    REFINE_LAMBDAS,
    REFINE_SCHEDULE,
    SMOKE_SCHEDULE,
    association_config,
    energy_settings,
)


def data_config() -> ml_collections.ConfigDict:
    d = ml_collections.ConfigDict()
    d.corpus = ""  # a corpus manifest: train_split / test_split rigs replace the days below
    d.train_split = "fit"
    d.test_split = "test"
    d.annotations = ""  # an MVOR-layout annotation JSON; "" = synthetic data
    d.root = ""
    d.days = ()
    d.train_days = (1, 2, 3)
    d.test_days = (4,)
    # The 3D truth: "centres" = the dataset's joints as stored (synthetic: joint centres);
    # "surface" = re-annotated on the depth surface as MVOR's tool placed its joints
    # (mvpose_jax/data/surface.py).
    d.truth = "centres"
    d.synthetic = ml_collections.ConfigDict(
        dict(out="outputs/synthetic_or", variant="", frames=160, days=4, seed=0)
    )
    return d


def source_config(c: ml_collections.ConfigDict) -> None:
    c.seed = 0
    c.init = "perturbed_gt"
    c.scores = "gt_blobs"
    # Supporting views: "visible" = the views that see the person's head and neck (people
    # seen by none are left out); "drawn" = drawn with the paper's shares, support_share.
    c.support_from = "visible"
    c.support_share = (0.30, 0.43, 0.27)  # the paper's distribution of supporting views
    c.init_sigma_mm = (180.0, 150.0, 110.0)  # per support 1, 2, 3 (free joints)
    c.head_neck_sigma_mm = (40.0, 30.0, 25.0)
    c.blob_peak = 0.95
    c.blob_sigma_cells = 1.0
    c.blob_jitter_cells = 0.5
    c.blob_miss = 0.1
    c.clutter_blobs = 2
    c.max_people = 8  # skeletons per frame are padded to this (one compilation)
    c.schedule = REFINE_SCHEDULE  # (k, step mm)
    c.energy = energy_settings(**REFINE_ENERGY)  # EnergyConfig fields (None: default)
    # The first stage's re-association across views (AssociationSettings fields): Table 2's
    # "after_assoc" column, the audit's and the sweep's label sets; enabled=False: off.
    c.association = association_config()
    # The real chain (init = "pipeline", scores = "detector"): shipped models, optional prior.
    c.chain = ml_collections.ConfigDict()
    c.chain.detector = "assets/detector_rgbd"
    c.chain.pictorial = "assets/pictorial_rgbd"
    c.chain.prior = ""  # a forest file fitted on the training days; "" = no prior
    c.chain.prior_threshold = 0.5
    c.chain.fuse_threshold_mm = 300.0  # T_s
    c.chain.fuse_robust_mm = 0.0  # > 0: per-joint vote of the fusion (configs/pipeline.py)
    c.chain.pictorial_threshold = ml_collections.config_dict.placeholder(float)  # None = shipped


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.data = data_config()
    source_config(c)
    c.lambdas = REFINE_LAMBDAS
    c.polish_steps = 30
    # Extra columns: the paper's refinement (energy, λ and schedule) beside the one used.
    c.diagnostic = ml_collections.ConfigDict(
        dict(paper=dict(lambdas=PAPER_LAMBDAS, schedule=PAPER_SCHEDULE, energy=PAPER_ENERGY))
    )
    c.max_frames = 0  # 0 = every test frame
    c.num_figures = 2
    c.n_boot = 2000  # bootstrap resamples of the intervals
    variants = (arg or "").split("_")
    if "chain" in variants:  # the real chain: detector score maps, pipeline skeletons
        c.init = "pipeline"
        c.scores = "detector"
        c.max_frames = 0  # every test frame (40 on the synthetic day 4)
    if "surface" in variants:
        c.data.truth = "surface"
    if "corpus" in variants:  # held-out rigs of the rendered corpus
        c.data.corpus = "outputs/corpus/corpus.json"
    if "smoke" in variants:
        c.max_frames = 1 if "chain" in variants else 3
        c.num_figures = 1
        c.polish_steps = 5
        c.schedule = SMOKE_SCHEDULE
        c.n_boot = 100
        c.diagnostic = ml_collections.ConfigDict(
            dict(paper=dict(lambdas=PAPER_LAMBDAS, schedule=((3, 500.0),), energy=PAPER_ENERGY))
        )
    if any(v not in ("", "chain", "smoke", "surface", "corpus") for v in variants):
        raise ValueError(
            f"configs/multiview.py: unknown variant {arg!r} (use 'smoke', "
            f"'chain', 'surface' or '_'-joined ones such as 'chain_smoke')"
        )
    return c
