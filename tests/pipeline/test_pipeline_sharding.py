"""Scale-out: sharded inference equals single-device inference (4 forced CPU devices)."""

import os
import pathlib
import subprocess
import sys

import jax
import numpy as np
import pytest

from mvpose_jax import distributed

HERE = pathlib.Path(__file__).resolve().parent
REPO = HERE.parents[1]

_SCRIPT = r"""
import sys
sys.path.insert(0, {here!r})
import jax, numpy as np
assert jax.device_count() == 4, jax.devices()
from mvpose_jax import distributed, pipeline
import test_pipeline_e2e as T

# 1. A kernel with float, integer and boolean outputs, shared and batched arguments.
def f(x, w, k):
    y = jnp.tanh(x @ w)
    return {{"y": y, "arg": jnp.argsort(y), "pos": y > 0, "k": k * 2}}
import jax.numpy as jnp
rng = np.random.default_rng(0)
x = rng.normal(size=(11, 6, 5)).astype(np.float32)
w = rng.normal(size=(5, 3)).astype(np.float32)
k = np.arange(11, dtype=np.int32)
one = distributed.data_mesh(jax.devices()[:1])
four = distributed.data_mesh(jax.devices())
for per in (1, 3):
    a = distributed.ShardedMap(f, (0, None, 0), mesh=four, per_device=per)(x, w, k)
    b = distributed.ShardedMap(f, (0, None, 0), mesh=one, per_device=per)(x, w, k)
    ref = jax.vmap(f, in_axes=(0, None, 0))(x, w, k)
    for key in ref:
        assert np.array_equal(a[key], b[key]), key
        assert a[key].shape == ref[key].shape, key
    np.testing.assert_allclose(a["y"], np.asarray(ref["y"]), rtol=1e-6, atol=1e-6)

# 2. The whole pipeline on 4 devices and on 1.
frames = T.tiny_frames(5, seed=20)
p4 = T.tiny_pipeline(mesh=four)
p1 = T.tiny_pipeline(mesh=one)
r4 = p4.run(frames)
r1 = p1.run(frames)
assert r4 == r1, "sharded and single-device results differ"
assert sum(len(r["skeletons"]) for r in r4) > 0
print("SHARDED_OK", len(r4), sum(len(r["skeletons"]) for r in r4))
"""


@pytest.mark.slow  # a minute; the detector's 4-device test stays in `make test`
def test_sharded_equals_single_device_with_4_forced_cpu_devices():
    env = dict(os.environ)
    env["XLA_FLAGS"] = (
        env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
    ).strip()
    env["JAX_PLATFORMS"] = "cpu"
    out = subprocess.run(
        [sys.executable, "-c", _SCRIPT.format(here=str(HERE))],
        capture_output=True,
        text=True,
        cwd=REPO,
        env=env,
        timeout=600,
    )
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert "SHARDED_OK 5" in out.stdout


def test_pad_batch_repeats_last_row_and_checks():
    tree = {"a": np.arange(6).reshape(3, 2), "b": np.array([1.0, 2.0, 3.0])}
    p = distributed.pad_batch(tree, 5)
    np.testing.assert_array_equal(p["a"][3:], [[4, 5], [4, 5]])
    np.testing.assert_array_equal(p["b"], [1, 2, 3, 3, 3])
    assert distributed.pad_batch(tree, 3)["a"] is not None
    with pytest.raises(ValueError, match="disagree on the batch size"):
        distributed.pad_batch({"a": np.zeros(2), "b": np.zeros(3)}, 4)
    with pytest.raises(ValueError, match="cannot pad a batch of 3 down to 2"):
        distributed.pad_batch(tree, 2)
    with pytest.raises(ValueError, match="empty batch"):
        distributed.pad_batch({"a": np.zeros((0, 2))}, 2)


def test_process_shard_partitions_round_robin():
    items = list(range(10))
    parts = [distributed.process_shard(items, i, 3) for i in range(3)]
    assert sorted(sum(parts, [])) == items
    assert parts[0] == [0, 3, 6, 9] and parts[2] == [2, 5, 8]
    assert distributed.process_shard(items) == items  # one process here
    with pytest.raises(ValueError, match="bad process index"):
        distributed.process_shard(items, 3, 3)


def test_sharded_map_single_device_matches_vmap_and_checks_args():
    def f(x, s):
        return jax.numpy.cumsum(x) * s

    x = np.random.default_rng(1).normal(size=(7, 4)).astype(np.float32)
    m = distributed.ShardedMap(f, (0, None), per_device=2)
    out = m(x, np.float32(3.0))
    np.testing.assert_allclose(out, np.cumsum(x, axis=1) * 3.0, rtol=1e-5)
    assert out.shape == (7, 4)
    with pytest.raises(ValueError, match="expected 2 arguments"):
        m(x)
    with pytest.raises(ValueError, match="empty batch"):
        m(np.zeros((0, 4), np.float32), np.float32(1))
    with pytest.raises(ValueError, match="in_axes must be 0 or None"):
        distributed.ShardedMap(f, (1, None))
    with pytest.raises(ValueError, match="at least one argument must be batched"):
        distributed.ShardedMap(f, (None, None))
    with pytest.raises(ValueError, match="per_device must be >= 1"):
        distributed.ShardedMap(f, (0, None), per_device=0)
    with pytest.raises(ValueError, match="disagree on the batch size"):
        distributed.ShardedMap(lambda a, b: a + b, (0, 0))(np.zeros(3), np.zeros(4))


def test_initialize_distributed_config_checks():
    assert distributed.initialize_distributed(None) is False
    assert distributed.initialize_distributed({"enabled": False}) is False
    with pytest.raises(ValueError, match="host:port"):
        distributed.initialize_distributed({"enabled": True, "coordinator_address": "host"})
    with pytest.raises(ValueError, match="outside \\[0, 2\\)"):
        distributed.initialize_distributed(
            {"enabled": True, "coordinator_address": "h:1", "num_processes": 2, "process_id": 5}
        )
    with pytest.raises(ValueError, match="num_processes must be >= 1"):
        distributed.initialize_distributed({"enabled": True, "num_processes": -1})


_WORKER = r"""
import json, sys
sys.path.insert(0, {here!r})
from mvpose_jax import distributed, pipeline
rank = int(sys.argv[1])
distributed.initialize_distributed({{"enabled": True, "coordinator_address": {addr!r},
                                     "num_processes": 2, "process_id": rank}})
import jax
assert jax.process_count() == 2 and jax.process_index() == rank
import test_pipeline_e2e as T
pl = T.tiny_pipeline()
ds = pipeline.open_dataset({ann!r})
s = pipeline.run_dataset(pl, ds, {out!r}, progress=False)
print("PROCESS", rank, "FRAMES_RUN", s.frames_run, flush=True)
distributed.barrier("done")
if rank == 0:
    with open({out!r} + "/merged.json", "w") as f:
        json.dump(pipeline.collect_results({out!r}), f)
"""


@pytest.mark.slow
def test_two_processes_with_jax_distributed_equal_one(tmp_path):
    import json
    import socket

    import test_pipeline_e2e as T

    frames = T.tiny_frames(5, seed=50)
    ann = T._write_dataset(tmp_path / "ds", frames)
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    out = tmp_path / "mp"
    script = _WORKER.format(here=str(HERE), addr=f"127.0.0.1:{port}", ann=str(ann), out=str(out))
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", script, str(r)],
            cwd=REPO,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for r in range(2)
    ]
    logs = [p.communicate(timeout=900) for p in procs]
    for p, (o, e) in zip(procs, logs):
        assert p.returncode == 0, o[-2000:] + e[-3000:]
    assert sorted(p.name for p in out.glob("results*.jsonl")) == [
        "results.p0.jsonl",
        "results.p1.jsonl",
    ]
    ran = sorted(int(o.split("FRAMES_RUN")[1].split()[0]) for o, _ in logs)
    assert ran == [2, 3]
    merged = json.loads((out / "merged.json").read_text())
    single = T.tiny_pipeline()
    pipeline_single = tmp_path / "single"
    from mvpose_jax import pipeline

    pipeline.run_dataset(single, pipeline.open_dataset(str(ann)), pipeline_single, progress=False)
    assert merged == pipeline.collect_results(pipeline_single)
