"""Inputs of the cube-only refinement's golden results (``data/refine_cube_golden.npz``).

The golden file holds what the refinement gave on these inputs before the association stage
existed; ``test_associate.py`` checks that with ``association=None`` the solver still gives
exactly those joints and energies.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mvpose_jax.multiview import refine as R
from mvpose_jax.multiview import refine_toy as toy
from mvpose_jax.skeleton import HEAD, LWRI, NECK, RHIP

VISIBILITY = dict(dt_reach_px=40.0, depth_mode="visibility", depth_missing_m=0.05)


def golden_inputs() -> dict:
    """name → (joints (4, J, 3), valid (4, J), maps, rig, λ, part lengths, schedule, config)."""
    sc = toy.make_toy_scene(2, seed=5, width=320, height=240, stride=8)
    mu = R.mean_part_lengths(sc.people)
    rng = np.random.default_rng(11)
    gt = sc.people[np.arange(4) % 2]
    x = gt + rng.normal(0, 120.0, gt.shape)
    x[:, [HEAD, NECK]] = gt[:, [HEAD, NECK]]
    x[1, LWRI] += (700.0, 0.0, 0.0)  # a gross joint
    valid = np.ones(x.shape[:2], bool)
    valid[2, RHIP] = False  # a missing joint
    x = x.astype(np.float32)
    out = {}
    for name, cfg, sched, lam in (
        ("paper", R.EnergyConfig(), ((3, 500.0), (5, 100.0)), (2.0, 0.5)),
        (
            "configured",
            dataclasses.replace(R.EnergyConfig(), **VISIBILITY),
            ((3, 150.0), (5, 60.0), (7, 20.0)),
            (0.5, 0.25),
        ),
    ):
        maps = R.prepare_maps(sc.scores, sc.depth, cfg)
        out[name] = (x, valid, maps, sc.rig, lam, mu, sched, cfg)
    return out
