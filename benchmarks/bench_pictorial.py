"""Single-view pictorial-structures inference: jitted JAX vs the NumPy reference.

Both run the same exact algorithm (top-K candidates with depth, Eq. 1 potentials, tree
max-product, multi-root backtracking, part-box NMS) at the default state space
(K = 24 candidates x m = 3 types = 72 states per part) on 640 x 480 views with 80 x 60
score maps of three people plus clutter. Throughput is views per second on this machine:
one view per call, and 3 views per call (lax.map and vmap batching). The four programs are
timed interleaved: every round calls each of them 3 times back to back (the steady state of
a stream of views), and each timing is the best call over 20 rounds (the machine is shared:
the minimum is the least disturbed time, and interleaving exposes every program to the
same load). The outputs are checked to agree.

    python -m benchmarks.run_all --only bench_pictorial
"""

from __future__ import annotations

import json
import os
import pathlib
import time

import jax
import numpy as np

from mvpose_jax.pictorial import PSConfig, detect, detect_views, init_params, reference, toy
from mvpose_jax.skeleton import NUM_JOINTS

ROUNDS = 20
CALLS = 3


def _scene(seed: int):
    rng = np.random.default_rng(seed)
    cam = toy.toy_camera(640, 480, focal=525.0)
    people = [
        toy.toy_person([x, rng.uniform(-300, 0), rng.uniform(2800, 3600)], rng, 30.0)
        for x in (-1100.0, 0.0, 1000.0)
    ]
    uv = np.stack([toy.project_np(cam, p) for p in people])
    scores = toy.score_maps(uv, (60, 80), clutter=4, rng=rng)
    depth = toy.scene_depth(cam, people)
    return cam, scores, depth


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


def main(out_dir: pathlib.Path) -> dict:
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    config = PSConfig()
    rng = np.random.default_rng(0)
    params = init_params(
        config,
        anchors=rng.normal(scale=10.0, size=(NUM_JOINTS, 3, 2)),
        lengths=np.full(NUM_JOINTS, 0.3),
        trained=True,
    )
    cam, scores, depth = _scene(0)
    focal, principal = np.asarray(cam.focal), np.asarray(cam.principal)

    run_jax = lambda: jax.block_until_ready(detect(params, scores, depth, cam))
    t0 = time.perf_counter()
    out = jax.device_get(run_jax())
    compile_s = time.perf_counter() - t0

    cams = jax.tree.map(lambda x: np.stack([x] * 3), cam)
    sv, dv = np.stack([scores] * 3), np.stack([depth] * 3)
    run_views = lambda: jax.block_until_ready(detect_views(params, sv, dv, cams, batching="map"))
    run_vmap = lambda: jax.block_until_ready(detect_views(params, sv, dv, cams, batching="vmap"))
    views_out = jax.device_get(run_views())
    vmap_out = jax.device_get(run_vmap())

    run_ref = lambda: reference.detect(params, scores, depth, focal, principal, config)
    ref = run_ref()
    load_before = _load_average()
    best = _timeit_interleaved(
        {"ref": run_ref, "jax": run_jax, "map": run_views, "vmap": run_vmap},
        rounds=ROUNDS,
        calls=CALLS,
    )
    load_after = _load_average()
    ref_s, jax_s = best["ref"], best["jax"]
    views_s, vmap_s = best["map"] / 3, best["vmap"] / 3

    agree = bool(
        np.array_equal(out.valid, ref["valid"])
        and np.allclose(out.uv[out.valid], ref["uv"][ref["valid"]], atol=1e-2)
        and np.array_equal(out.types[out.valid], ref["types"][ref["valid"]])
        and all(
            np.array_equal(o.valid[i], out.valid) and np.allclose(o.uv[i], out.uv, atol=1e-4)
            for o in (views_out, vmap_out)
            for i in range(3)
        )
    )
    result = {
        "state_space": {
            "K": config.num_candidates,
            "m": config.num_types,
            "states_per_part": config.num_states,
            "maps": [60, 80],
            "image": [480, 640],
        },
        "people_found": int(np.sum(out.valid)),
        "outputs_agree": agree,
        "jax_compile_s": compile_s,
        "jax_ms_per_view": 1e3 * jax_s,
        "jax_views_map_ms_per_view": 1e3 * views_s,
        "jax_views_vmap_ms_per_view": 1e3 * vmap_s,
        "numpy_ms_per_view": 1e3 * ref_s,
        "jax_views_per_s": 1.0 / jax_s,
        "jax_views_map_views_per_s": 1.0 / views_s,
        "jax_views_vmap_views_per_s": 1.0 / vmap_s,
        "numpy_views_per_s": 1.0 / ref_s,
        "speedup": ref_s / jax_s,
        "speedup_views_map": ref_s / views_s,
        "speedup_views_vmap": ref_s / vmap_s,
        "device": str(jax.devices()[0]),
        "timing": f"interleaved: {ROUNDS} rounds x {CALLS} back-to-back calls of each, best call",
        "load_average_1min": [load_before, load_after],
    }
    (out_dir / "pictorial.json").write_text(json.dumps(result, indent=2))
    print(
        f"pictorial inference, K={config.num_candidates} x m={config.num_types} states/part, "
        f"640x480, {result['people_found']} people, outputs agree: {agree}"
    )
    print(f"{'':24s}{'ms/view':>10s}{'views/s':>10s}{'ratio':>8s}")
    print(f"{'numpy reference':24s}{1e3 * ref_s:10.2f}{1 / ref_s:10.1f}{1.0:8.1f}")
    print(f"{'jax detect (1 view)':24s}{1e3 * jax_s:10.2f}{1 / jax_s:10.1f}{ref_s / jax_s:8.1f}")
    for label, t in (("detect_views (3, map)", views_s), ("detect_views (3, vmap)", vmap_s)):
        print(f"{label:24s}{1e3 * t:10.2f}{1 / t:10.1f}{ref_s / t:8.1f}")
    return result


if __name__ == "__main__":
    main(pathlib.Path("outputs/bench"))
