"""Config of the refinement's energy audit (``experiments/audit_energy.py``).

    python -m experiments.audit_energy --config=configs/audit_energy.py \
        --workdir=outputs/audit_energy

The real chain (shipped detector -> 3DPS -> prior -> fusion, as ``configs/multiview.py:chain``)
gives the initial skeletons of the corpus split ``data.split``; each named variant (energy
settings over the score-map reading of the detector, λ, schedule) is audited on the
skeletons matched to the truth. ``:smoke`` audits two frames.
"""

import ml_collections

from configs import (
    PAPER_ENERGY,
    PAPER_LAMBDAS,
    PAPER_SCHEDULE,
    REFINE_ENERGY,
    REFINE_LAMBDAS,
    REFINE_SCHEDULE,
    multiview,
)


def get_config(arg=None):
    c = multiview.get_config("chain_corpus")
    c.data.split = "val"  # the variants are compared on validation rigs
    c.max_frames = 0
    vis = dict(depth_mode="visibility", occlusion_m=0.3, depth_missing_m=0.05)
    undo = ((3, 150.0), (5, 60.0), (7, 20.0), (7, 6.0))  # later stages reach 19.8 cm > 15
    c.variants = ml_collections.ConfigDict(
        {
            "paper": dict(lambdas=PAPER_LAMBDAS, schedule=PAPER_SCHEDULE, energy={}),
            "reach40": dict(
                lambdas=PAPER_LAMBDAS, schedule=PAPER_SCHEDULE, energy=dict(dt_reach_px=40.0)
            ),
            "visibility": dict(lambdas=PAPER_LAMBDAS, schedule=PAPER_SCHEDULE, energy=vis),
            "reach40_vis": dict(
                lambdas=PAPER_LAMBDAS, schedule=PAPER_SCHEDULE, energy=dict(vis, dt_reach_px=40.0)
            ),
            "reach40_vis_undo": dict(
                lambdas=PAPER_LAMBDAS, schedule=undo, energy=dict(vis, dt_reach_px=40.0)
            ),
        }
    )
    if arg == "tuning":  # the chosen refinement (configs.REFINE_*) and settings around it
        lam, sch, chosen = REFINE_LAMBDAS, REFINE_SCHEDULE, dict(REFINE_ENERGY)
        around = {
            "reach25": dict(chosen, dt_reach_px=25.0),
            "reach60": dict(chosen, dt_reach_px=60.0),
            "occlusion30": dict(chosen, occlusion_m=0.3),
            "joint_depth50": dict(chosen, joint_depth_mm=50.0),
        }
        c.variants = ml_collections.ConfigDict(
            {
                "chosen": dict(lambdas=lam, schedule=sch, energy=chosen),
                **{k: dict(lambdas=lam, schedule=sch, energy=e) for k, e in around.items()},
                "paper_lambda": dict(lambdas=PAPER_LAMBDAS, schedule=sch, energy=chosen),
                "paper": dict(lambdas=PAPER_LAMBDAS, schedule=PAPER_SCHEDULE, energy=PAPER_ENERGY),
            }
        )
    if arg == "smoke":
        c.max_frames = 2
        for v in c.variants.values():
            v.schedule = ((3, 500.0), (3, 100.0))
    elif arg not in (None, "", "tuning"):
        raise ValueError(f"configs/audit_energy.py: unknown variant {arg!r}")
    return c
