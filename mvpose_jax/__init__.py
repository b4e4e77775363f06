"""mvpose_jax: multi-person multi-view RGB-D 3D human pose estimation in operating rooms, in JAX.

The method of Kadkhodamohammadi et al., "A Multi-view RGB-D Approach for Human Pose
Estimation in Operating Rooms" (WACV 2017), as a library:

- :mod:`mvpose_jax.ops` — reusable jitted kernels (jax and numpy only).
- :mod:`mvpose_jax.skeleton`, :mod:`mvpose_jax.geometry` — the 10-joint skeleton; cameras
  and rigs.
- :mod:`mvpose_jax.data` — frames, the MVOR reader and writer, the synthetic operating room.
- :mod:`mvpose_jax.detector` — the RGB-D part detector (Flax NNX ResNet).
- :mod:`mvpose_jax.pictorial` — single-view 3D pictorial structures.
- :mod:`mvpose_jax.prior` — the auto-context random-forest prior.
- :mod:`mvpose_jax.multiview` — cross-view fusion and the multi-view refinement.
- :mod:`mvpose_jax.pipeline` — the stages composed, the resumable runner and result files.
- :mod:`mvpose_jax.evaluate`, :mod:`mvpose_jax.viz` — the evaluation protocols; figures.

Subpackages are imported on use (``from mvpose_jax import ops``), so importing the package
itself loads nothing heavy.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
