"""Scale-out of per-frame inference: devices of one host, and several hosts."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

DATA_AXIS = "data"


def initialize_distributed(config=None) -> bool:
    """Starts multi-process JAX when configured; returns True when it did.

    Args:
      config: a mapping (e.g. ``config.distributed`` of ``configs/pipeline.py``) with
        ``enabled`` (bool) and optionally ``coordinator_address`` ("host:port"),
        ``num_processes``, ``process_id``, ``local_device_ids`` and ``cpu_collectives``
        (the CPU collectives backend, "gloo" by default). Empty or zero values are
        left to ``jax.distributed.initialize``'s cluster auto-detection (SLURM, TPU pods, ...).
        None or ``enabled = False`` does nothing.

    Raises:
      ValueError: on inconsistent values (process_id outside [0, num_processes), a
        coordinator address without a port).
    """
    if config is None or not config.get("enabled", False):
        return False
    addr = config.get("coordinator_address") or None
    nproc = config.get("num_processes") or None
    pid = config.get("process_id")
    pid = None if pid is None or (isinstance(pid, int) and pid < 0) else pid
    local = config.get("local_device_ids") or None
    if addr is not None and ":" not in str(addr):
        raise ValueError(f"distributed.coordinator_address must be 'host:port', got {addr!r}")
    if nproc is not None and int(nproc) < 1:
        raise ValueError(f"distributed.num_processes must be >= 1, got {nproc}")
    if pid is not None and nproc is not None and not 0 <= int(pid) < int(nproc):
        raise ValueError(f"distributed.process_id {pid} is outside [0, {nproc})")
    if jax.distributed.is_initialized():
        return True
    # CPU processes need a collectives backend for the barrier; harmless on accelerators.
    jax.config.update(
        "jax_cpu_collectives_implementation", config.get("cpu_collectives", "gloo") or "gloo"
    )
    jax.distributed.initialize(
        coordinator_address=addr, num_processes=nproc, process_id=pid, local_device_ids=local
    )
    return True


def process_shard(
    items: Sequence, process_index: int | None = None, process_count: int | None = None
) -> list:
    """The items of this process: ``items[process_index::process_count]``.

    Round-robin rather than contiguous blocks so that frames of every day (and hence of
    similar cost) spread evenly over the processes.
    """
    pi = jax.process_index() if process_index is None else int(process_index)
    pc = jax.process_count() if process_count is None else int(process_count)
    if pc < 1 or not 0 <= pi < pc:
        raise ValueError(f"process_shard: bad process index {pi} of {pc}")
    return list(items)[pi::pc]


def barrier(name: str) -> None:
    """Blocks until every process reaches the barrier ``name`` (no-op with one process)."""
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices(name)


def data_mesh(devices: Sequence[jax.Device] | None = None) -> jax.sharding.Mesh:
    """A 1-D mesh with axis ``"data"`` over ``devices`` (default: this process's devices)."""
    devices = list(jax.local_devices() if devices is None else devices)
    if not devices:
        raise ValueError("data_mesh: no devices")
    return jax.make_mesh((len(devices),), (DATA_AXIS,), devices=devices)


def pad_batch(tree: Any, size: int) -> Any:
    """Pads every leaf of ``tree`` along axis 0 to ``size`` by repeating the last row.

    Repeating a real example (rather than zeros) keeps padded rows numerically harmless for
    functions that divide or take logs.
    """
    leaves = jax.tree.leaves(tree)
    if not leaves:
        return tree
    n = {int(np.shape(x)[0]) for x in leaves}
    if len(n) != 1:
        raise ValueError(f"pad_batch: leaves disagree on the batch size: {sorted(n)}")
    (n,) = n
    if n == 0:
        raise ValueError("pad_batch: empty batch")
    if size < n:
        raise ValueError(f"pad_batch: cannot pad a batch of {n} down to {size}")

    def pad(x):
        x = np.asarray(x)
        if size == n:
            return x
        reps = np.repeat(x[-1:], size - n, axis=0)
        return np.concatenate([x, reps], axis=0)

    return jax.tree.map(pad, tree)


@dataclasses.dataclass
class ShardedMap:
    """``jax.vmap(fn)`` over a batch whose leading axis is split across a device mesh.

    The batch is cut into calls of ``num_devices * per_device`` examples (the last one padded
    by repeating its final example); in each call every device runs the same program on its
    ``per_device`` examples. Every example therefore goes through a program of one fixed
    shape whatever the number of devices, the batch size or the example's neighbours, so the
    results are the same on 1 device as on many, and one compilation serves every batch.

    Args:
      fn: a pure, jittable function of one example. Its positional arguments are pytrees of
        arrays; those marked 0 in ``in_axes`` carry a leading batch axis in the call, those
        marked None are shared by all examples (replicated on every device: model
        parameters, a rig). Outputs are pytrees of arrays; each gets the batch axis.
      in_axes: per positional argument, 0 (batched) or None (shared).
      mesh: the device mesh (default: :func:`data_mesh` over this process's devices).
      per_device: examples per device per call. 1 makes results exactly independent of the
        batch composition; larger values amortise dispatch for small examples.

    Calling it with host or device arrays returns host NumPy arrays of the true batch size.
    """

    fn: Callable
    in_axes: tuple
    mesh: jax.sharding.Mesh | None = None
    per_device: int = 1

    def __post_init__(self):
        if any(a not in (0, None) for a in self.in_axes):
            raise ValueError(f"ShardedMap: in_axes must be 0 or None, got {self.in_axes}")
        if all(a is None for a in self.in_axes):
            raise ValueError("ShardedMap: at least one argument must be batched (in_axes 0)")
        if int(self.per_device) < 1:
            raise ValueError(f"ShardedMap: per_device must be >= 1, got {self.per_device}")
        if self.mesh is None:
            self.mesh = data_mesh()
        self.num_devices = int(self.mesh.devices.size)
        self.call_size = self.num_devices * int(self.per_device)
        specs = tuple(P(DATA_AXIS) if a == 0 else P() for a in self.in_axes)
        self._in_shardings = tuple(NamedSharding(self.mesh, s) for s in specs)
        vm = jax.vmap(self.fn, in_axes=self.in_axes)
        self._mapped = jax.jit(
            jax.shard_map(
                vm, mesh=self.mesh, in_specs=specs, out_specs=P(DATA_AXIS), check_vma=False
            )
        )

    def __call__(self, *args):
        if len(args) != len(self.in_axes):
            raise ValueError(f"ShardedMap: expected {len(self.in_axes)} arguments, got {len(args)}")
        batched = [a for a, ax in zip(args, self.in_axes) if ax == 0]
        sizes = {int(np.shape(x)[0]) for a in batched for x in jax.tree.leaves(a)}
        if len(sizes) != 1:
            raise ValueError(
                f"ShardedMap: batched arguments disagree on the batch size: {sorted(sizes)}"
            )
        (n,) = sizes
        if n == 0:
            raise ValueError("ShardedMap: empty batch")
        host = [jax.device_get(a) if ax == 0 else None for a, ax in zip(args, self.in_axes)]
        shared = [
            jax.device_put(a, sh) if ax is None else None
            for a, ax, sh in zip(args, self.in_axes, self._in_shardings)
        ]
        outs = []
        for start in range(0, n, self.call_size):
            stop = min(n, start + self.call_size)
            placed = []
            for a, ax, sh, rep in zip(host, self.in_axes, self._in_shardings, shared):
                if ax == 0:
                    chunk = jax.tree.map(lambda x, i=start, j=stop: np.asarray(x)[i:j], a)
                    placed.append(jax.device_put(pad_batch(chunk, self.call_size), sh))
                else:
                    placed.append(rep)
            out = self._mapped(*placed)
            outs.append(
                jax.tree.map(lambda x, m=stop - start: np.asarray(jax.device_get(x))[:m], out)
            )
        if len(outs) == 1:
            return outs[0]
        return jax.tree.map(lambda *xs: np.concatenate(xs, axis=0), *outs)


def stack_trees(trees: Sequence[Any]) -> Any:
    """Stacks a list of equally-shaped pytrees along a new leading axis (host NumPy)."""
    if not trees:
        raise ValueError("stack_trees: nothing to stack")
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *trees)


def unstack_tree(tree: Any, n: int) -> list:
    """The inverse of :func:`stack_trees`: ``n`` pytrees from one with a leading axis ``n``."""
    return [jax.tree.map(lambda x, i=i: x[i], tree) for i in range(n)]


def replicate(tree: Any, mesh: jax.sharding.Mesh) -> Any:
    """Places a pytree on every device of ``mesh`` (fully replicated)."""
    return jax.device_put(tree, NamedSharding(mesh, P()))


__all__ = [
    "DATA_AXIS",
    "ShardedMap",
    "barrier",
    "data_mesh",
    "initialize_distributed",
    "pad_batch",
    "process_shard",
    "replicate",
    "stack_trees",
    "unstack_tree",
]
