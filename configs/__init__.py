"""Experiment configs: every ``configs/<name>.py`` defines ``get_config(arg=None)``.

Values several configs share live here.
"""

from mvpose_jax.multiview.refine import PAPER_LAMBDAS, PAPER_SCHEDULE

# PAPER_SCHEDULE: the paper's label schedule of the refinement, (k, step mm), and
# PAPER_LAMBDAS: its (λ1, λ2); both the library's defaults, owned by mvpose_jax.multiview.

__all__ = [
    "PAPER_ENERGY",
    "PAPER_LAMBDAS",
    "PAPER_SCHEDULE",
    "REFINE_ASSOCIATION",
    "REFINE_ENERGY",
    "REFINE_LAMBDAS",
    "REFINE_SCHEDULE",
    "SMOKE_SCHEDULE",
    "association_config",
    "energy_settings",
]

#: the two-stage schedule of the smoke variants.
SMOKE_SCHEDULE = ((3, 500.0), (3, 100.0))

# The refinement the pipeline, the demo and Table 2 use, chosen on the corpus's fit (λ grid)
# and val (energy audit) rigs, never its test rigs (docs/refine.md gives the measurements):
#: stages whose later moves (±12, ±6, ±1.8 cm: 19.8 cm) can undo the first one's 15 cm step.
REFINE_SCHEDULE = ((3, 150.0), (5, 60.0), (7, 20.0), (7, 6.0))
#: (λ1, λ2): the λ grid's minimum on the fit rigs against the surface-annotated truth (the
#: truth MVOR's annotation gives), within 0.1 cm of the minimum against joint centres.
REFINE_LAMBDAS = (0.5, 0.25)
#: EnergyConfig fields over the detector's reading of its score maps: the distance
#: transform's reach in image pixels, the visibility depth term, missing depth at 5 cm.
REFINE_ENERGY = dict(dt_reach_px=40.0, depth_mode="visibility", depth_missing_m=0.05)
#: the first stage's re-association across views (AssociationSettings fields; enabled False
#: = the cube-only schedule): up to 16 hypotheses per free joint from the views' score-map
#: peaks, lifted with depth and triangulated, within the part lengths from the neck (radius
#: 1.0 x, chosen on the fit and val rigs: docs/refine.md).
REFINE_ASSOCIATION = dict(
    enabled=True,
    hypotheses=16,
    peaks=8,
    min_score=0.3,
    radius_factor=1.0,
    triangulate=True,
    max_ray_gap_mm=150.0,
    nms_mm=80.0,
)
#: the paper's energy, as EnergyConfig fields (a diagnostic column of Table 2).
PAPER_ENERGY = dict(
    dt_reach_px=0.0,
    depth_mode="symmetric",
    depth_missing_m=0.3,
    occlusion_m=0.0,
    joint_depth_mm=0.0,
    tau_m=0.3,
)


def energy_settings(**values):
    """A ConfigDict of the EnergyConfig fields one may set (None: the default), with
    ``values`` set; command lines can then override any of them."""
    import ml_collections

    ph = ml_collections.config_dict.placeholder
    c = ml_collections.ConfigDict(
        dict(
            dt_reach_px=ph(float),
            depth_mode=ph(str),
            tau_m=ph(float),
            free_cap_m=ph(float),
            depth_missing_m=ph(float),
            occlusion_m=ph(float),
            joint_depth_mm=ph(float),
        )
    )
    for k, v in values.items():
        c[k] = v
    return c


def association_config(**values):
    """A ConfigDict of the association settings (``REFINE_ASSOCIATION`` with ``values``);
    :func:`mvpose_jax.multiview.associate.from_config` turns it into the library's value."""
    import ml_collections

    return ml_collections.ConfigDict(dict(REFINE_ASSOCIATION, **values))
