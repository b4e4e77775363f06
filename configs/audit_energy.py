"""Config of the refinement's energy audit (``experiments/audit_energy.py``).

    python -m experiments.audit_energy --config=configs/audit_energy.py \
        --workdir=outputs/audit_energy

The real chain (shipped detector -> 3DPS -> prior -> fusion, as ``configs/multiview.py:chain``)
gives the initial skeletons of the corpus split ``data.split``; each named variant (energy
settings over the score-map reading of the detector, λ, schedule) is audited on the
skeletons matched to the truth. ``:smoke`` audits two frames; ``:association`` the
re-association settings and schedules around the configured ones, ``:association_final``
the configured refinement without and with it.
"""

import ml_collections

from configs import (
    PAPER_ENERGY,
    PAPER_LAMBDAS,
    PAPER_SCHEDULE,
    REFINE_ENERGY,
    REFINE_LAMBDAS,
    REFINE_SCHEDULE,
    association_config,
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
    if arg in ("association", "association_final"):  # without and with the association
        lam, sch, chosen = REFINE_LAMBDAS, REFINE_SCHEDULE, dict(REFINE_ENERGY)
        on = association_config().to_dict()
        variants = {
            "chosen": dict(lambdas=lam, schedule=sch, energy=chosen),
            "assoc": dict(lambdas=lam, schedule=sch, energy=chosen, association=on),
        }
        for name, change in (
            ("assoc_r12", dict(radius_factor=1.2)),
            ("assoc_r15", dict(radius_factor=1.5)),
            ("assoc_h8", dict(hypotheses=8)),
            ("assoc_h32", dict(hypotheses=32, peaks=12)),
            ("assoc_lifts", dict(triangulate=False)),
            ("assoc_score50", dict(min_score=0.5)),
            ("assoc_r08", dict(radius_factor=0.8)),
        ):
            variants[name] = dict(
                lambdas=lam, schedule=sch, energy=chosen, association=dict(on, **change)
            )
        # The schedule re-checked with the association's label sets.
        for name, other in (
            ("assoc_wide", ((3, 200.0), (5, 80.0), (7, 25.0), (7, 8.0))),
            ("assoc_fine", ((3, 100.0), (5, 40.0), (7, 15.0), (7, 5.0))),
            ("assoc_3stage", ((3, 150.0), (5, 60.0), (7, 20.0))),
        ):
            variants[name] = dict(lambdas=lam, schedule=other, energy=chosen, association=on)
        if arg == "association_final":  # the configured refinement, off and on
            variants = {k: variants[k] for k in ("chosen", "assoc")}
        c.variants = ml_collections.ConfigDict(variants)
    if arg == "smoke":
        c.max_frames = 2
        for v in c.variants.values():
            v.schedule = ((3, 500.0), (3, 100.0))
    elif arg not in (None, "", "tuning", "association", "association_final"):
        raise ValueError(f"configs/audit_energy.py: unknown variant {arg!r}")
    return c
