"""Training and evaluation of the part detector: the jitted data-parallel step and the loop."""

from __future__ import annotations

import json
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from absl import logging
from flax import nnx
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P
from tqdm import tqdm

from mvpose_jax.data.mvor import load_mvor
from mvpose_jax.data.shards import dataset_paths, load_split_shards, read_manifest
from mvpose_jax.detector.calibration import (
    apply_calibration,
    expected_calibration_error,
    fit_calibration,
    peak_events,
)
from mvpose_jax.detector.checkpoint import (
    TrainCheckpoints,
    export_detector,
    load_detector,
    warm_start_detector,
)
from mvpose_jax.detector.data import (
    BatchIterator,
    DetectorData,
    Prefetcher,
    data_from_mvor,
    data_from_shards,
)
from mvpose_jax.detector.evaluation import (
    evaluate_pck,
    image_logits,
    original_keypoints,
)
from mvpose_jax.detector.model import create_detector, output_shape
from mvpose_jax.detector.state import (
    abstract_train_state,
    config_to_dict,
    init_train_state,
    make_optimizer,
)
from mvpose_jax.detector.targets import (
    DEFAULT_LIMB_WIDTH,
    batch_limb_targets,
    batch_targets,
    detector_loss,
    sample_negatives,
)
from mvpose_jax.detector.torch_import import load_torchvision_weights
from mvpose_jax.files import write_json
from mvpose_jax.skeleton import PCK_GROUPS


def make_mesh(devices=None) -> jax.sharding.Mesh:
    """A 1-D ``("data",)`` mesh over ``devices`` (default: all)."""
    devices = jax.devices() if devices is None else list(devices)
    return jax.sharding.Mesh(np.array(devices), ("data",))


_STEP_CACHE: dict = {}


def make_train_step(graphdef, config, mesh: jax.sharding.Mesh):
    """The jitted step (cached per graphdef, config and mesh, so it compiles once).

    The jitted step ``(state, images, keypoints) -> (state, metrics)``.

    ``images`` (B, H, W, C) float32 normalised inputs and ``keypoints`` (B, P, J, 3) in
    network-input pixels are sharded over the mesh's "data" axis; B must be a multiple of
    the number of devices. The negative-sampling key of step ``t`` is
    ``fold_in(key(rng), t)``.
    """
    cache_key = (
        graphdef,
        json.dumps(config_to_dict(config), sort_keys=True),
        tuple(d.id for d in mesh.devices.flat),
    )
    if cache_key in _STEP_CACHE:
        return _STEP_CACHE[cache_key]
    tx = make_optimizer(config)
    radius, neg_ratio = float(config.train.radius), float(config.train.neg_ratio)
    locref_weight = float(config.train.locref_weight)
    limbs = bool(config.model.get("limb_fields", False))
    limb_weight = float(config.train.get("limb_weight", 1.0))
    limb_width = float(config.train.get("limb_width", DEFAULT_LIMB_WIDTH))
    repl = NamedSharding(mesh, P())

    def step_fn(state, images, keypoints, data_state):
        out_hw = output_shape(images.shape[1], images.shape[2])
        targets, loc_t = batch_targets(keypoints, out_hw, radius)
        key = jax.random.fold_in(jax.random.wrap_key_data(state["rng"]), state["step"])
        weights = sample_negatives(key, targets, neg_ratio)
        limb_t = batch_limb_targets(keypoints, out_hw, limb_width) if limbs else None

        def loss_fn(params):
            model = nnx.merge(graphdef, params, state["batch_stats"], copy=True)
            outputs = model(images)
            loss, metrics = detector_loss(
                outputs, targets, loc_t, weights, locref_weight, limb_t, limb_weight
            )
            return loss, (metrics, nnx.state(model, nnx.BatchStat))

        (loss, (metrics, new_bs)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            state["params"]
        )
        updates, opt_state = tx.update(grads, state["opt_state"], state["params"])
        params = optax.apply_updates(state["params"], updates)
        new_state = dict(
            state,
            params=params,
            batch_stats=new_bs,
            opt_state=opt_state,
            step=state["step"] + 1,
            data=data_state,
        )
        metrics = dict(metrics, loss=loss, grad_norm=optax.tree.norm(grads))
        return new_state, metrics

    jitted = jax.jit(step_fn, donate_argnums=0, out_shardings=(repl, repl))
    batch_sharding = NamedSharding(mesh, P("data"))
    n_dev = mesh.devices.size

    def step(state, images, keypoints, data_state=None):
        """One step; ``data_state`` ({"epoch", "position"} after this batch) is stored in the
        new state (default: unchanged)."""
        _check_batch(images, keypoints, n_dev)
        images = jax.device_put(np.asarray(images, np.float32), batch_sharding)
        keypoints = jax.device_put(np.asarray(keypoints, np.float32), batch_sharding)
        if data_state is None:
            data_state = state["data"]
        data_state = jax.device_put(
            {k: jnp.asarray(v, jnp.int32) for k, v in data_state.items()}, repl
        )
        return jitted(state, images, keypoints, data_state)

    _STEP_CACHE[cache_key] = step
    return step


def _check_batch(images, keypoints, n_dev: int) -> None:
    """A training batch's shapes: (B, H, W, C) images and (B, P, J, 3) keypoints, B a
    multiple of the mesh's devices."""
    if images.ndim != 4 or keypoints.ndim != 4 or images.shape[0] != keypoints.shape[0]:
        raise ValueError(
            f"train step: images must be (B, H, W, C) and keypoints (B, P, J, 3) "
            f"with one B, got {images.shape} and {keypoints.shape}"
        )
    if images.shape[0] % n_dev:
        raise ValueError(
            f"train step: batch size {images.shape[0]} is not a multiple of the "
            f"{n_dev} devices of the mesh"
        )


def replicate(state, mesh):
    return jax.device_put(state, NamedSharding(mesh, P()))


def _eval_graphdef(graphdef, state):
    model = nnx.merge(graphdef, state["params"], state["batch_stats"])
    model.eval()
    return nnx.split(model, nnx.Param, nnx.BatchStat)[0]


def _to_float(x):
    return float(np.asarray(jax.device_get(x)))


def train(
    config,
    workdir,
    train_data: DetectorData,
    val_data: DetectorData | None = None,
    *,
    stop_at_step: int | None = None,
    mesh=None,
    init_model=None,
    progress: bool = True,
) -> dict:
    """Trains (or resumes) a detector; returns the last logged train and validation metrics.

    Writes ``<workdir>/metrics.jsonl`` (one JSON object per logged step / evaluation),
    ``<workdir>/checkpoints/`` (full states every ``train.ckpt_every`` steps and at the end)
    and ``<workdir>/export/`` (weights only) when the run reaches ``train.steps``.

    Args:
      config: the detector config (``configs/detector.py``).
      workdir: output directory; an existing checkpoint there is resumed.
      train_data, val_data: samples (see :func:`mvpose_jax.detector.data.data_from_mvor`).
      stop_at_step: stop (after checkpointing) at this step without changing the schedule —
        what an interrupted run would have done.
      mesh: device mesh (default: all devices).
      init_model: a model to start from (e.g. with imported torchvision weights); ignored
        when resuming.
      progress: show a tqdm progress bar.
    """
    workdir = pathlib.Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    mesh = make_mesh() if mesh is None else mesh
    total = int(config.train.steps)
    stop = total if stop_at_step is None else min(int(stop_at_step), total)
    ckpts = TrainCheckpoints(workdir / "checkpoints", max_to_keep=int(config.train.max_to_keep))
    graphdef, state = _start_state(config, ckpts, mesh, init_model)
    step_fn = make_train_step(graphdef, config, mesh)
    it = _batches(config, train_data, state)
    start = int(jax.device_get(state["step"]))
    last_train, last_val = {}, {}
    log_every, eval_every = int(config.train.log_every), int(config.train.eval_every)
    ckpt_every = int(config.train.ckpt_every)
    bar = tqdm(total=stop, initial=start, disable=not progress, desc="detector", leave=False)
    t0 = time.time()
    with (workdir / "metrics.jsonl").open("a") as log:
        data_wait = 0.0
        for step in range(start + 1, stop + 1):
            tw = time.time()
            images, kps = it.next()
            data_wait += time.time() - tw
            state, m = step_fn(state, images, kps, it.state())
            bar.update(1)
            if step % log_every == 0 or step == stop:
                last_train = {k: _to_float(v) for k, v in m.items()}
                last_train.update(step=step, time_s=time.time() - t0, data_wait_s=data_wait)
                _log(log, {"kind": "train", **last_train})
                bar.set_postfix(loss=f"{last_train['loss']:.4f}")
            if val_data is not None and (step % eval_every == 0 or step == total):
                last_val = _validate(graphdef, state, val_data, config)
                _log(
                    log,
                    {"kind": "val", "step": step, **{f"pck/{k}": v for k, v in last_val.items()}},
                )
            if step % ckpt_every == 0 or step == stop:
                ckpts.save(step, state, config)
    bar.close()
    if isinstance(it, Prefetcher):
        it.close()
    ckpts.close()
    if stop == total:
        model = nnx.merge(graphdef, state["params"], state["batch_stats"])
        model.eval()
        export_detector(model, config, workdir / "export")
    return {"train": last_train, "val": last_val, "step": stop}


def _validate(graphdef, state, val_data: DetectorData, config) -> dict:
    """Per-part peak PCK of the current state on the validation images (eval mode)."""
    return evaluate_pck(
        _eval_graphdef(graphdef, state),
        state["params"],
        state["batch_stats"],
        val_data,
        config.data.modality,
        depth_norm=config.data.get("depth_norm", "metres"),
    )


def _start_state(config, ckpts: TrainCheckpoints, mesh, init_model):
    """(graphdef, replicated state): the newest checkpoint that restores, else a fresh state."""
    graphdef, state = init_train_state(config, init_model)
    repl = NamedSharding(mesh, P())
    step0, restored = ckpts.restore_latest(abstract_train_state(config), config, sharding=repl)
    if restored is not None:
        state = restored
        logging.info("resumed from step %d", step0)
    return graphdef, replicate(state, mesh)


def _batches(config, train_data: DetectorData, state):
    """The training batches (prefetched when ``train.prefetch`` > 0), continuing from the
    data-order state stored in ``state``."""
    data_state = jax.device_get(state["data"])
    crop = tuple(int(c) for c in config.data.get("crop", (0, 0)))
    it = BatchIterator(
        train_data,
        int(config.train.batch_size),
        int(config.seed) + 1,
        config.aug,
        config.data.modality,
        int(data_state["epoch"]),
        int(data_state["position"]),
        crop=crop if min(crop) > 0 else None,
        scale=float(config.data.scale),
        depth_norm=config.data.get("depth_norm", "metres"),
    )
    depth = int(config.train.get("prefetch", 0))
    return Prefetcher(it, depth) if depth > 0 else it


def _log(log, record: dict) -> None:
    log.write(json.dumps(record) + "\n")
    log.flush()


def read_metrics(workdir) -> list[dict]:
    """The records of ``<workdir>/metrics.jsonl``."""
    path = pathlib.Path(workdir) / "metrics.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _split_frames(days, val_days, val_fraction: float) -> tuple[list[int], list[int]]:
    """(train indices, validation indices) of frames given each frame's recording day: by
    day, or by a final fraction when the dataset has a single day. ``val_days`` may use -1
    for the last day."""
    days = [int(d) for d in days]
    uniq = sorted(set(days))
    if not uniq:
        raise ValueError("split_frames: no frames")
    if len(uniq) == 1:
        n_val = max(1, int(round(len(days) * float(val_fraction))))
        if n_val >= len(days):
            raise ValueError(
                f"split_frames: {len(days)} frames cannot give a validation fraction "
                f"of {val_fraction} and a training set"
            )
        idx = list(range(len(days)))
        return idx[:-n_val], idx[-n_val:]
    val = {uniq[d] if d < 0 else d for d in val_days}
    unknown = val - set(uniq)
    if unknown:
        raise ValueError(
            f"split_frames: validation days {sorted(unknown)} not in the dataset's days {uniq}"
        )
    tr = [i for i, d in enumerate(days) if d not in val]
    va = [i for i, d in enumerate(days) if d in val]
    if not tr:
        raise ValueError(f"split_frames: every day {uniq} is a validation day")
    return tr, va


class _Subset:
    def __init__(self, ds, indices):
        self.ds, self.indices = ds, list(indices)

    def __len__(self):
        return len(self.indices)

    def __getitem__(self, i):
        return self.ds[self.indices[i]]


def format_pck_table(rows: dict[str, dict]) -> str:
    """A paper-style PCK table (percent), one row per model."""
    cols = list(PCK_GROUPS) + ["mean"]
    lines = [f"{'model':<16}" + "".join(f"{c:>8}" for c in cols)]
    for name, pck in rows.items():
        lines.append(f"{name:<16}" + "".join(f"{100 * pck[c]:8.1f}" for c in cols))
    return "\n".join(lines)


def _load_splits(config):
    """(training data, validation data, description) of ``config.data``.

    With ``data.corpus`` (a corpus manifest, :mod:`mvpose_jax.data.synthetic.corpus`): the
    training shards, and the corpus's ``val`` split (rigs and rooms never used for
    training) at ``data.scale``. Otherwise one MVOR-layout dataset (its ``data.days``, or
    every day) split by day.
    """
    kw = dict(
        scale=float(config.data.scale),
        modality=config.data.modality,
        max_persons=int(config.data.max_persons),
    )
    max_frames = int(config.data.max_frames)
    if config.data.get("corpus", ""):
        manifest = read_manifest(config.data.corpus)
        if not any(d["split"] == "val" for d in manifest.get("datasets", [])):
            raise ValueError(
                f"train_and_evaluate: corpus {config.data.corpus} has no held-out 'val' rigs; "
                "validation must use rigs never seen in training"
            )
        shard = load_split_shards(manifest, "train")
        train_data = data_from_shards(shard, config.data.modality)
        ann, root = dataset_paths(manifest, "val")
        val_ds = load_mvor(ann, root=root)
        n_val = len(val_ds) if max_frames <= 0 else max(1, max_frames // 2)
        val_data = data_from_mvor(val_ds, max_frames=n_val, **kw)
        rigs = int(len(np.unique(shard.rigs)))
        return train_data, val_data, f"corpus {config.data.corpus} ({rigs} training rigs)"
    if not config.data.annotations:
        raise ValueError(
            "train_and_evaluate: set config.data.corpus (a corpus manifest) or "
            "config.data.annotations (an MVOR-layout JSON)"
        )
    ds = load_mvor(config.data.annotations, root=config.data.root or None)
    keep = [int(d) for d in config.data.get("days", ())]
    if keep:
        missing = sorted(set(keep) - set(ds.days))
        if missing:
            raise ValueError(
                f"train_and_evaluate: data.days {missing} not in {config.data.annotations}, "
                f"whose days are {list(ds.days)}"
            )
        ds = ds.split(keep)
    days = [ds.day_of(f) for f in ds.frame_ids]
    tr, va = _split_frames(days, tuple(config.data.val_days), config.data.val_fraction)
    if max_frames > 0:
        tr = tr[:max_frames]
        va = va[: max(1, max_frames // 2)]
    return (
        data_from_mvor(_Subset(ds, tr), **kw),
        data_from_mvor(_Subset(ds, va), **kw),
        f"dataset {config.data.annotations} (validation days {tuple(config.data.val_days)})",
    )


def _initial_model(config):
    """The model a fresh run starts from: ``model.init_from`` (a weights-only export of the
    same backbone; heads the export lacks, e.g. the limb head, start from their
    initialisation: :func:`~mvpose_jax.detector.checkpoint.warm_start_detector`) or
    ``model.init_torchvision`` weights, else None (random init)."""
    if config.model.get("init_from", ""):
        model, new = warm_start_detector(config, config.model.init_from)
        if new:
            logging.info("warm start from %s: new terms %s", config.model.init_from, new)
        model.train()
        return model
    if config.model.init_torchvision:
        return load_torchvision_weights(create_detector(config), config.model.init_torchvision)
    return None


def _calibrate_export(config, workdir, val_data: DetectorData) -> dict:
    """Fits the score calibration on the validation images and rewrites the export with it.

    Returns:
      dict with the fitted ``calibration`` and the validation ECE before and after.
    """
    export = pathlib.Path(workdir) / "export"
    model, stored = load_detector(export)
    graphdef, params, batch_stats = nnx.split(model, nnx.Param, nnx.BatchStat)
    depth_norm = config.data.get("depth_norm", "metres")
    logits = image_logits(
        graphdef, params, batch_stats, val_data, config.data.modality, depth_norm=depth_norm
    )
    radius = float(config.train.radius) / float(config.data.scale)
    peak, hit = peak_events(logits, original_keypoints(val_data), val_data.scale, radius)
    try:
        cal = fit_calibration(peak, hit)
    except ValueError as e:  # e.g. a smoke run whose peaks rank nothing yet
        logging.warning("score calibration not fitted: %s", e)
        return {"calibration": None, "error": str(e), "val_events": int(hit.size)}
    before = expected_calibration_error(apply_calibration(peak, (1.0, 0.0)), hit)
    after = expected_calibration_error(apply_calibration(peak, cal), hit)
    with stored.unlocked():
        stored.model.calibration = cal
    calibrated = create_detector(stored)
    nnx.update(calibrated, nnx.state(model))
    calibrated.eval()
    export_detector(calibrated, stored, export)
    return {
        "calibration": list(cal),
        "val_ece_raw": before,
        "val_ece": after,
        "val_events": int(hit.size),
    }


def train_and_evaluate(
    config, workdir, *, stop_at_step: int | None = None, progress: bool = True
) -> dict:
    """Trains a detector, validates it on held-out rigs (or days) and calibrates its scores.

    Data: see :func:`_load_splits` (``data.corpus`` or ``data.annotations``). Starts from
    ``model.init_from`` / ``model.init_torchvision`` when set (ignored when resuming),
    trains with :func:`train`, and, once the run reaches ``train.steps``, fits the score
    calibration on the validation images (:func:`_calibrate_export`). Writes
    ``<workdir>/metrics.json`` (validation per-part peak PCK, calibration, last training
    metrics, config).
    """
    train_data, val_data, source = _load_splits(config)
    logging.info(
        "detector data: %d training and %d validation images from %s",
        len(train_data),
        len(val_data),
        source,
    )
    out = train(
        config,
        workdir,
        train_data,
        val_data,
        stop_at_step=stop_at_step,
        init_model=_initial_model(config),
        progress=progress,
    )
    result = {
        "val_pck": out["val"],
        "train": out["train"],
        "step": out["step"],
        "num_train_images": len(train_data),
        "num_val_images": len(val_data),
        "data": source,
        "config": config_to_dict(config),
    }
    if out["step"] == int(config.train.steps):
        result["calibration"] = _calibrate_export(config, workdir, val_data)
    write_json(pathlib.Path(workdir, "metrics.json"), result, indent=2)
    return result
