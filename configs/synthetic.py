"""Synthetic operating-room data: scene sampler, renderer and Kinect-like sensor model.

    python -m mvpose_jax.data.synthetic generate --out data/synth --frames 200 --seed 0 --days 2
    python -m mvpose_jax.data.synthetic generate --out /tmp/s --frames 4 \
        --config configs/synthetic.py:smoke --config.sensor.depth.noise=False

The settings are the library's own (:func:`mvpose_jax.data.synthetic.config.get_config`,
also the command line's default); ``get_config("smoke")`` shrinks images to 160 x 120 and
the scene to little equipment, for tests and CI.
"""

from __future__ import annotations

from mvpose_jax.data.synthetic.config import get_config

__all__ = ["get_config"]
