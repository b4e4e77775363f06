"""Multi-view stages: cross-view fusion of skeletons and the exact multi-view RGB-D refinement.

- :mod:`~mvpose_jax.multiview.fuse`: greedy cross-view merging with side-label voting.
- :mod:`~mvpose_jax.multiview.energy`: the refinement's energy (paper Eq. 2).
- :mod:`~mvpose_jax.multiview.refine`: its exact coarse-to-fine minimisation over label cubes.
- :mod:`~mvpose_jax.multiview.associate`: the first stage's extra labels, 3D hypotheses from
  every view's score-map peaks (re-association across views).
- :mod:`~mvpose_jax.multiview.refine_reference`, :mod:`~mvpose_jax.multiview.refine_toy`:
  a NumPy reference of the refinement and a small analytic scene, for tests and benchmarks.
"""

from mvpose_jax.multiview.associate import AssociationSettings
from mvpose_jax.multiview.energy import (
    DEFAULT_ENERGY_CONFIG,
    DEFAULT_PART_LENGTHS_MM,
    EnergyConfig,
    PreparedMaps,
    energy_terms,
    mean_part_lengths,
    prepare_maps,
)
from mvpose_jax.multiview.fuse import FusedSkeleton, FuseStats, fuse_with_stats
from mvpose_jax.multiview.refine import (
    DEFAULT_SETTINGS,
    FIXED_JOINTS,
    PAPER_LAMBDAS,
    PAPER_SCHEDULE,
    RefineResult,
    RefineSettings,
    refine_batch,
    refine_grid,
    refine_prepared,
)

# ``energy``, ``fuse`` and ``refine`` (the functions) stay in their modules: the names are
# the submodules'.
__all__ = [
    "AssociationSettings",
    "DEFAULT_ENERGY_CONFIG",
    "DEFAULT_SETTINGS",
    "DEFAULT_PART_LENGTHS_MM",
    "FIXED_JOINTS",
    "PAPER_LAMBDAS",
    "PAPER_SCHEDULE",
    "EnergyConfig",
    "FuseStats",
    "FusedSkeleton",
    "PreparedMaps",
    "RefineResult",
    "RefineSettings",
    "energy_terms",
    "fuse_with_stats",
    "mean_part_lengths",
    "prepare_maps",
    "refine_batch",
    "refine_grid",
    "refine_prepared",
]
