"""Finer score maps from the location-refinement head: every cell's score moved to where
its offsets point.

The part maps are on stride-8 cells, and 3x3 local maxima on them cannot hold two joints of
one part less than two cells apart (two people's wrists side by side, a wrist over the
other), so one of them gets no candidate. The location-refinement head gives each cell the
offset from its centre to the joint it fires for. :func:`vote_maps` splats every cell's
score at that point onto a grid ``up`` times finer, by a max of Gaussian bumps of width
``sigma``: a point the best voter reaches gets that voter's score, so the maps stay scores
in [0, 1] (the pictorial model's log-odds apply unchanged), and two joints one cell apart
come out as two maxima. :func:`upsample_fields` puts the limb fields on the same grid and
:func:`fine_config` gives the pictorial geometry of it.

``experiments/locref_candidates.py`` measures what the finer maps give on the validation
rigs (docs/pictorial.md, "Candidates from the location-refinement head").
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from mvpose_jax.detector.inputs import CELL_OFFSET, OUTPUT_STRIDE
from mvpose_jax.detector.targets import LOCREF_STDEV

__all__ = ["fine_config", "predict_locref", "upsample_fields", "vote_maps"]


@functools.partial(jax.jit, static_argnames=("up", "sigma", "reach"))
def _vote_maps(scores, offsets, *, up: int, sigma: float, reach: int):
    j, h, w = scores.shape
    fine = OUTPUT_STRIDE / up
    yf = jnp.arange(up * h, dtype=jnp.float32) * fine + CELL_OFFSET
    xf = jnp.arange(up * w, dtype=jnp.float32) * fine + CELL_OFFSET
    off = jnp.transpose(offsets, (2, 3, 0, 1))  # (J, 2, h, w)
    pad = ((0, 0),) * 2 + ((reach, reach),) * 2
    sp = jnp.pad(scores[:, None], pad)[:, 0]
    op = jnp.pad(off, pad)
    ci = jnp.arange(up * h) // up  # the coarse cell of every fine row / column
    ck = jnp.arange(up * w) // up
    best = jnp.zeros((j, up * h, up * w), jnp.float32)
    for dr in range(-reach, reach + 1):
        for dc in range(-reach, reach + 1):
            rr, cc = ci + dr + reach, ck + dc + reach
            s = sp[:, rr][:, :, cc]  # (J, H, W): the voter's score
            o = op[:, :, rr][:, :, :, cc]  # (J, 2, H, W): its offset
            vx = ((ck + dc) * OUTPUT_STRIDE + CELL_OFFSET)[None, None, :] + o[:, 0]
            vy = ((ci + dr) * OUTPUT_STRIDE + CELL_OFFSET)[None, :, None] + o[:, 1]
            d2 = (vx - xf[None, None, :]) ** 2 + (vy - yf[None, :, None]) ** 2
            best = jnp.maximum(best, s * jnp.exp(d2 * (-0.5 / (sigma * sigma))))
    return best


def vote_maps(scores, offsets, *, up: int = 2, sigma: float = 3.0, reach: int = 2) -> jax.Array:
    """(J, up * h, up * w) maps: the max over the cells within ``reach`` cells of each fine
    point of ``score * exp(-d^2 / (2 sigma^2))``, d the distance from the point to where the
    cell's offset points.

    Args:
      scores: (J, h, w) part scores in [0, 1] on the detector's stride-8 cells.
      offsets: (h, w, J, 2) (du, dv) from each cell centre to its joint, network-input
        pixels (:func:`predict_locref`).
      up: the fine grid's cells per coarse cell along each axis (its stride is 8 / up; its
        cell (r, c) is centred at ``(8 / up) * (c, r) + CELL_OFFSET``).
      sigma: bump width, network-input pixels; reach: voters considered, in coarse cells.

    Raises:
      ValueError: for shapes that do not match or a bad ``up`` / ``sigma`` / ``reach``.
    """
    if np.ndim(scores) != 3 or np.shape(offsets) != (*np.shape(scores)[1:], np.shape(scores)[0], 2):
        raise ValueError(
            f"vote_maps: scores must be (J, h, w) and offsets (h, w, J, 2), got "
            f"{np.shape(scores)} and {np.shape(offsets)}"
        )
    if int(up) < 1 or OUTPUT_STRIDE % int(up) or not sigma > 0 or int(reach) < 0:
        raise ValueError(
            f"vote_maps: up must divide {OUTPUT_STRIDE}, sigma > 0, reach >= 0; got up={up}, "
            f"sigma={sigma}, reach={reach}"
        )
    return _vote_maps(
        jnp.asarray(scores, jnp.float32),
        jnp.asarray(offsets, jnp.float32),
        up=int(up),
        sigma=float(sigma),
        reach=int(reach),
    )


def upsample_fields(fields: np.ndarray, up: int) -> np.ndarray:
    """Limb fields (E, 2, h, w) on the fine grid of :func:`vote_maps`: linear along rows and
    columns (fine index i reads coarse position i / up; past the last cell, the last one)."""
    fields = np.asarray(fields, np.float32)
    if fields.ndim != 4 or fields.shape[1] != 2:
        raise ValueError(f"upsample_fields: fields must be (E, 2, h, w), got {fields.shape}")
    _, _, h, w = fields.shape

    def axis(n):
        x = np.arange(up * n) / up
        lo = np.minimum(np.floor(x).astype(int), n - 1)
        return lo, np.minimum(lo + 1, n - 1), (x - lo).astype(np.float32)

    y0, y1, fy = axis(h)
    x0, x1, fx = axis(w)
    rows = fields[:, :, y0] * (1 - fy)[:, None] + fields[:, :, y1] * fy[:, None]
    return rows[..., x0] * (1 - fx) + rows[..., x1] * fx


def fine_config(config, up: int):
    """A :class:`~mvpose_jax.pictorial.PSConfig` reading maps of :func:`vote_maps`."""
    return dataclasses.replace(config, stride=OUTPUT_STRIDE // int(up), offset=CELL_OFFSET)


@functools.partial(jax.jit, static_argnames=("graphdef",))
def _locref(graphdef, states, images):
    return nnx.merge(graphdef, *states)(images)["locref"] * LOCREF_STDEV


def predict_locref(model, images) -> np.ndarray:
    """(B, h, w, J, 2) offsets in network-input pixels of a detector with the
    location-refinement head, on normalised images (B, H, W, C).

    Raises:
      ValueError: the model has no location-refinement head.
    """
    if getattr(model, "locref_head", None) is None:
        raise ValueError("predict_locref: this detector has no location-refinement head")
    graphdef, params, batch_stats = nnx.split(model, nnx.Param, nnx.BatchStat)
    return np.asarray(_locref(graphdef, (params, batch_stats), jnp.asarray(images, jnp.float32)))
