"""Detector training input: the step fed by the batch pipeline vs the compute-only step.

    python -m benchmarks.run_all --only detector_input     # or: make bench

The training recipe's step (``configs/detector.py:corpus``: ResNet-18 width 16, batches of
16 person-centred 160 x 160 windows at input scale 0.5, RGB-D) is timed three ways over the
same number of steps, interleaved in rounds: compute only (one prepared batch fed again and
again), fed by the :class:`~mvpose_jax.detector.data.BatchIterator` on the main thread, and
fed by the :class:`~mvpose_jax.detector.data.Prefetcher` (the training loop's default). The
views are 240 x 320 RGB-D images with people's keypoints, as the corpus stores them. The
target: the prefetched step's throughput >= 0.9 x the compute-only one.
"""

from __future__ import annotations

import os
import pathlib
import statistics
import time

import jax
import numpy as np

from benchmarks import machine
from configs.detector import get_config
from mvpose_jax.detector.data import BatchIterator, DetectorData, Prefetcher
from mvpose_jax.detector.state import init_train_state
from mvpose_jax.detector.train import make_mesh, make_train_step, replicate
from mvpose_jax.skeleton import NUM_JOINTS

STEPS = 12
ROUNDS = 3


def _views(n=96, h=240, w=320, seed=0) -> DetectorData:
    rng = np.random.default_rng(seed)
    kp = np.zeros((n, 8, NUM_JOINTS, 3), np.float32)
    people = rng.integers(1, 5, n)
    for i in range(n):
        for p in range(people[i]):
            centre = rng.uniform([40, 40], [w - 40, h - 40])
            kp[i, p, :, :2] = centre + rng.normal(0, 25, (NUM_JOINTS, 2))
            kp[i, p, :, 2] = 2
    return DetectorData(
        rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8),
        rng.integers(800, 5000, (n, h, w), dtype=np.uint16),
        kp,
        0.5,
        np.arange(n),
    )


def main(out_dir: pathlib.Path):
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cfg = get_config("corpus")
    data = _views()
    mesh = make_mesh()
    graphdef, state = init_train_state(cfg)
    state = replicate(state, mesh)
    step = make_train_step(graphdef, cfg, mesh)
    kw = dict(crop=tuple(cfg.data.crop), scale=float(cfg.data.scale), depth_norm="metres")

    def iterator():
        return BatchIterator(data, int(cfg.train.batch_size), 1, cfg.aug, "rgbd", **kw)

    fixed = iterator().next()
    state, m = step(state, *fixed)  # compile
    jax.block_until_ready(m)

    def run(source) -> float:
        nonlocal state
        t = time.perf_counter()
        for _ in range(STEPS):
            x, kp = fixed if source is None else source.next()
            state, m = step(state, x, kp)
        jax.block_until_ready(m)
        return (time.perf_counter() - t) / STEPS

    times = {"compute_only": [], "main_thread": [], "prefetched": []}
    load_before = os.getloadavg()
    for _ in range(ROUNDS):
        times["compute_only"].append(run(None))
        times["main_thread"].append(run(iterator()))
        with Prefetcher(iterator(), depth=int(cfg.train.prefetch)) as p:
            times["prefetched"].append(run(p))
    batch_s = []
    it = iterator()
    for _ in range(STEPS):
        t = time.perf_counter()
        it.next()
        batch_s.append(time.perf_counter() - t)
    med = {k: statistics.median(v) for k, v in times.items()}
    results = {
        "devices": str(jax.devices()),
        "config": "configs/detector.py:corpus",
        "batch": [int(cfg.train.batch_size), *cfg.data.crop, 4],
        "steps_per_round": STEPS,
        "rounds": ROUNDS,
        "step_s": {k: {"median": med[k], "all": v} for k, v in times.items()},
        "batch_build_s": statistics.median(batch_s),
        "ratio_prefetched": med["compute_only"] / med["prefetched"],
        "ratio_main_thread": med["compute_only"] / med["main_thread"],
        "target": 0.9,
        "loadavg_before": load_before,
        "loadavg_after": os.getloadavg(),
    }
    machine.write_json(out_dir / "detector_input.json", results)
    print(
        f"detector training input, batch {results['batch']}, {STEPS} steps x {ROUNDS} rounds "
        f"(load {load_before[0]:.1f})"
    )
    print(f"{'feed':<14}{'s / step':>10}{'vs compute only':>17}")
    for k in times:
        print(f"{k:<14}{med[k]:>10.3f}{med['compute_only'] / med[k]:>17.2f}")
    print(f"building one batch alone: {results['batch_build_s'] * 1000:.0f} ms; target >= 0.9")
    return results


if __name__ == "__main__":
    main(pathlib.Path("outputs/bench"))
