"""Single-view pictorial-structures inference: jitted JAX vs the NumPy reference.

Both run the same exact algorithm (top-K candidates with depth, Eq. 1 potentials, tree
max-product, multi-root backtracking, part-box NMS) at the default state space
(K = 24 candidates x m = 3 types = 72 states per part) on twelve different 640 x 480 views
(four frames of a three-camera rig): 80 x 60 score maps of three people plus clutter, and
uint16 depth with sensor noise (8 mm) and 5 % missing readings. Throughput is views per
second on this machine, for one view per call, one frame (3 views) per call (lax.map and
vmap batching; the vmap call also on inputs already in device memory, without the per-call
copy of the host arrays) and four frames (12 views) per call. The reference's time per
view is its mean over the three views of the first frame.

The programs are timed interleaved: every round calls each of them 3 times back to back
(the steady state of a stream of views), and each timing is the best call over 20 rounds
(the machine is shared: the minimum is the least disturbed time, and interleaving exposes
every program to the same load). Every view's skeletons are checked against the
reference's.

    python -m benchmarks.run_all --only pictorial
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import time

import jax
import numpy as np

from benchmarks.machine import write_json
from mvpose_jax.pictorial import PSConfig, detect, detect_views, init_params, reference, toy
from mvpose_jax.skeleton import NUM_JOINTS

ROUNDS = 20
CALLS = 3
BATCH = 12
DEPTH_NOISE_MM = 8.0
DEPTH_MISSING = 0.05


def _scene(seed: int):
    """One view: camera, (J, 60, 80) score maps, (480, 640) uint16 depth."""
    return scene_with_people(seed)[:3]


def scene_with_people(seed: int):
    """:func:`_scene`'s view and its people's (P, J, 2) pixel positions."""
    rng = np.random.default_rng(seed)
    cam = toy.toy_camera(640, 480, focal=525.0)
    people = [
        toy.toy_person([x, rng.uniform(-300, 0), rng.uniform(2800, 3600)], rng, 30.0)
        for x in (-1100.0, 0.0, 1000.0)
    ]
    uv = np.stack([toy.project_np(cam, p) for p in people])
    scores = toy.score_maps(uv, (60, 80), clutter=4, rng=rng)
    depth = toy.scene_depth(cam, people).astype(np.float64)
    # A depth sensor's readings: noise of a few mm and missing pixels (0).
    depth = depth + rng.normal(0.0, DEPTH_NOISE_MM, size=depth.shape)
    depth[rng.uniform(size=depth.shape) < DEPTH_MISSING] = 0.0
    return cam, scores, np.clip(np.round(depth), 0, 65535).astype(np.uint16), uv


def bench_params(config: PSConfig):
    """The benchmarks' pictorial parameters: seeded random anchors, lengths 0.3."""
    rng = np.random.default_rng(0)
    return init_params(
        config,
        anchors=rng.normal(scale=10.0, size=(NUM_JOINTS, 3, 2)),
        lengths=np.full(NUM_JOINTS, 0.3),
        trained=True,
    )


def _timeit_interleaved(fns: dict, rounds: int, calls: int) -> dict:
    """Best wall time (s) of one call of each callable.

    Every round runs each callable ``calls`` times back to back (the steady state of a
    stream of views), the callables one after the other, so all of them see the same load.
    """
    best = {name: float("inf") for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            for _ in range(calls):
                t0 = time.perf_counter()
                fn()
                best[name] = min(best[name], time.perf_counter() - t0)
    return best


def _load_average() -> float | None:
    try:
        return float(os.getloadavg()[0])
    except OSError:
        return None


def _stack(views):
    cams = jax.tree.map(lambda *x: np.stack(x), *[v[0] for v in views])
    return np.stack([v[1] for v in views]), np.stack([v[2] for v in views]), cams


def _same(a, b, i=None) -> bool:
    """JAX skeletons (view i of a batch, or a single view) equal the reference's."""
    if i is not None:
        a = jax.tree.map(lambda x: x[i], a)
    return bool(
        np.array_equal(a.valid, b["valid"])
        and np.allclose(a.uv[a.valid], b["uv"][b["valid"]], atol=1e-2)
        and np.array_equal(a.types[a.valid], b["types"][b["valid"]])
    )


def _view_calls(params, views, exclusive):
    """The timed ``detect_views`` calls: 3 views by map, by vmap, by vmap on inputs already
    on the device, 12 views per call, and 3 views with the exclusive decoding."""
    sv, dv, cams = _stack(views[:3])
    sv12, dv12, cams12 = _stack(views)
    run_views = lambda: jax.block_until_ready(detect_views(params, sv, dv, cams, batching="map"))
    run_vmap = lambda: jax.block_until_ready(detect_views(params, sv, dv, cams, batching="vmap"))
    # The same call on arrays already in device memory (as in the pipeline, where the score
    # maps come out of the detector on the device): no host-to-device copy per call.
    sv_d, dv_d, cams_d = jax.device_put((sv, dv, cams))
    run_dev = lambda: jax.block_until_ready(
        detect_views(params, sv_d, dv_d, cams_d, batching="vmap")
    )
    # Four frames per call, from host arrays: a sweep over a recorded dataset.
    run_12 = lambda: jax.block_until_ready(detect_views(params, sv12, dv12, cams12))
    # The shipped models' decoding: one max-product pass per skeleton slot.
    run_exc = lambda: jax.block_until_ready(
        detect_views(params, sv, dv, cams, config=exclusive, batching="vmap")
    )
    return run_views, run_vmap, run_dev, run_12, run_exc


def main(out_dir: pathlib.Path) -> dict:
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    config = PSConfig()
    params = bench_params(config)
    # Twelve different views: four frames of a three-camera rig.
    views = [_scene(seed) for seed in range(BATCH)]
    cam, scores, depth = views[0]
    refs = [
        reference.detect(params, s, d, np.asarray(c.focal), np.asarray(c.principal), config)
        for c, s, d in views
    ]

    run_jax = lambda: jax.block_until_ready(detect(params, scores, depth, cam))
    t0 = time.perf_counter()
    out = jax.device_get(run_jax())
    compile_s = time.perf_counter() - t0

    exclusive = dataclasses.replace(config, decoding="exclusive")
    run_views, run_vmap, run_dev, run_12, run_exc = _view_calls(params, views, exclusive)
    refs_exc = [
        reference.detect(params, s, d, np.asarray(c.focal), np.asarray(c.principal), exclusive)
        for c, s, d in views[:3]
    ]
    out_exc = jax.device_get(run_exc())
    outs = {
        "map": jax.device_get(run_views()),
        "vmap": jax.device_get(run_vmap()),
        "dev": jax.device_get(run_dev()),
        "batch": jax.device_get(run_12()),
    }

    # The reference's time per view, averaged over the three views of a frame.
    def run_ref():
        for c, s, d in views[:3]:
            reference.detect(params, s, d, np.asarray(c.focal), np.asarray(c.principal), config)

    load_before = _load_average()
    best = _timeit_interleaved(
        {
            "ref": run_ref,
            "jax": run_jax,
            "map": run_views,
            "vmap": run_vmap,
            "dev": run_dev,
            "batch": run_12,
            "exclusive": run_exc,
        },
        rounds=ROUNDS,
        calls=CALLS,
    )
    load_after = _load_average()
    ref_s = best["ref"] / 3

    agree = _same(out, refs[0]) and all(
        _same(o, refs[i], i)
        for name, o in outs.items()
        for i in range(BATCH if name == "batch" else 3)
    )
    agree = agree and all(_same(out_exc, refs_exc[i], i) for i in range(3))
    per_s = {  # seconds per view
        "detect": best["jax"],
        "views_map": best["map"] / 3,
        "views_vmap": best["vmap"] / 3,
        "views_vmap_device_inputs": best["dev"] / 3,
        "views_vmap_12": best["batch"] / BATCH,
        "views_vmap_exclusive": best["exclusive"] / 3,
    }
    result = _result(config, refs, agree, compile_s, ref_s, per_s, [load_before, load_after])
    write_json(out_dir / "pictorial.json", result, indent=2)
    _print_table(config, result, ref_s, per_s)
    return result


def _result(config, refs, agree, compile_s, ref_s, per_s, loads) -> dict:
    """The benchmark's JSON: the state space, the seconds and rates of every call."""
    return {
        "state_space": {
            "K": config.num_candidates,
            "m": config.num_types,
            "states_per_part": config.num_states,
            "maps": [60, 80],
            "image": [480, 640],
        },
        "people_found": [int(np.sum(r["valid"])) for r in refs],
        "exclusive_over_nms_time": per_s["views_vmap_exclusive"] / per_s["views_vmap"],
        "outputs_agree": agree,
        "jax_compile_s": compile_s,
        "numpy_ms_per_view": 1e3 * ref_s,
        "numpy_views_per_s": 1.0 / ref_s,
        **{f"jax_{k}_ms_per_view": 1e3 * t for k, t in per_s.items()},
        **{f"jax_{k}_views_per_s": 1.0 / t for k, t in per_s.items()},
        **{f"speedup_{k}": ref_s / t for k, t in per_s.items()},
        "depth": {"noise_mm": DEPTH_NOISE_MM, "missing_fraction": DEPTH_MISSING},
        "device": str(jax.devices()[0]),
        "timing": f"interleaved: {ROUNDS} rounds x {CALLS} back-to-back calls of each, best call",
        "load_average_1min": loads,
    }


def _print_table(config, result: dict, ref_s: float, per_s: dict) -> None:
    """The benchmark's table: ms and views per second of each call, ratio to NumPy."""
    print(
        f"pictorial inference, K={config.num_candidates} x m={config.num_types} states/part, "
        f"640x480, people found per view {result['people_found']}, "
        f"outputs agree: {result['outputs_agree']}"
    )
    print(f"{'':28s}{'ms/view':>10s}{'views/s':>10s}{'ratio':>8s}")
    print(f"{'numpy reference':28s}{1e3 * ref_s:10.2f}{1 / ref_s:10.1f}{1.0:8.1f}")
    rows = (
        ("jax detect (1 view)", per_s["detect"]),
        ("detect_views (3, map)", per_s["views_map"]),
        ("detect_views (3, vmap)", per_s["views_vmap"]),
        ("  same, inputs on device", per_s["views_vmap_device_inputs"]),
        (f"detect_views ({BATCH}, vmap)", per_s["views_vmap_12"]),
        ("detect_views (3, exclusive)", per_s["views_vmap_exclusive"]),
    )
    for label, t in rows:
        print(f"{label:28s}{1e3 * t:10.2f}{1 / t:10.1f}{ref_s / t:8.1f}")
    ratio = result["exclusive_over_nms_time"]
    print("(ratios against the NumPy reference of nms decoding; exclusive decoding runs one")
    print(f" max-product pass per skeleton slot: {ratio:.2f}x the nms time here)")


if __name__ == "__main__":
    main(pathlib.Path("outputs/bench"))
