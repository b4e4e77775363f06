"""Data: frames and annotations, the MVOR reader and writer, the synthetic operating room.

- :mod:`~mvpose_jax.data.types`: frames, 2D / 3D annotations, skeletons (host-side).
- :mod:`~mvpose_jax.data.mvor`: MVOR-layout JSON + PNG reading and writing.
- :mod:`~mvpose_jax.data.surface`: 3D joints re-annotated on the depth surface.
- :mod:`~mvpose_jax.data.importer`, :mod:`~mvpose_jax.data.camera_file`: one's own recordings.
- :mod:`~mvpose_jax.data.synthetic`: the synthetic operating-room generator and renderer.
"""

from mvpose_jax.data.types import (
    ImageInfo,
    MultiViewFrame,
    Person2D,
    Person3D,
    Skeleton3D,
    depth_file_name,
    stack_persons3d,
)

__all__ = [
    "ImageInfo",
    "MultiViewFrame",
    "Person2D",
    "Person3D",
    "Skeleton3D",
    "depth_file_name",
    "stack_persons3d",
]
