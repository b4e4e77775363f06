"""Detector cost by backbone stride: the dilated stride-8 backbone vs strided ones with the
top-down decoder (``model.backbone_stride``), at the shipped size.

    python -m benchmarks.run_all --only detector_stride     # or: make bench

ResNet-18 at width 16 with the part, location-refinement and limb heads (the shipped RGB-D
detector's heads), timed two ways, every variant in the same process and interleaved in
rounds: inference on a frame of 3 RGB-D views at 240 x 320 (the pipeline's input at scale
0.5, jitted forward and sigmoid), and one training step of the corpus recipe
(``configs/detector.py:corpus``: a batch of 16 windows of 160 x 160). Ratios are against
stride 8. Outputs are stride-8 maps of the same size for every variant.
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
from mvpose_jax.detector import create_detector, predict_outputs
from mvpose_jax.detector.model import count_params
from mvpose_jax.detector.state import init_train_state
from mvpose_jax.detector.train import make_mesh, make_train_step, replicate
from mvpose_jax.skeleton import NUM_JOINTS

STRIDES = (8, 16, 32)
ROUNDS = 5
REPEATS = 5
TRAIN_STEPS = 4


def _config(stride: int):
    c = get_config("corpus")
    c.model.locref = True
    c.model.limb_fields = True
    c.model.backbone_stride = stride
    return c


def _batch(cfg, seed=0):
    rng = np.random.default_rng(seed)
    b, (h, w) = int(cfg.train.batch_size), tuple(cfg.data.crop)
    x = rng.normal(size=(b, h, w, 4)).astype(np.float32)
    kp = np.zeros((b, 2, NUM_JOINTS, 3), np.float32)
    kp[..., :2] = rng.uniform(16, min(h, w) - 16, (b, 2, NUM_JOINTS, 2))
    kp[..., 2] = 2
    return x, kp


def main(out_dir: pathlib.Path):
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    frame = np.random.default_rng(1).normal(size=(3, 240, 320, 4)).astype(np.float32)
    mesh = make_mesh()
    infer, train, info = {}, {}, {}
    for s in STRIDES:
        cfg = _config(s)
        model = create_detector(cfg)
        model.eval()
        jax.block_until_ready(predict_outputs(model, frame))  # compile
        infer[s] = model
        graphdef, state = init_train_state(cfg)
        state = replicate(state, mesh)
        step = make_train_step(graphdef, cfg, mesh)
        x, kp = _batch(cfg)
        state, m = step(state, x, kp)  # compile
        jax.block_until_ready(m)
        train[s] = [step, state, x, kp]
        info[s] = {"params": count_params(model)}

    def time_infer(s) -> float:
        t = time.perf_counter()
        for _ in range(REPEATS):
            jax.block_until_ready(predict_outputs(infer[s], frame))
        return (time.perf_counter() - t) / REPEATS

    def time_train(s) -> float:
        step, state, x, kp = train[s]
        t = time.perf_counter()
        for _ in range(TRAIN_STEPS):
            state, m = step(state, x, kp)
        jax.block_until_ready(m)
        train[s][1] = state
        return (time.perf_counter() - t) / TRAIN_STEPS

    load_before = os.getloadavg()
    times = {s: {"infer_s": [], "train_step_s": []} for s in STRIDES}
    for _ in range(ROUNDS):
        for s in STRIDES:
            times[s]["infer_s"].append(time_infer(s))
            times[s]["train_step_s"].append(time_train(s))
    rows = []
    for s in STRIDES:
        med = {k: statistics.median(v) for k, v in times[s].items()}
        rows.append(
            {
                "backbone_stride": s,
                **info[s],
                "infer_ms": 1000 * med["infer_s"],
                "train_step_ms": 1000 * med["train_step_s"],
                "all": times[s],
            }
        )
    base = rows[0]
    for r in rows:
        r["infer_ratio"] = base["infer_ms"] / r["infer_ms"]
        r["train_ratio"] = base["train_step_ms"] / r["train_step_ms"]
    results = {
        "devices": str(jax.devices()),
        "model": "resnet18 width 16, part + locref + limb heads, decoder width 64",
        "frame": [3, 240, 320, 4],
        "train_batch": list(_batch(_config(8))[0].shape),
        "rounds": ROUNDS,
        "rows": rows,
        "loadavg_before": load_before,
        "loadavg_after": os.getloadavg(),
    }
    machine.write_json(out_dir / "detector_stride.json", results)
    print(
        f"detector by backbone stride: frame {results['frame']}, train batch "
        f"{results['train_batch']}, {ROUNDS} rounds (load {load_before[0]:.1f})"
    )
    head = ("stride", "params", "infer ms", "speed-up", "step ms", "speed-up")
    print(" ".join(f"{h:>9}" for h in head))
    for r in rows:
        print(
            f"{r['backbone_stride']:>9} {r['params']:>9} {r['infer_ms']:>9.1f} "
            f"{r['infer_ratio']:>9.2f} {r['train_step_ms']:>9.1f} {r['train_ratio']:>9.2f}"
        )
    return results


if __name__ == "__main__":
    main(pathlib.Path("outputs/bench"))
