"""The state space of inference: top-K local maxima of each part's score map, with depth."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from mvpose_jax import geometry
from mvpose_jax.ops.median import _float_keys, _from_float_keys
from mvpose_jax.pictorial.config import PSConfig
from mvpose_jax.skeleton import PARENTS


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Candidates:
    """Per part candidate locations (J parts, K candidates).

    Attributes:
      uv: (J, K, 2) pixels of the original image (u = column, v = row).
      score: (J, K) detector score in [0, 1].
      depth: (J, K) mm, 0 where no depth was found.
      xyz: (J, K, 3) camera-frame mm (zeros where no depth).
      valid: (J, K) bool, the candidate is a state of the model.
      depth_valid: (J, K) bool.
    """

    uv: jax.Array
    score: jax.Array
    depth: jax.Array
    xyz: jax.Array
    valid: jax.Array
    depth_valid: jax.Array


def _window_offsets(size: int, step: int) -> np.ndarray:
    r = np.arange(-(size // 2), size // 2 + 1, step)
    dv, du = np.meshgrid(r, r, indexing="ij")
    return np.stack([du.ravel(), dv.ravel()], -1).astype(np.int32)


def _bitonic_sort(x: jax.Array) -> jax.Array:
    """Ascending sort along axis 0, whose length is a power of two (a bitonic network).

    Each of the log2(n) (log2(n) + 1) / 2 layers is one elementwise min / max over the
    whole array (a reshape pairs the wires), so the trailing axes are the vectorised ones.
    """
    n, rest = x.shape[0], x.shape[1:]
    size = 2
    while size <= n:
        # Merge sorted halves: each wire against its mirror in the block, then half-cleaners.
        y = x.reshape((n // size, size) + rest)
        a, b = y[:, : size // 2], jnp.flip(y[:, size // 2 :], 1)
        lo, hi = jnp.minimum(a, b), jnp.maximum(a, b)
        x = jnp.concatenate([lo, jnp.flip(hi, 1)], 1).reshape(x.shape)
        d = size // 4
        while d >= 1:
            y = x.reshape((n // (2 * d), 2, d) + rest)
            lo, hi = jnp.minimum(y[:, 0], y[:, 1]), jnp.maximum(y[:, 0], y[:, 1])
            x = jnp.stack([lo, hi], 1).reshape(x.shape)
            d //= 2
        size *= 2
    return x


def masked_median(values: jax.Array, axis: int = -1) -> tuple[jax.Array, jax.Array]:
    """Median over ``axis`` of the entries > 0 (mean of the two middle ones).

    The entries are sorted by a bitonic network on integer keys (missing entries, and the
    padding to a power of two, as the largest key, hence last), with the window axis
    leading so that every layer is one vectorised min / max over all windows; the median
    is read off at ranks ``(n - 1) // 2`` and ``n // 2`` with one masked sum (no gather).
    Integer readings of up to 16 bits (depth in mm, uint16) are their own uint16 keys;
    anything else is converted to float32 and keyed by its order-preserving int32 bit
    pattern (exact for every non-NaN value). The network costs the same on any data, where
    ``lax.top_k`` on CPU takes up to 5x longer on noisy depth than on flat depth.

    Args:
      values: (..., n, ...) window values (any real dtype); entries <= 0 are missing.
      axis: the window axis.

    Returns:
      (median, any_valid) without ``axis``, float32 and bool; median is 0 where no entry
      is > 0.
    """
    values = jnp.moveaxis(values, axis, 0)
    size, rest = values.shape[0], values.shape[1:]
    # One flat minor axis of all windows: the network's layers vectorise along it (with a
    # short minor axis, e.g. (K,) of a (J, K) grid, they run several times slower).
    values = values.reshape(size, -1)
    valid = values > 0
    small_int = jnp.issubdtype(values.dtype, jnp.integer) and values.dtype.itemsize <= 2
    if small_int:
        # Readings in [1, 65535] are their own uint16 keys (twice the lanes of int32). A
        # reading of 65535 ties with the sentinel, and either gives the same value.
        keys = jnp.where(valid, values, 0).astype(jnp.uint16)
    else:
        keys = _float_keys(values.astype(jnp.float32))
    last = jnp.iinfo(keys.dtype).max  # at or above every key of a reading
    wires = 1 << max(size - 1, 0).bit_length()
    keys = jnp.where(valid, keys, last)
    keys = jnp.concatenate([keys, jnp.full((wires - size,) + keys.shape[1:], last, keys.dtype)])
    low = _bitonic_sort(keys)[: size // 2 + 1]
    smallest = low.astype(jnp.float32) if small_int else _from_float_keys(low)
    n = jnp.sum(valid.astype(jnp.int32), axis=0)
    rank = jnp.arange(size // 2 + 1, dtype=jnp.int32).reshape((-1,) + (1,) * n.ndim)
    # One sum gives a + b exactly: every other term is zero (where, so that the keys of
    # missing entries, NaN as floats, never enter the sum).
    pair = jnp.where(rank == (n - 1) // 2, smallest, 0.0) + jnp.where(rank == n // 2, smallest, 0.0)
    med = jnp.where(n > 0, 0.5 * jnp.sum(pair, axis=0), 0.0)
    return med.reshape(rest), (n > 0).reshape(rest)


def depth_at(depth: jax.Array, uv: jax.Array, config: PSConfig) -> jax.Array:
    """Depth (mm, 0 = none) at pixels ``uv`` of ``depth``, as documented above.

    The windows are tried in order (the ``median_size`` one, then the sparse ``search_size``
    one) in a ``lax.while_loop`` that stops as soon as every point has a reading, so the
    fallback costs nothing when it is not needed. The loop is also what keeps XLA from
    fusing the computation of ``uv`` into the window gather, which would recompute it
    once per window pixel. The readings are gathered window-major, with all points on one
    flat axis (the layout of the median's sorting network), and keep their dtype.

    Args:
      depth: (H, W) mm (any real dtype, e.g. uint16), 0 where the sensor gave no reading.
      uv: (..., 2) pixels (u = column, v = row).
      config: ``median_size``, ``search_size`` and ``search_step``.

    Returns:
      (...) float32 depth, 0 where neither window has a reading.
    """
    h, w = depth.shape
    points = uv.shape[:-1]
    pix = jnp.round(uv).astype(jnp.int32).reshape(-1, 2)  # all points on one flat axis
    near = _window_offsets(config.median_size, 1)
    far = _window_offsets(config.search_size, config.search_step)
    size = max(len(near), len(far))
    # Pad the smaller window with offsets that land outside any image (missing readings).
    outside = np.int32(-4 * (h + w + 1))
    pad = lambda o: np.concatenate([o, np.full((size - len(o), 2), outside, np.int32)])
    windows = jnp.asarray(np.stack([pad(near), pad(far)]))  # (2, size, 2)

    def body(state):
        i, z, found = state
        q = windows[i][:, None, :] + pix[None]  # (size, P, 2)
        inside = geometry.in_image_bounds(q[..., 0], q[..., 1], w, h)
        vals = depth[jnp.clip(q[..., 1], 0, h - 1), jnp.clip(q[..., 0], 0, w - 1)]
        med, ok = masked_median(jnp.where(inside, vals, jnp.zeros((), vals.dtype)), axis=0)
        return i + 1, jnp.where(found, z, med), found | ok

    def cond(state):
        i, _, found = state
        return (i < 2) & ~jnp.all(found)

    init = (jnp.int32(0), jnp.zeros(pix.shape[:-1], jnp.float32), jnp.zeros(pix.shape[:-1], bool))
    return jax.lax.while_loop(cond, body, init)[1].reshape(points)


def cell_to_pixel(cell: jax.Array, config: PSConfig) -> jax.Array:
    """Score-map cell coordinates (..., 2) as (c, r) → original-image pixels (..., 2) (u, v)."""
    return (config.stride * cell + config.offset) / config.input_scale


def pixel_to_cell(uv: jax.Array, config: PSConfig) -> jax.Array:
    """Inverse of :func:`cell_to_pixel`."""
    return (uv * config.input_scale - config.offset) / config.stride


def _subcell(scores: jax.Array, r: jax.Array, c: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Parabola-vertex offsets (in cells, |.| <= 0.5) of the maps at (r, c), per part."""
    _, h, w = scores.shape
    j = jnp.arange(scores.shape[0])[:, None]

    def at(rr, cc):
        return scores[j, jnp.clip(rr, 0, h - 1), jnp.clip(cc, 0, w - 1)]

    s0 = at(r, c)

    def vertex(sm, sp, has_m, has_p):
        den = sm - 2 * s0 + sp
        off = jnp.where(den < -1e-8, 0.5 * (sm - sp) / jnp.where(den < -1e-8, den, -1.0), 0.0)
        return jnp.where(has_m & has_p, jnp.clip(off, -0.5, 0.5), 0.0)

    dc = vertex(at(r, c - 1), at(r, c + 1), c > 0, c < w - 1)
    dr = vertex(at(r - 1, c), at(r + 1, c), r > 0, r < h - 1)
    return dc, dr


def _max3(x: jax.Array, axis: int) -> jax.Array:
    """Max of every entry and its two neighbours along ``axis`` (edges: the existing ones)."""
    n = x.shape[axis]
    lo = lambda a, i, j: jax.lax.slice_in_dim(a, i, j, axis=axis)
    if n == 1:
        return x
    pair = jnp.maximum(lo(x, 0, n - 1), lo(x, 1, n))  # max(x[i], x[i + 1]), n - 1 entries
    right = jnp.concatenate([pair, lo(x, n - 1, n)], axis=axis)  # max(x[i], x[i + 1])
    return jnp.concatenate(
        [lo(right, 0, 1), jnp.maximum(lo(right, 0, n - 1), lo(right, 1, n))], axis=axis
    )


def local_peaks(scores: jax.Array) -> jax.Array:
    """Scores at 3x3 local maxima (ties included), -1 elsewhere.

    A cell is a local maximum when it is >= its (up to) 8 neighbours, i.e. equal to the 3x3
    max-pool of the map (cells outside the map do not count). The pool is separable (rows,
    then columns) and built from shifted slices, which XLA:CPU fuses; ``reduce_window`` is
    several times slower there.

    Args:
      scores: (J, h, w) float32.

    Returns:
      (J, h, w) float32.
    """
    pooled = _max3(_max3(scores, 2), 1)
    return jnp.where(scores >= pooled, scores, -1.0)


def top_k_chunked(x: jax.Array, k: int, chunk: int = 16) -> tuple[jax.Array, jax.Array]:
    """``lax.top_k(x, k)`` over the last axis of (R, n), exactly, via chunk maxima.

    The flat axis is cut into contiguous chunks; the ``k`` best chunks by their maximum
    (ties: the earlier chunk, as ``top_k`` does) hold all of the ``k`` best entries, since
    every chunk ranked before an entry's own chunk holds a distinct entry ranked before
    it. One small ``top_k`` over the chunk maxima and one over the ``k * chunk`` entries of
    the chosen chunks (kept in index order, so that ties still go to the lower index)
    replace the ``top_k`` over all n entries.
    """
    r, n = x.shape
    num = -(-n // chunk)
    if num <= k:
        return jax.lax.top_k(x, k)
    if num * chunk > n:  # pad with -inf after the last entry: ranked after every entry
        x = jnp.concatenate([x, jnp.full((r, num * chunk - n), -jnp.inf, x.dtype)], axis=1)
    best = jnp.max(x.reshape(r, num, chunk), axis=2)
    _, which = jax.lax.top_k(best, k)
    which = jnp.sort(which, axis=1)
    cells = (which[:, :, None] * chunk + jnp.arange(chunk, dtype=which.dtype)).reshape(r, -1)
    vals, pick = jax.lax.top_k(jnp.take_along_axis(x, cells, axis=1), k)
    return vals, jnp.take_along_axis(cells, pick, axis=1)


def extract_candidates(
    scores: jax.Array, depth: jax.Array, camera: geometry.Camera, config: PSConfig
) -> Candidates:
    """Top-K local maxima of every part's map, their pixels, depth and 3D points.

    Args:
      scores: (J, h, w) float32 detector scores in [0, 1].
      depth: (H, W) depth, mm, 0 where the sensor gave no reading.
      camera: the view's camera (intrinsics used for back-projection).
      config: state-space settings.

    Returns:
      :class:`Candidates` with K = min(config.num_candidates, h * w).
    """
    nj, h, w = scores.shape
    k = min(config.num_candidates, h * w)
    scores = scores.astype(jnp.float32)
    peak = local_peaks(scores)
    vals, idx = top_k_chunked(peak.reshape(nj, h * w), k)
    r, c = idx // w, idx % w
    rank = jnp.arange(k)[None, :]
    valid = (vals >= 0) & ((vals >= config.min_score) | (rank < config.min_keep))
    if config.subcell:
        dc, dr = _subcell(scores, r, c)
    else:
        dc = dr = jnp.zeros_like(vals)
    cell = jnp.stack([c + dc, r + dr], -1).astype(jnp.float32)
    uv = cell_to_pixel(cell, config)
    z = depth_at(depth, uv, config)
    xyz = geometry.backproject(camera, uv, z)
    dvalid = z > 0
    xyz = jnp.where(dvalid[..., None], xyz, 0.0)
    return Candidates(uv, jnp.maximum(vals, 0.0), z, xyz, valid, dvalid)


def points_as_candidates(
    scores: jax.Array,
    depth: jax.Array,
    camera: geometry.Camera,
    uv: jax.Array,
    present: jax.Array,
    config: PSConfig,
) -> Candidates:
    """Candidates at given pixels (e.g. ground-truth joints), one per part.

    Args:
      scores: (J, h, w) score maps; the score at a point is bilinear in cell coordinates.
      depth: (H, W) mm.
      uv: (J, 2) original-image pixels.
      present: (J,) bool, the point exists.

    Returns:
      :class:`Candidates` with K = 1.
    """
    nj, h, w = scores.shape
    cell = pixel_to_cell(uv, config)
    x = jnp.clip(cell[:, 0], 0, w - 1)
    y = jnp.clip(cell[:, 1], 0, h - 1)
    x0 = jnp.clip(jnp.floor(x).astype(jnp.int32), 0, max(w - 2, 0))
    y0 = jnp.clip(jnp.floor(y).astype(jnp.int32), 0, max(h - 2, 0))
    x1 = jnp.minimum(x0 + 1, w - 1)
    y1 = jnp.minimum(y0 + 1, h - 1)
    fx, fy = x - x0, y - y0
    j = jnp.arange(nj)
    s = (1 - fy) * ((1 - fx) * scores[j, y0, x0] + fx * scores[j, y0, x1]) + fy * (
        (1 - fx) * scores[j, y1, x0] + fx * scores[j, y1, x1]
    )
    z = depth_at(depth, uv, config)
    dvalid = (z > 0) & present
    xyz = jnp.where(dvalid[:, None], geometry.backproject(camera, uv, z), 0.0)
    return Candidates(
        uv[:, None],
        s[:, None].astype(jnp.float32),
        jnp.where(dvalid, z, 0.0)[:, None],
        xyz[:, None],
        present[:, None],
        dvalid[:, None],
    )


def concat_candidates(a: Candidates, b: Candidates) -> Candidates:
    """Candidates of ``a`` followed by those of ``b`` along the K axis."""
    return jax.tree.map(lambda x, y: jnp.concatenate([x, y], axis=1), a, b)


def with_virtual(cand: Candidates, anchors: jax.Array, config: PSConfig) -> Candidates:
    """``cand`` followed by ``config.virtual_candidates`` virtual candidates per part.

    A virtual candidate of part c stands for a joint the detector does not see (occluded,
    or outside the image): virtual candidate i of c lies at its parent's candidate i moved
    by c's mean mixture anchor (the typical offset from the parent), with detector score
    ``config.virtual_score`` and no depth (so an edge to it takes the missing-depth
    feature). It is a state wherever that parent candidate is. The root has none (their
    slots are masked). With ``virtual_candidates`` = 0, ``cand`` itself.

    Args:
      cand: (J, K) candidates.
      anchors: (J, m, 2) mixture anchors of the parameters (pixels, child minus parent).
      config: ``virtual_candidates`` (<= K) and ``virtual_score``.

    Returns:
      :class:`Candidates` with K + ``virtual_candidates`` slots.
    """
    nv = int(config.virtual_candidates)
    if nv == 0:
        return cand
    nj, k = cand.score.shape
    if nv > k:
        raise ValueError(
            f"with_virtual: virtual_candidates ({nv}) must be <= the candidates per part ({k})"
        )
    parents = np.asarray(PARENTS)
    has_parent = jnp.asarray(parents >= 0)[:, None]  # (J, 1)
    par = np.where(parents >= 0, parents, 0)
    shift = jnp.mean(anchors.astype(jnp.float32), axis=1)  # (J, 2)
    uv = cand.uv[par, :nv] + shift[:, None, :]
    valid = cand.valid[par, :nv] & has_parent
    virtual = Candidates(
        jnp.where(valid[..., None], uv, 0.0),
        jnp.full((nj, nv), config.virtual_score, jnp.float32),
        jnp.zeros((nj, nv), jnp.float32),
        jnp.zeros((nj, nv, 3), jnp.float32),
        valid,
        jnp.zeros((nj, nv), bool),
    )
    return concat_candidates(cand, virtual)
