"""Detector speed: the Flax NNX model vs the same architecture in plain torch.nn (CPU).

    python -m benchmarks.run_all --only bench_detector     # or: make bench

ResNet-18 (output stride 8, dilated last stages) at 408 x 544 RGB-D input (the paper's 85 %
of 480 x 640), batch 2, at full width (64) and at the shipped width (16). Measured per
framework: forward throughput in eval mode (images / s) and the time of one training step
(forward, sigmoid cross-entropy, backward, SGD-momentum update). The Flax step is the
library's jitted step (``make_train_step``, which also builds targets and samples negatives
on the fly); the torch step gets precomputed targets and weights. Both see identical
weights, and the forward outputs are compared (max abs difference reported). torch runs
with its defaults (intra-op threads = the machine's cores, like XLA's pool). After a
warm-up (compilation excluded, reported apart) the Flax and torch repetitions alternate,
so both see the same machine load (with a short pause before each call, so neither
framework's idle worker threads still spin on the cores); the reported time is the best
of the repetitions (the least disturbed by other processes), the median is kept beside
it, and the load average before and after the run is recorded. Without torch the torch
columns are empty.

A second table times one 3 x 3 convolution of each backbone stage of the full-width model
alone (the detector's ``conv2d`` against ``torch.nn.functional.conv2d``, same input and
kernel, forward and forward + backward), which shows where the whole-model gap comes from,
and layer 4's convolution as one im2col matrix product in each framework's GEMM.
"""

from __future__ import annotations

import os
import pathlib
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from benchmarks.machine import write_json
from configs.detector import get_config
from mvpose_jax.detector import predict_scores
from mvpose_jax.detector.model import create_detector
from mvpose_jax.detector.state import init_train_state
from mvpose_jax.detector.targets import batch_targets, sample_negatives
from mvpose_jax.detector.train import make_mesh, make_train_step, replicate

H, W, B = 408, 544, 2
WIDTHS = (64, 16)
REPS = 5
#: idle time before each timed call, so the other framework's worker threads (which spin for
#: a while after their work) have gone to sleep and do not take the cores from this one.
PAUSE_S = 0.5


def _interleaved_times(fns: dict, reps=REPS) -> dict:
    """{name: (best, median)} seconds of each callable, repetitions alternating between them."""
    times = {k: [] for k in fns}
    for _ in range(reps):
        for k, fn in fns.items():
            time.sleep(PAUSE_S)
            t = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t)
    return {k: (min(v), statistics.median(v)) for k, v in times.items()}


def _config(width):
    c = get_config("shipped")
    c.model.width = width
    c.data.scale = 0.85
    c.optim.name, c.optim.schedule, c.optim.lr = "sgd", "constant", 1e-4
    c.optim.grad_clip = 0.0
    c.train.radius = 15.0
    c.train.batch_size = B
    return c


def _inputs(seed=0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(B, H, W, 4)).astype(np.float32)
    kp = np.zeros((B, 3, 10, 3), np.float32)
    kp[..., 0] = rng.uniform(0, W, kp.shape[:-1])
    kp[..., 1] = rng.uniform(0, H, kp.shape[:-1])
    kp[..., 2] = 2
    return x, kp


def bench_flax(width):
    """Warm (compiled) Flax forward and training-step callables, compile times and the model."""
    c = _config(width)
    x, kp = _inputs()
    model = create_detector(c)
    model.eval()
    t = time.perf_counter()
    predict_scores(model, x).block_until_ready()
    compile_fwd = time.perf_counter() - t
    mesh = make_mesh(jax.devices()[:1])
    graphdef, state = init_train_state(c, create_detector(c))
    state = replicate(state, mesh)
    step = make_train_step(graphdef, c, mesh)
    t = time.perf_counter()
    state, m = step(state, x, kp)
    jax.block_until_ready(m["loss"])
    compile_step = time.perf_counter() - t
    holder = {"state": state}

    def one():
        holder["state"], mm = step(holder["state"], x, kp)
        jax.block_until_ready(mm["loss"])

    fns = {"forward": lambda: predict_scores(model, x).block_until_ready(), "train_step": one}
    info = {"compile_forward_s": compile_fwd, "compile_train_step_s": compile_step}
    return fns, info, model, c


def bench_torch(width, flax_model, config):
    """Warm torch forward and training-step callables and the forward's max |logit| difference."""
    import torch

    from mvpose_jax.detector.torch_reference import torch_detector

    torch.manual_seed(0)
    tm = torch_detector("resnet18", in_channels=4, width=width)
    x, kp = _inputs()
    # identical weights: flax -> torch
    _copy_flax_to_torch(flax_model, tm)
    tm.eval()
    xt = torch.from_numpy(x.transpose(0, 3, 1, 2).copy())
    with torch.inference_mode():
        ref = tm(xt).numpy().transpose(0, 2, 3, 1)
    got = np.asarray(nnx.jit(lambda m, v: m(v)["logits"])(flax_model, jnp.asarray(x)))
    max_diff = float(np.abs(got - ref).max())
    out_hw = (-(-H // 8), -(-W // 8))
    tgt, _ = batch_targets(jnp.asarray(kp), out_hw, float(config.train.radius))
    wts = sample_negatives(jax.random.key(0), tgt, 3.0)
    tgt_t = torch.from_numpy(np.asarray(tgt).transpose(0, 3, 1, 2).copy())
    w_t = torch.from_numpy(np.asarray(wts).transpose(0, 3, 1, 2).copy())
    opt = torch.optim.SGD(tm.parameters(), lr=1e-4, momentum=0.9, weight_decay=1e-4)

    def forward():
        tm.eval()
        with torch.inference_mode():
            tm(xt)

    def one():
        tm.train()
        opt.zero_grad(set_to_none=True)
        logits = tm(xt)
        ce = torch.nn.functional.binary_cross_entropy_with_logits(logits, tgt_t, reduction="none")
        loss = (ce * w_t).sum() / w_t.sum().clamp_min(1.0)
        loss.backward()
        opt.step()

    forward()
    one()
    info = {"max_abs_logit_diff": max_diff, "threads": torch.get_num_threads()}
    return {"forward": forward, "train_step": one}, info


def _summary(times, prefix):
    fwd, step = times[prefix + "forward"], times[prefix + "train_step"]
    return {
        "forward_s": fwd[0],
        "forward_median_s": fwd[1],
        "images_per_s": B / fwd[0],
        "train_step_s": step[0],
        "train_step_median_s": step[1],
    }


def _copy_flax_to_torch(fm, tm):
    import torch

    def conv(src, dst):
        k = np.asarray(src.kernel[...])
        dst.weight.copy_(torch.from_numpy(np.transpose(k, (3, 2, 0, 1)).copy()))

    def bn(src, dst):
        dst.weight.copy_(torch.from_numpy(np.array(src.scale[...])))
        dst.bias.copy_(torch.from_numpy(np.array(src.bias[...])))
        dst.running_mean.copy_(torch.from_numpy(np.array(src.mean[...])))
        dst.running_var.copy_(torch.from_numpy(np.array(src.var[...])))

    with torch.no_grad():
        conv(fm.stem_conv, tm.conv1)
        bn(fm.stem_bn, tm.bn1)
        for k, stage in enumerate(fm.stages):
            for i, blk in enumerate(stage):
                tb = getattr(tm, f"layer{k + 1}")[i]
                for n in (1, 2, 3):
                    if hasattr(blk, f"conv{n}"):
                        conv(getattr(blk, f"conv{n}"), getattr(tb, f"conv{n}"))
                        bn(getattr(blk, f"bn{n}"), getattr(tb, f"bn{n}"))
                if blk.downsample_conv is not None:
                    conv(blk.downsample_conv, tb.downsample[0])
                    bn(blk.downsample_bn, tb.downsample[1])
        k = np.asarray(fm.head.kernel[...])
        tm.head.weight.copy_(torch.from_numpy(np.transpose(k, (3, 2, 0, 1)).copy()))
        tm.head.bias.copy_(torch.from_numpy(np.array(fm.head.bias[...])))


#: the 3 x 3 convolution of each backbone stage of the full-width ResNet-18 at 408 x 544:
#: (stage, channels, cells, dilation), batch B.
CONV_LAYERS = (
    ("layer1", 64, (102, 136), 1),
    ("layer2", 128, (51, 68), 1),
    ("layer3", 256, (51, 68), 2),
    ("layer4", 512, (51, 68), 4),
)


def bench_conv_layers(have_torch: bool) -> list[dict]:
    """One 3 x 3 stage convolution alone, forward and forward + backward, in both frameworks.

    The Flax side is the detector's own :func:`~mvpose_jax.detector.layers.conv2d` (what
    every backbone layer runs), the torch side ``torch.nn.functional.conv2d``; both get the
    same input and kernel. This locates the whole-model gap layer by layer.
    """
    rows = [_conv_layer(name, c, cells, d, have_torch) for name, c, cells, d in CONV_LAYERS]
    rows.append(_gemm_row(have_torch))
    return rows


def _gemm_row(have_torch: bool) -> dict:
    """The matrix product of layer 4's 3 x 3 convolution written as im2col (B * 51 * 68 cells
    x 9 * 512 taps, times 9 * 512 x 512): what the two frameworks' GEMMs reach alone."""
    m, k, n = B * 51 * 68, 9 * 512, 512
    rng = np.random.default_rng(0)
    a = rng.standard_normal((m, k), dtype=np.float32)
    b = rng.standard_normal((k, n), dtype=np.float32)
    aj, bj = jnp.asarray(a), jnp.asarray(b)
    mm = jax.jit(jnp.matmul)
    fns = {"flax_forward": lambda: jax.block_until_ready(mm(aj, bj))}
    if have_torch:
        import torch

        ta, tb = torch.from_numpy(a), torch.from_numpy(b)
        fns["torch_forward"] = lambda: torch.matmul(ta, tb)
    for f in fns.values():
        f()
    row = {"stage": "gemm", "shape": [m, k, n], "forward_gflop": 2 * m * k * n / 1e9}
    for key, (best, _) in _interleaved_times(fns, reps=REPS).items():
        row[key + "_s"] = best
    if have_torch:
        row["forward_ratio"] = row["torch_forward_s"] / row["flax_forward_s"]
    return row


def _conv_layer(name: str, c: int, cells: tuple, d: int, have_torch: bool) -> dict:
    from mvpose_jax.detector.layers import conv2d

    h, w = cells
    rng = np.random.default_rng(0)
    x = rng.standard_normal((B, h, w, c), dtype=np.float32)
    k = (rng.standard_normal((3, 3, c, c)) / np.sqrt(9 * c)).astype(np.float32)
    xj, kj = jnp.asarray(x), jnp.asarray(k)
    fwd = jax.jit(lambda a, b: conv2d(a, b, 1, d, d))
    grad = jax.jit(jax.grad(lambda a, b: jnp.sum(conv2d(a, b, 1, d, d) ** 2), (0, 1)))
    fns = {
        "flax_forward": lambda: jax.block_until_ready(fwd(xj, kj)),
        "flax_fwd_bwd": lambda: jax.block_until_ready(grad(xj, kj)),
    }
    row = {"stage": name, "channels": c, "cells": [h, w], "dilation": d}
    if have_torch:
        import torch

        tx = torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))
        tk = torch.from_numpy(np.ascontiguousarray(k.transpose(3, 2, 0, 1)))

        def t_fwd():
            with torch.no_grad():
                return torch.nn.functional.conv2d(tx, tk, padding=d, dilation=d)

        def t_bwd():
            a, b = tx.clone().requires_grad_(True), tk.clone().requires_grad_(True)
            (torch.nn.functional.conv2d(a, b, padding=d, dilation=d) ** 2).sum().backward()

        fns.update({"torch_forward": t_fwd, "torch_fwd_bwd": t_bwd})
        ref = t_fwd().numpy().transpose(0, 2, 3, 1)
        row["max_abs_diff"] = float(np.max(np.abs(np.asarray(fwd(xj, kj)) - ref)))
    for f in fns.values():
        f()
    for key, (best, _) in _interleaved_times(fns, reps=REPS).items():
        row[key + "_s"] = best
    row["forward_gflop"] = 2 * 9 * c * c * h * w * B / 1e9
    if have_torch:
        row["forward_ratio"] = row["torch_forward_s"] / row["flax_forward_s"]
        row["fwd_bwd_ratio"] = row["torch_fwd_bwd_s"] / row["flax_fwd_bwd_s"]
    return row


def main(out_dir: pathlib.Path):
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    try:
        import torch  # noqa: F401

        have_torch = True
    except ImportError:
        have_torch = False
    results = {
        "input": [B, H, W, 4],
        "arch": "resnet18",
        "devices": str(jax.devices()),
        "reps": REPS,
        "loadavg_before": os.getloadavg(),
        "rows": [],
    }
    for width in WIDTHS:
        flax_fns, flax_info, model, cfg = bench_flax(width)
        fns = {"flax_" + k: f for k, f in flax_fns.items()}
        if have_torch:
            torch_fns, torch_info = bench_torch(width, model, cfg)
            fns.update({"torch_" + k: f for k, f in torch_fns.items()})
        times = _interleaved_times(fns)
        row = {"width": width, "flax": dict(_summary(times, "flax_"), **flax_info)}
        if have_torch:
            row["torch"] = dict(_summary(times, "torch_"), **torch_info)
            row["forward_speedup"] = row["torch"]["forward_s"] / row["flax"]["forward_s"]
            row["train_speedup"] = row["torch"]["train_step_s"] / row["flax"]["train_step_s"]
        results["rows"].append(row)
    results["conv_layers"] = bench_conv_layers(have_torch)
    results["loadavg_after"] = os.getloadavg()
    write_json(out_dir / "detector.json", results, indent=2)
    print(f"detector ResNet-18 stride 8, input {B}x{H}x{W}x4, CPU ({jax.device_count()} device)")
    print(
        f"{'width':>6} {'flax fwd img/s':>15} {'torch fwd img/s':>16} {'ratio':>6} "
        f"{'flax step s':>12} {'torch step s':>13} {'ratio':>6} {'max|dlogit|':>12}"
    )
    for r in results["rows"]:
        t = r.get("torch")
        print(
            f"{r['width']:>6} {r['flax']['images_per_s']:15.2f} "
            f"{(t['images_per_s'] if t else float('nan')):16.2f} "
            f"{r.get('forward_speedup', float('nan')):6.2f} {r['flax']['train_step_s']:12.3f} "
            f"{(t['train_step_s'] if t else float('nan')):13.3f} "
            f"{r.get('train_speedup', float('nan')):6.2f} "
            f"{(t['max_abs_logit_diff'] if t else float('nan')):12.2e}"
        )
    print(
        "ratio = torch time / flax time (> 1: flax faster); best of "
        f"{REPS} interleaved repetitions; load average {results['loadavg_before'][0]:.1f} "
        f"before, {results['loadavg_after'][0]:.1f} after"
    )
    print(
        f"\none 3x3 stage convolution of the full-width model, batch {B} (ms; ratio = torch / flax)"
    )
    print(
        f"{'stage':>7} {'C':>4} {'cells':>8} {'dil':>4} {'flax fwd':>9} {'torch fwd':>10} "
        f"{'ratio':>6} {'flax f+b':>9} {'torch f+b':>10} {'ratio':>6} {'GFLOP/s flax':>13}"
    )
    for r in results["conv_layers"]:
        if r["stage"] == "gemm":
            print(
                f"  im2col GEMM of layer4 {'x'.join(map(str, r['shape']))}: flax "
                f"{1e3 * r['flax_forward_s']:.1f} ms, torch "
                f"{1e3 * r.get('torch_forward_s', float('nan')):.1f} ms, ratio "
                f"{r.get('forward_ratio', float('nan')):.2f}, "
                f"{r['forward_gflop'] / r['flax_forward_s']:.1f} GFLOP/s flax"
            )
            continue
        tf, tb = r.get("torch_forward_s", float("nan")), r.get("torch_fwd_bwd_s", float("nan"))
        print(
            f"{r['stage']:>7} {r['channels']:>4} {r['cells'][0]:>3}x{r['cells'][1]:<4} "
            f"{r['dilation']:>4} {1e3 * r['flax_forward_s']:9.1f} {1e3 * tf:10.1f} "
            f"{r.get('forward_ratio', float('nan')):6.2f} {1e3 * r['flax_fwd_bwd_s']:9.1f} "
            f"{1e3 * tb:10.1f} {r.get('fwd_bwd_ratio', float('nan')):6.2f} "
            f"{r['forward_gflop'] / r['flax_forward_s']:13.1f}"
        )
    return results


if __name__ == "__main__":
    main(pathlib.Path("outputs/bench"))
