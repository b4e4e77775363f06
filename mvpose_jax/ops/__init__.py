"""Reusable jitted kernels; this package imports only jax, numpy and the standard library.

- :mod:`~mvpose_jax.ops.tree`: exact tree max-product / min-sum with backtracking.
- :mod:`~mvpose_jax.ops.sampling`: bilinear / nearest sampling with validity masks.
- :mod:`~mvpose_jax.ops.dt`: generalized (quadratic) distance transforms, 1-D and 2-D.
- :mod:`~mvpose_jax.ops.label_cube`: cube label offsets and vectorised label evaluation.
- :mod:`~mvpose_jax.ops.lattice`: exact tree min-sum over cube labels with pair costs that
  depend on label differences (min-plus correlation messages), batched.
- :mod:`~mvpose_jax.ops.median`: masked median filter for depth images.
- :mod:`~mvpose_jax.ops.nms`: greedy non-maximum suppression, exact and vectorised.
"""

from mvpose_jax.ops._tracing import trace_counts
from mvpose_jax.ops.dt import DENSE_MAX_LENGTH, distance_transform_1d, distance_transform_2d
from mvpose_jax.ops.label_cube import cube_offsets, evaluate_labels
from mvpose_jax.ops.lattice import (
    LatticeForest,
    lattice_dense_tables,
    lattice_forest,
    lattice_min_convolution,
    lattice_tree_min_sum,
)
from mvpose_jax.ops.median import masked_median_filter
from mvpose_jax.ops.nms import greedy_suppression
from mvpose_jax.ops.sampling import bilinear_sample, nearest_sample
from mvpose_jax.ops.tree import (
    TreeMaxProduct,
    TreeStructure,
    configuration_score,
    tree_backtrack,
    tree_max_product,
    tree_max_product_fn,
    tree_min_sum,
    tree_structure,
)

__all__ = [
    "cube_offsets",
    "evaluate_labels",
    "LatticeForest",
    "lattice_dense_tables",
    "lattice_forest",
    "lattice_min_convolution",
    "lattice_tree_min_sum",
    "greedy_suppression",
    "masked_median_filter",
    "DENSE_MAX_LENGTH",
    "distance_transform_1d",
    "distance_transform_2d",
    "bilinear_sample",
    "nearest_sample",
    "TreeMaxProduct",
    "TreeStructure",
    "configuration_score",
    "trace_counts",
    "tree_backtrack",
    "tree_max_product",
    "tree_max_product_fn",
    "tree_min_sum",
    "tree_structure",
]
