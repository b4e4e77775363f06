"""Single-view 3D pictorial structures (Deep3DPS): mixtures of parts, 3D pairwise terms,
exact max-product over a top-K candidate state space, multi-person decoding, structured SVM.

Typical use::

    params, _ = pictorial.load_params("mvpose_jax/assets/pictorial_rgbd")
    skel = pictorial.detect(params, scores, depth, camera)          # one view
    skels = pictorial.detect_views(params, scores_v, depth_v, rig)   # vmapped over views
"""

from mvpose_jax.pictorial.candidates import Candidates, extract_candidates
from mvpose_jax.pictorial.config import PSConfig
from mvpose_jax.pictorial.inference import (
    Skeletons2D,
    decode,
    detect,
    detect_views,
    to_coco_results,
)
from mvpose_jax.pictorial.model import (
    PSParams,
    argmax_params,
    configuration_score,
    init_params,
    load_params,
    potentials,
    save_params,
)

__all__ = [
    "Candidates",
    "PSConfig",
    "PSParams",
    "Skeletons2D",
    "argmax_params",
    "configuration_score",
    "decode",
    "detect",
    "detect_views",
    "extract_candidates",
    "init_params",
    "load_params",
    "potentials",
    "save_params",
    "to_coco_results",
]
