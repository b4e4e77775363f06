"""The shipped prior: the auto-context forest fitted on the shipped chain's skeletons.

    python -m experiments.fit_prior --config=configs/fit_prior.py [--workdir=outputs/fit_prior]

The detector and single-view 3DPS of ``config.pipeline.models`` run over the corpus's fit
rigs (``pipeline.run_dataset`` with the prior and the refinement off, resumable); every
single-view skeleton, in the room frame, is labelled against the 2D truth of its view as the
pipeline's training days are (``pipeline.prior_training_set``); the forest of
``pipeline.prior.forest`` is fitted on them (``pipeline.fit_prior``) and measured on the
validation rigs at the pipeline's operating point (``prior.layer``, ``prior.threshold``).
Writes ``forest.skops`` (+ its sidecar) and ``provenance.json`` to the workdir and, with
``ship_dir``, to the shipped asset folder.
"""

import pathlib
import shlex
import shutil
import sys
import time

import numpy as np

from experiments import cli, runs
from mvpose_jax import __version__, pipeline, stats
from mvpose_jax.data.shards import dataset_paths, read_manifest
from mvpose_jax.files import write_json
from mvpose_jax.pipeline.assets import PROVENANCE_NAME, asset_digest

FOREST_NAME = "forest.skops"
COMMAND = "python -m experiments.fit_prior --config=configs/fit_prior.py"

#: how a training skeleton is labelled (pipeline.prior_training_set).
LABEL_RULE = (
    "positive when its head, neck and both shoulders are PCK@0.2-correct (fraction of the "
    "larger box side) against one clinician annotated in its view "
    "(mvpose_jax.prior.label_skeletons, shoulders side-agnostic)"
)


def split_dataset(config, split: str):
    """The ``split`` rigs of the corpus ``config.data.corpus`` (first ``data.max_frames``)."""
    if not config.data.corpus:
        raise ValueError("fit_prior: no corpus manifest given (set data.corpus)")
    ann, root = dataset_paths(read_manifest(config.data.corpus), split)
    ds = pipeline.open_dataset(str(ann), str(root))
    if config.data.max_frames:
        ds = ds.subset(ds.frame_ids[: int(config.data.max_frames)])
    return ds


def chain_records(pl, dataset, out_dir, *, progress: bool) -> list[dict]:
    """The chain's single-view skeletons of every frame (detector + 3DPS, no prior)."""
    pipeline.run_dataset(pl, dataset, out_dir, progress=progress, prior=False, refine=False)
    wanted = set(dataset.frame_ids)
    return [r for r in pipeline.collect_results(out_dir) if r["frame_id"] in wanted]


def validate(forest, records, dataset, prior_cfg, train_positive_rate: float) -> dict:
    """Accuracy of ``forest`` on the skeletons of ``records`` at the pipeline's operating
    point, with a 95 % bootstrap interval over frames, and at every auto-context layer."""
    x, y, frames = pipeline.prior_training_set(records, dataset)
    probs = forest.predict_all_layers(x)  # (layers, N)
    layer = int(prior_cfg.layer) or forest.test_layer
    thr = float(prior_cfg.threshold)
    correct = (probs[layer - 1] >= thr) == y
    ids = np.unique(frames)  # frames with skeletons: the units of the interval
    hits = np.array([correct[frames == f].sum() for f in ids])
    counts = np.array([(frames == f).sum() for f in ids])
    acc, lo, hi = stats.bootstrap_ratio(hits, counts)
    majority = bool(train_positive_rate >= 0.5)
    kept = probs[layer - 1] >= thr
    return {
        "frames_with_skeletons": int(len(ids)),
        "skeletons": int(len(y)),
        "positive_rate": float(y.mean()),
        "layer": layer,
        "threshold": thr,
        "accuracy": acc,
        "accuracy_ci95": [lo, hi],
        "accuracy_per_layer": np.mean((probs >= thr) == y[None], axis=1).tolist(),
        "majority_baseline": float(np.mean(y == majority)),  # the fit split's majority
        "best_constant": float(max(y.mean(), 1 - y.mean())),  # the val split's own majority
        "kept_share": float(kept.mean()),
        "precision_of_kept": float(y[kept].mean()) if kept.any() else None,
        "recall_of_real": float(kept[y].mean()) if y.any() else None,
    }


def dataset_info(dataset, records, split: str) -> dict:
    """What a split holds: its file, frames, days (one rig each) and failed frames."""
    return {
        "split": split,
        "annotations": str(dataset.source),
        "frames": len(dataset.frame_ids),
        "days": [int(d) for d in dataset.days],
        "failed_frames": sum("error" in r for r in records),
    }


def write_asset(forest, provenance: dict, out_dir) -> pathlib.Path:
    """Writes ``out_dir/forest.skops`` (+ sidecar) and ``out_dir/provenance.json``, adding the
    files' sizes in bytes to ``provenance["files"]``; returns the forest path."""
    path = forest.save(pathlib.Path(out_dir) / FOREST_NAME)
    provenance["files"] = {
        p.name: p.stat().st_size for p in (path, path.with_name(path.name + ".json"))
    }
    write_json(path.with_name(PROVENANCE_NAME), provenance)
    return path


def command_line() -> str:
    """The command that ran this fit (the canonical one when called from Python)."""
    if pathlib.Path(sys.argv[0]).stem == "fit_prior":
        return shlex.join(["python", "-m", "experiments.fit_prior", *sys.argv[1:]])
    return COMMAND


def run_fit_prior(config, workdir: str | None = None) -> dict:
    """Fits, validates and writes the prior (see the module docstring); returns the
    provenance."""
    t0 = time.perf_counter()
    workdir = pathlib.Path(workdir or config.output)
    manifest = read_manifest(config.data.corpus) if config.data.corpus else {}
    fit_ds = split_dataset(config, config.data.fit_split)
    val_ds = split_dataset(config, config.data.val_split)
    pcfg = config.pipeline
    pl = runs.build_pipeline(pcfg)
    progress = bool(pcfg.runner.progress)
    print(f"[fit_prior] chain skeletons of {len(fit_ds)} fit and {len(val_ds)} val frames")
    fit_recs = chain_records(pl, fit_ds, workdir / "fit", progress=progress)
    val_recs = chain_records(pl, val_ds, workdir / "val", progress=progress)
    t_chain = time.perf_counter() - t0
    forest, counts = pipeline.fit_prior(fit_recs, fit_ds, pcfg.prior.forest)
    val = validate(forest, val_recs, val_ds, pcfg.prior, counts["positive_rate"])
    detector_path = pipeline.resolve_asset(pcfg.models.detector)
    pictorial_path = pipeline.resolve_asset(pcfg.models.pictorial)
    provenance = {
        "what": (
            "mvpose_jax.prior.AutoContextForest: P(real) of a single-view skeleton from its "
            "room-frame 3D joints and score, for the detector and pictorial parameters below"
        ),
        "command": command_line(),
        "package_version": __version__,
        "models": {
            "detector": {"path": pcfg.models.detector, "sha256": asset_digest(detector_path)},
            "pictorial": {"path": pcfg.models.pictorial, "sha256": asset_digest(pictorial_path)},
        },
        "data": {
            "corpus": str(config.data.corpus),
            "corpus_seed": manifest.get("seed"),
            "fit": dataset_info(fit_ds, fit_recs, config.data.fit_split)
            | {
                "skeletons": counts["num_skeletons"],
                "frames_with_skeletons": counts["num_frames"],
                "positive_rate": counts["positive_rate"],
            },
            "val": dataset_info(val_ds, val_recs, config.data.val_split),
        },
        "labels": LABEL_RULE,
        "forest": forest.hyperparameters(),
        "validation": val,
        # of this run: the chain's part is ~0 when its results in the workdir were reused
        "seconds_this_run": {"chain": t_chain, "total": time.perf_counter() - t0},
    }
    path = write_asset(forest, provenance, workdir)
    if config.ship_dir:
        ship = pathlib.Path(config.ship_dir)
        ship.mkdir(parents=True, exist_ok=True)
        for name in (FOREST_NAME, FOREST_NAME + ".json", PROVENANCE_NAME):
            shutil.copyfile(path.with_name(name), ship / name)
        print(f"[fit_prior] shipped into {ship}")
    print(format_provenance(provenance))
    return provenance


def format_provenance(p: dict) -> str:
    """The printed summary of a fit."""
    fit, val, v = p["data"]["fit"], p["data"]["val"], p["validation"]
    lo, hi = v["accuracy_ci95"]
    return "\n".join(
        [
            "Prior: auto-context forest on the chain's single-view skeletons",
            f"  fit: {fit['frames']} frames (days {fit['days']}), {fit['skeletons']} "
            f"skeletons, {100 * fit['positive_rate']:.1f}% positive",
            f"  val: {val['frames']} frames (days {val['days']}), {v['skeletons']} "
            f"skeletons, {100 * v['positive_rate']:.1f}% positive",
            f"  val accuracy at layer {v['layer']}, threshold {v['threshold']}: "
            f"{stats.format_ci(v['accuracy'], lo, hi)} % (the fit split's majority class "
            f"{100 * v['majority_baseline']:.1f} %, the val split's "
            f"{100 * v['best_constant']:.1f} %); layers 1..{len(v['accuracy_per_layer'])}: "
            + " / ".join(f"{100 * a:.1f}" for a in v["accuracy_per_layer"]),
            f"  keeps {100 * v['kept_share']:.1f}% of the val skeletons; files: "
            + ", ".join(f"{k} {n / 1e6:.2f} MB" for k, n in p["files"].items()),
        ]
    )


if __name__ == "__main__":
    cli.run_script(
        run_fit_prior, "configs/fit_prior.py", None, "output folder (default: config.output)"
    )
