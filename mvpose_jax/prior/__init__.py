"""The random-forest operating-room prior (paper Section 3.2): features, labels, forests.

Host-side (NumPy + scikit-learn); nothing here is jitted. The skeleton sources
(:mod:`~mvpose_jax.prior.sources`) also run the detector and the single-view pictorial
stage (``PictorialSource``).
"""

from mvpose_jax.prior.features import (
    CONTEXT_FEATURE,
    FEATURE_NAMES,
    FEATURE_VERSION,
    JOINT_PAIRS,
    NUM_FEATURES,
    feature_layout,
    flip_features,
    flip_skeletons,
    skeleton_features,
)
from mvpose_jax.prior.forest import TRUSTED_TYPES, AutoContextForest
from mvpose_jax.prior.labels import LABEL_JOINTS, label_skeletons

__all__ = [
    "AutoContextForest",
    "CONTEXT_FEATURE",
    "FEATURE_NAMES",
    "FEATURE_VERSION",
    "JOINT_PAIRS",
    "LABEL_JOINTS",
    "NUM_FEATURES",
    "TRUSTED_TYPES",
    "feature_layout",
    "flip_features",
    "flip_skeletons",
    "label_skeletons",
    "skeleton_features",
]
