"""The shipped pictorial-structures parameters: trained, and every part's detector score
counts for it (alpha > 0)."""

import pathlib

import numpy as np
import pytest

from mvpose_jax.pictorial import load_params
from mvpose_jax.skeleton import NUM_JOINTS

ASSETS = pathlib.Path(__file__).resolve().parents[2] / "mvpose_jax" / "assets"
SHIPPED = sorted(p.name for p in ASSETS.glob("pictorial_*") if (p / "params.npz").exists())


def test_the_pictorial_parameters_are_shipped():
    assert "pictorial_rgbd" in SHIPPED and "pictorial_2dps_rgbd" in SHIPPED, SHIPPED


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_appearance_weights_are_positive(name):
    params, meta = load_params(ASSETS / name)
    alpha = np.asarray(params.alpha)
    assert params.trained and alpha.shape == (NUM_JOINTS,)
    assert np.all(alpha > 0), f"{name}: alpha {np.round(alpha, 3).tolist()}"
    assert meta.get("operating_point", {}).get("threshold") == params.config.threshold
