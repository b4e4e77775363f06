"""The shipped prior and the command that fits it (``experiments/fit_prior.py``): the
pipeline loads it by default, it matches its provenance and the shipped models it was
fitted with, and the command's validation and files are what they say."""

import json
import pathlib
import sys

import numpy as np
import pytest

from configs.loader import load_config
from experiments import fit_prior
from mvpose_jax import pipeline
from mvpose_jax.data.shards import write_manifest
from mvpose_jax.prior import AutoContextForest
from mvpose_jax.skeleton import NUM_JOINTS

REPO = pathlib.Path(__file__).resolve().parents[2]
SHIPPED = REPO / "mvpose_jax" / "assets" / "prior_rgbd"


def _e2e():
    sys.path.insert(0, str(REPO / "tests" / "pipeline"))
    try:
        import test_pipeline_e2e
    finally:
        sys.path.pop(0)
    return test_pipeline_e2e


def test_the_pipeline_loads_the_shipped_prior_by_default():
    cfg = load_config(REPO / "configs" / "pipeline.py")
    path = pathlib.Path(pipeline.resolve_asset(cfg.models.prior))
    assert path == SHIPPED / fit_prior.FOREST_NAME
    forest = AutoContextForest.load(path)  # checks the feature layout and trusted types
    assert forest.n_layers >= cfg.prior.layer and forest.test_layer == cfg.prior.layer
    prov = json.loads((SHIPPED / pipeline.PROVENANCE_NAME).read_text())
    assert prov["forest"] == forest.hyperparameters()
    for name, size in prov["files"].items():
        assert (SHIPPED / name).stat().st_size == size, name
    assert prov["command"].startswith("python -m experiments.fit_prior")
    assert prov["data"]["fit"]["split"] == "fit" and prov["data"]["val"]["split"] == "val"
    v = prov["validation"]
    assert v["accuracy_ci95"][0] <= v["accuracy"] <= v["accuracy_ci95"][1]
    assert v["accuracy"] > v["best_constant"], "the shipped prior does no better than a constant"
    # The pipeline with its default config keeps the shipped prior unless training days fit one.
    T = _e2e()
    smoke = load_config(REPO / "configs" / "pipeline.py", "smoke")
    assert smoke.models.prior == cfg.models.prior
    tiny = T.tiny_pipeline()
    det = tiny.detector_model(), tiny.detector_config
    pl = pipeline.Pipeline(smoke, detector=det, pictorial_params=tiny.pictorial_params)
    assert pl.forest is not None and pl.model_paths["prior"] == str(path)
    assert pl.model_paths["detector"] is None


def test_the_shipped_prior_was_fitted_with_the_shipped_models():
    cfg = load_config(REPO / "configs" / "pipeline.py")
    lines = pipeline.prior_model_mismatch(
        pipeline.resolve_asset(cfg.models.prior),
        detector=pipeline.resolve_asset(cfg.models.detector),
        pictorial=pipeline.resolve_asset(cfg.models.pictorial),
    )
    assert not lines, (
        "the shipped detector or 3DPS parameters changed after the prior was fitted; refit "
        f"it: {fit_prior.COMMAND}\n" + "\n".join(lines)
    )


def test_prior_model_mismatch_names_the_model_that_changed(tmp_path):
    det, ps = tmp_path / "det", tmp_path / "ps.npz"
    (det / "weights").mkdir(parents=True)
    (det / "weights" / "w.bin").write_bytes(b"abc")
    ps.write_bytes(b"xyz")
    forest = tmp_path / "forest.skops"
    (tmp_path / pipeline.PROVENANCE_NAME).write_text(
        json.dumps(
            {
                "models": {
                    "detector": {"path": "d", "sha256": pipeline.asset_digest(det)},
                    "pictorial": {"path": "p", "sha256": pipeline.asset_digest(ps)},
                }
            }
        )
    )
    assert pipeline.prior_model_mismatch(forest, detector=det, pictorial=ps) == []
    (det / "weights" / "w.bin").write_bytes(b"abd")
    (line,) = pipeline.prior_model_mismatch(forest, detector=det, pictorial=ps)
    assert line.startswith(f"detector {det}") and "not the one the prior was fitted with" in line
    # A forest without provenance cannot be checked; a broken one is refused by name.
    assert pipeline.prior_model_mismatch(tmp_path / "x" / "f.skops", detector=det) == []
    (tmp_path / pipeline.PROVENANCE_NAME).write_text("{")
    with pytest.raises(ValueError, match="provenance.json: not valid JSON"):
        pipeline.prior_model_mismatch(forest, detector=det)


def _labelled_records(frames, rng, n_bad=1):
    """Per view one skeleton on the annotated clinician (positive) and ``n_bad`` far off it
    (negative), with room-frame joints that tell them apart."""
    records = []
    for f in frames:
        dets = []
        for v in range(len(f.image_ids)):
            gt = f.persons2d[v][0].keypoints
            for good in [True] + [False] * n_bad:
                uv = gt[:, :2] + (rng.normal(0, 0.5, (NUM_JOINTS, 2)) if good else 60.0)
                room = rng.normal(0, 100, (NUM_JOINTS, 3)) + (1000.0 if good else -1000.0)
                dets.append(
                    {
                        "view": v,
                        "image_id": f.image_ids[v],
                        "keypoints": np.concatenate([uv, np.full((NUM_JOINTS, 1), 0.9)], 1)
                        .ravel()
                        .tolist(),
                        "score": 0.5,
                        "keypoints3D_room": room.ravel().tolist(),
                        "joint_valid": [True] * NUM_JOINTS,
                    }
                )
        records.append({"frame_id": f.frame_id, "detections2d": dets})
    return records


def test_validation_and_the_written_asset(tmp_path):
    T = _e2e()
    rng = np.random.default_rng(0)
    fit_frames, val_frames = T.tiny_frames(6, seed=100), T.tiny_frames(4, seed=200)
    fit_ds = pipeline.open_dataset(str(T._write_dataset(tmp_path / "fit", fit_frames)))
    val_ds = pipeline.open_dataset(str(T._write_dataset(tmp_path / "val", val_frames)))
    cfg = load_config(REPO / "configs" / "fit_prior.py", "smoke").pipeline
    fit_recs, val_recs = _labelled_records(fit_frames, rng), _labelled_records(val_frames, rng, 2)
    forest, counts = pipeline.fit_prior(fit_recs, fit_ds, cfg.prior.forest)
    assert counts["num_skeletons"] == 6 * 3 * 2 and counts["positive_rate"] == 0.5
    v = fit_prior.validate(forest, val_recs, val_ds, cfg.prior, counts["positive_rate"])
    x, y, _ = pipeline.prior_training_set(val_recs, val_ds)
    p = forest.predict_proba(x, layer=cfg.prior.layer)
    assert v["skeletons"] == 4 * 3 * 3 and v["frames_with_skeletons"] == 4
    assert v["accuracy"] == pytest.approx(np.mean((p >= cfg.prior.threshold) == y))
    assert v["accuracy"] == 1.0  # the room positions separate the classes
    assert v["positive_rate"] == pytest.approx(1 / 3) and v["best_constant"] == pytest.approx(2 / 3)
    assert v["majority_baseline"] == pytest.approx(1 / 3)  # the fit split's tie says "real"
    assert len(v["accuracy_per_layer"]) == forest.n_layers
    prov = {"models": {}, "validation": v}
    path = fit_prior.write_asset(forest, prov, tmp_path / "asset")
    assert path.name == fit_prior.FOREST_NAME
    saved = json.loads((path.parent / pipeline.PROVENANCE_NAME).read_text())
    assert saved["files"] == {
        n: (path.parent / n).stat().st_size for n in (path.name, path.name + ".json")
    }
    np.testing.assert_array_equal(
        AutoContextForest.load(path).predict_all_layers(x), forest.predict_all_layers(x)
    )


def test_splits_come_from_the_corpus_manifest(tmp_path):
    T = _e2e()
    frames = T.tiny_frames(3, seed=300)
    full = pipeline.open_dataset(str(T._write_dataset(tmp_path / "c" / "fit", frames)))
    write_manifest(
        tmp_path / "c" / "corpus.json",
        {
            "splits": {},
            "shards": [],
            "datasets": [
                {"split": "fit", "annotations": "fit/annotations/mvor.json", "root": "fit"}
            ],
        },
    )
    cfg = load_config(REPO / "configs" / "fit_prior.py")
    cfg.data.corpus = str(tmp_path / "c" / "corpus.json")
    cfg.data.max_frames = 2
    ds = fit_prior.split_dataset(cfg, "fit")
    assert len(full) == 3 and ds.frame_ids == full.frame_ids[:2]
    with pytest.raises(ValueError, match=r"no 'val' dataset \(has \['fit'\]\)"):
        fit_prior.split_dataset(cfg, "val")
    cfg.data.corpus = ""
    with pytest.raises(ValueError, match="set data.corpus"):
        fit_prior.split_dataset(cfg, "fit")
    with pytest.raises(ValueError, match="unknown variant"):
        load_config(REPO / "configs" / "fit_prior.py", "nope")
