"""Single-view pictorial structures with the limb term on: jitted JAX vs the NumPy reference.

The views of ``bench_pictorial`` (640 x 480, three people plus clutter, noisy depth with
missing readings, the default K = 24 x m = 3 state space), each with the ideal limb fields of
its people (``pictorial.toy.limb_fields``, what the detector's limb head is trained to
give) and a limb weight of 1 on every edge: the (K x K) line-integral tables of the nine
edges are added to the pairwise terms (``PSConfig.limb_samples`` samples per segment).
Timed interleaved with the same calls without the limb term (best call of 20 rounds of 3),
one frame of 3 views per call (vmap); every view's skeletons are checked against the
reference's.

    python -m benchmarks.run_all --only pictorial_limbs
"""

from __future__ import annotations

import dataclasses
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.bench_pictorial import (
    CALLS,
    ROUNDS,
    _load_average,
    _same,
    _stack,
    _timeit_interleaved,
    bench_params,
    scene_with_people,
)
from benchmarks.machine import write_json
from mvpose_jax.pictorial import PSConfig, detect_views, reference, toy
from mvpose_jax.skeleton import PARENTS

VIEWS = 3


def main(out_dir: pathlib.Path) -> dict:
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    config = PSConfig()
    params = bench_params(config)
    params = dataclasses.replace(params, limb=jnp.asarray(1.0 * (PARENTS >= 0), jnp.float32))
    scenes = [scene_with_people(seed) for seed in range(VIEWS)]
    views = [s[:3] for s in scenes]
    fields = np.stack([toy.limb_fields(s[3], s[1].shape[-2:]) for s in scenes])
    sv, dv, cams = _stack(views)

    def ref_one(i, with_fields):
        c, s, d = views[i]
        f = fields[i] if with_fields else None
        return reference.detect(
            params, s, d, np.asarray(c.focal), np.asarray(c.principal), config, f
        )

    run_limbs = lambda: jax.block_until_ready(
        detect_views(params, sv, dv, cams, limb_fields=fields)
    )
    run_plain = lambda: jax.block_until_ready(detect_views(params, sv, dv, cams))
    out_limbs, out_plain = jax.device_get(run_limbs()), jax.device_get(run_plain())
    refs_limbs = [ref_one(i, True) for i in range(VIEWS)]
    refs_plain = [ref_one(i, False) for i in range(VIEWS)]
    agree = all(_same(out_limbs, refs_limbs[i], i) for i in range(VIEWS)) and all(
        _same(out_plain, refs_plain[i], i) for i in range(VIEWS)
    )
    loads = [_load_average()]
    best = _timeit_interleaved(
        {
            "ref_limbs": lambda: [ref_one(i, True) for i in range(VIEWS)],
            "ref_plain": lambda: [ref_one(i, False) for i in range(VIEWS)],
            "limbs": run_limbs,
            "plain": run_plain,
        },
        rounds=ROUNDS,
        calls=CALLS,
    )
    loads.append(_load_average())
    per_view = {k: v / VIEWS for k, v in best.items()}
    result = {
        "views_per_call": VIEWS,
        "limb_samples": config.limb_samples,
        "outputs_agree": agree,
        **{f"{k}_ms_per_view": 1e3 * v for k, v in per_view.items()},
        "speedup_limbs": per_view["ref_limbs"] / per_view["limbs"],
        "speedup_plain": per_view["ref_plain"] / per_view["plain"],
        "limbs_over_plain_time": per_view["limbs"] / per_view["plain"],
        "device": str(jax.devices()[0]),
        "timing": f"interleaved: {ROUNDS} rounds x {CALLS} back-to-back calls of each, best call",
        "load_average_1min": loads,
    }
    write_json(out_dir / "pictorial_limbs.json", result, indent=2)
    print(
        f"pictorial with the limb term, {VIEWS} views per call: JAX "
        f"{1e3 * per_view['limbs']:.2f} ms/view ({result['speedup_limbs']:.0f}x the NumPy "
        f"reference's {1e3 * per_view['ref_limbs']:.1f} ms), without it "
        f"{1e3 * per_view['plain']:.2f} ms/view ({result['speedup_plain']:.0f}x); limb term "
        f"{result['limbs_over_plain_time']:.2f}x the time; outputs agree: {agree}"
    )
    return result
