"""Config of the refinement's energy audit (``experiments/audit_energy.py``).

    python -m experiments.audit_energy --config=configs/audit_energy.py \
        --workdir=outputs/audit_energy

The real chain (shipped detector -> 3DPS -> prior -> fusion, as ``configs/multiview.py:chain``)
gives the initial skeletons of the corpus split ``data.split``; each named variant (energy
settings over the score-map reading of the detector, λ, schedule) is audited on the
skeletons matched to the truth. ``:smoke`` audits two frames.
"""

import ml_collections

from configs import PAPER_SCHEDULE, multiview


def get_config(arg=None):
    c = multiview.get_config("chain_corpus")
    c.data.split = "val"  # the variants are compared on validation rigs
    c.max_frames = 0
    c.variants = ml_collections.ConfigDict(
        {
            "paper": dict(lambdas=(2.0, 0.5), schedule=PAPER_SCHEDULE, energy={}),
        }
    )
    if arg == "smoke":
        c.max_frames = 2
        c.variants.paper.schedule = ((3, 500.0), (3, 100.0))
    elif arg not in (None, ""):
        raise ValueError(f"configs/audit_energy.py: unknown variant {arg!r}")
    return c
