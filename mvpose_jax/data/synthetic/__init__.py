"""A synthetic operating room: multi-person multi-view RGB-D scenes rendered in JAX.

Entry points: :func:`generate_dataset` (and ``python -m mvpose_jax.data.synthetic
generate``), :func:`render_mvor` (``render-mvor``), the renderer :func:`render.cast`, the
scene sampler :func:`scene.sample_scene`, the body builder :func:`body.build_body`; the
settings :func:`config.get_config`. Modules: docs/synthetic.md.
"""

from mvpose_jax.data.synthetic.body import build_body, fill_missing_joints
from mvpose_jax.data.synthetic.generate import (
    EXTRA_POINTS,
    annotate_frame,
    dataset_rig,
    generate_dataset,
    render_scene,
    synth_frame,
)
from mvpose_jax.data.synthetic.primitives import Primitives, Room, Scene
from mvpose_jax.data.synthetic.render import cast
from mvpose_jax.data.synthetic.scene import sample_scene

__all__ = [
    "EXTRA_POINTS",
    "Primitives",
    "Room",
    "Scene",
    "annotate_frame",
    "build_body",
    "cast",
    "dataset_rig",
    "fill_missing_joints",
    "generate_dataset",
    "render_scene",
    "sample_scene",
    "synth_frame",
]
