"""Oracle tests of the building blocks of single-view inference: the peak test, the masked
median, the depth windows, the edge tables, greedy suppression and slot selection."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_pictorial_inference import random_params

from mvpose_jax.pictorial import PSConfig, detect, potentials, reference, toy
from mvpose_jax.pictorial.candidates import (
    depth_at,
    extract_candidates,
    local_peaks,
    masked_median,
    top_k_chunked,
)
from mvpose_jax.pictorial.inference import edge_tables, greedy_nms, part_box_overlap
from mvpose_jax.skeleton import NUM_JOINTS, PARENTS

_median = jax.jit(masked_median)
_peaks = jax.jit(local_peaks)
_depth_at = jax.jit(depth_at, static_argnames="config")
_extract = jax.jit(extract_candidates, static_argnames="config")
_potentials = jax.jit(potentials, static_argnames="config")
_edge_tables = jax.jit(edge_tables, static_argnames="config")
_nms = jax.jit(greedy_nms, static_argnames="thresh")


def _np_masked_median(v):
    ok = v > 0
    return np.array([np.median(r[m]) if m.any() else 0.0 for r, m in zip(v, ok)]), ok.any(-1)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("size", [1, 2, 9, 25, 49])
def test_masked_median_equals_numpy(seed, size):
    rng = np.random.default_rng(seed)
    vals = rng.integers(1, 40, size=(64, size)).astype(np.float32)  # many ties
    vals[rng.uniform(size=vals.shape) < rng.uniform(0, 1, size=(64, 1))] = 0.0
    vals[0] = 0.0  # no reading at all
    vals[1, 1:] = 0.0  # a single reading
    med, ok = jax.device_get(_median(jnp.asarray(vals)))
    want, want_ok = _np_masked_median(vals)
    np.testing.assert_array_equal(ok, want_ok)
    np.testing.assert_array_equal(med, want.astype(np.float32))


@pytest.mark.parametrize("dtype", [np.uint16, np.uint8, np.int16, np.int32, np.float32])
def test_masked_median_integer_and_float_readings_on_a_window_axis(dtype):
    rng = np.random.default_rng(5)
    top = {np.uint16: 65535, np.uint8: 255, np.int16: 32767}.get(dtype, 2**24)
    vals = rng.integers(-10, top, size=(200, 49), endpoint=True).astype(dtype)
    vals[rng.uniform(size=vals.shape) < 0.5] = 0
    vals[3, :] = 0  # no reading
    vals[4, :] = top  # every reading at the largest value
    vals[5, :] = vals[5, 0]  # all equal
    if dtype == np.float32:
        vals[6] = rng.normal(scale=1e-30, size=49).astype(np.float32)  # tiny, both signs
        vals[7, :5] = np.inf
    want, want_ok = _np_masked_median(vals.astype(np.float64))
    med, ok = jax.device_get(jax.jit(masked_median, static_argnums=1)(jnp.asarray(vals.T), 0))
    np.testing.assert_array_equal(ok, want_ok)
    np.testing.assert_array_equal(med, want.astype(np.float32))


def test_masked_median_keeps_leading_axes_and_float_values():
    rng = np.random.default_rng(9)
    vals = rng.uniform(500, 4000, size=(3, 5, 49)).astype(np.float32)
    vals[rng.uniform(size=vals.shape) < 0.4] = 0.0
    med, ok = jax.device_get(_median(jnp.asarray(vals)))
    want, want_ok = _np_masked_median(vals.reshape(-1, 49))
    assert med.shape == (3, 5)
    np.testing.assert_array_equal(ok.ravel(), want_ok)
    np.testing.assert_allclose(med.ravel(), want, rtol=1e-6)


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("shape", [(2, 1, 1), (3, 1, 7), (3, 6, 1), (2, 2, 2), (10, 12, 17)])
def test_local_peaks_equal_max_pool(seed, shape):
    rng = np.random.default_rng(seed)
    s = (rng.integers(0, 4, size=shape) / 4.0).astype(np.float32)  # plateaus and ties
    np.testing.assert_array_equal(np.asarray(_peaks(jnp.asarray(s))), reference.local_peaks(s))
    s = rng.uniform(size=shape).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(_peaks(jnp.asarray(s))), reference.local_peaks(s))


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("windows", [(7, 25, 4), (3, 9, 2), (5, 5, 1), (1, 3, 1)])
def test_depth_at_equals_reference_for_window_sizes(seed, windows):
    """The near and the fallback window may have different sizes (padded internally)."""
    median_size, search_size, search_step = windows
    cfg = PSConfig(median_size=median_size, search_size=search_size, search_step=search_step)
    rng = np.random.default_rng(seed)
    depth = rng.integers(800, 4000, size=(30, 40)).astype(np.uint16)
    depth[rng.uniform(size=depth.shape) < 0.6] = 0
    depth[4:16, 6:20] = 0  # a hole wider than the small windows
    uv = np.concatenate(
        [rng.uniform([-2, -2], [41, 31], size=(40, 2)), [[10.0, 9.0], [0.0, 0.0], [39.0, 29.0]]]
    ).astype(np.float32)
    want = reference.depth_at(depth, uv, cfg)
    got_u16 = np.asarray(_depth_at(jnp.asarray(depth), jnp.asarray(uv), config=cfg))
    got_f32 = np.asarray(_depth_at(jnp.asarray(depth, jnp.float32), jnp.asarray(uv), config=cfg))
    np.testing.assert_array_equal(got_u16, got_f32)
    np.testing.assert_allclose(got_u16, want, rtol=1e-6)
    empty = _depth_at(jnp.zeros((30, 40), jnp.uint16), jnp.asarray(uv), config=cfg)
    np.testing.assert_array_equal(np.asarray(empty), 0.0)


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize(
    "cfg",
    [
        PSConfig(num_types=2, num_candidates=5),
        PSConfig(num_types=3, num_candidates=4, mode="2dps"),
        PSConfig(num_types=1, num_candidates=6, length_anchor=False),
    ],
)
def test_edge_tables_equal_model_potentials(seed, cfg):
    rng = np.random.default_rng(seed)
    cam = toy.toy_camera(80, 64, focal=60.0)
    scores = rng.uniform(size=(NUM_JOINTS, 8, 10)).astype(np.float32) ** 2
    depth = rng.uniform(1500, 3500, size=(64, 80))
    depth[rng.uniform(size=depth.shape) < 0.7] = 0
    cand = _extract(jnp.asarray(scores), jnp.asarray(depth, jnp.float32), cam, config=cfg)
    params = random_params(cfg, rng)
    _, pw, _ = _potentials(params, cand, config=cfg)
    tables = _edge_tables(params, cand, config=cfg)
    for c in range(NUM_JOINTS):
        if PARENTS[c] < 0:
            assert tables[c] is None
            continue
        np.testing.assert_allclose(np.asarray(tables[c]), np.asarray(pw[c]), rtol=1e-5, atol=1e-5)


def _np_greedy(ok, overlap, thresh):
    keep = np.zeros(len(ok), bool)
    for i in range(len(ok)):
        keep[i] = ok[i] and not np.any(keep[:i] & (overlap[i, :i] > thresh))
    return keep


@pytest.mark.parametrize("seed", range(6))
def test_greedy_nms_equals_sequential_loop(seed):
    rng = np.random.default_rng(seed)
    r = 1 if seed == 0 else 24
    uv = rng.uniform(0, 120, size=(r, 4, 2)).astype(np.float32)
    uv[1::3] = uv[0::3][: len(uv[1::3])] + rng.normal(scale=4, size=uv[1::3].shape)  # near copies
    overlap = np.asarray(part_box_overlap(jnp.asarray(uv)[:, None], jnp.asarray(uv)[None], 32.0))
    ok = rng.uniform(size=r) < 0.8
    for o in (ok, np.ones(r, bool), np.zeros(r, bool)):
        got = np.asarray(_nms(None, jnp.asarray(o), jnp.asarray(overlap), thresh=0.3))
        np.testing.assert_array_equal(got, _np_greedy(o, overlap, 0.3))


def test_part_box_overlap_is_mean_iou():
    rng = np.random.default_rng(0)
    a, b = rng.uniform(0, 50, size=(2, 6, 10, 2))
    box = 20.0
    d = np.abs(a - b)
    inter = np.prod(np.maximum(box - d, 0), -1)
    want = np.mean(inter / (2 * box * box - inter), -1)
    np.testing.assert_allclose(np.asarray(part_box_overlap(a, b, box)), want, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("seed", range(2))
def test_fewer_root_states_than_people_slots(seed):
    """S = K * m < max_people: the slot selection pads with invalid slots."""
    rng = np.random.default_rng(seed)
    cfg = PSConfig(num_candidates=1, num_types=2, max_people=4, num_roots=4, threshold=-1e9)
    cam = toy.toy_camera()
    scores = rng.uniform(size=(NUM_JOINTS, 30, 40)).astype(np.float32) ** 2
    depth = rng.uniform(1500, 3500, size=(cam.height, cam.width)).astype(np.uint16)
    params = random_params(cfg, rng)
    out = jax.device_get(detect(params, scores, depth, cam))
    ref = reference.detect(params, scores, depth, cam.focal, cam.principal, cfg)
    np.testing.assert_array_equal(out.valid, ref["valid"])
    assert out.valid[0] and not out.valid[2:].any()
    v = ref["valid"]
    np.testing.assert_allclose(out.score[v], ref["score"][v], rtol=1e-4, atol=1e-3)
    np.testing.assert_array_equal(out.types[v], ref["types"][v])
    np.testing.assert_allclose(out.uv[v], ref["uv"][v], atol=1e-3)
    assert np.all(out.uv[~out.valid] == 0) and np.all(np.isneginf(out.score[~out.valid]))


@pytest.mark.parametrize("shape", [(5, 4), (7, 7), (8, 30)])
def test_depth_at_small_images_and_far_points_equal_reference(shape):
    """Images smaller than the window, windows overhanging every border, points far off."""
    cfg = PSConfig(median_size=7, search_size=9, search_step=2)
    rng = np.random.default_rng(1)
    depth = rng.integers(800, 4000, size=shape).astype(np.uint16)
    depth[rng.uniform(size=shape) < 0.5] = 0
    h, w = shape
    uv = np.concatenate(
        [rng.uniform([-4, -4], [w + 4, h + 4], size=(30, 2)), [[-50.0, 2.0], [2.0, 90.0]]]
    ).astype(np.float32)
    want = reference.depth_at(depth, uv, cfg)
    got = np.asarray(_depth_at(jnp.asarray(depth), jnp.asarray(uv), config=cfg))
    np.testing.assert_allclose(got, want, rtol=1e-6)


@pytest.mark.parametrize("seed", range(40))
def test_top_k_chunked_equals_lax_top_k(seed):
    """Values and indices equal lax.top_k's, ties (lower index first) and -inf included."""
    rng = np.random.default_rng(seed)
    r, n = int(rng.integers(1, 5)), int(rng.integers(1, 2000))
    if seed % 3 == 0:
        x = rng.integers(0, 4, size=(r, n)).astype(np.float32)  # plateaus
    else:
        x = rng.normal(size=(r, n)).astype(np.float32)
    if seed % 3 == 2:
        x[rng.uniform(size=x.shape) < 0.7] = -1.0
        x[rng.uniform(size=x.shape) < 0.1] = -np.inf
    k = min(int(rng.integers(1, 40)), n)
    chunk = int(rng.choice([1, 2, 7, 16, 32]))
    want = jax.lax.top_k(jnp.asarray(x), k)
    got = jax.jit(top_k_chunked, static_argnums=(1, 2))(jnp.asarray(x), k, chunk)
    np.testing.assert_array_equal(np.asarray(got[0]), np.asarray(want[0]))
    np.testing.assert_array_equal(np.asarray(got[1]), np.asarray(want[1]))
