"""``python -m experiments.protocol``: the paper's protocol on an annotated MVOR-layout
dataset in one command (fine-tune, learn, fit, test), on a tiny rendered dataset of three
days with the ``:smoke`` budgets.

Covered: the whole command end to end (metrics, models that ``run_pipeline`` loads);
a run stopped between stages continues without redoing what it finished; the folds'
errors (unknown days, overlaps, no validation day); training days without 2D or 3D truth;
the per-camera report of missing views and depth; the pipeline's ``coco_keypoints`` scored
by MVOR's own script (skipped when ``../shared/mvor_tools`` is absent) equal to ``pck2d``.
"""

from __future__ import annotations

import json
import pathlib
import re
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from configs.loader import load_config
from experiments import protocol
from mvpose_jax import evaluate
from mvpose_jax.data.synthetic import generate_dataset
from mvpose_jax.data.synthetic.config import get_config as synthetic_config

REPO = pathlib.Path(__file__).resolve().parents[2]
MVOR_SCRIPT = REPO.parent / "shared" / "mvor_tools" / "eval_pck_2dpose.py"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> pathlib.Path:
    """Three recording days of two frames each (160 x 120 smoke renders)."""
    cfg = synthetic_config("smoke")
    cfg.frames, cfg.days, cfg.seed = 6, 3, 5
    cfg.people.count_probs = (0.0, 0.5, 0.5)
    return pathlib.Path(generate_dataset(tmp_path_factory.mktemp("rec"), cfg, progress=False))


def _config(ann, **data):
    cfg = load_config(REPO / "configs" / "protocol.py", "smoke")
    # decode every root state: at 160 x 120 the shipped models' operating point keeps no
    # skeleton, and these tests check the protocol's bookkeeping, not its accuracy
    cfg.pipeline.pictorial.threshold = -1e9
    cfg.data.annotations = str(ann)
    cfg.data.train_days = data.pop("train_days", (1, 2))
    cfg.data.test_days = data.pop("test_days", (3,))
    for k, v in data.items():
        cfg.data[k] = v
    return cfg


@pytest.fixture(scope="module")
def finished(dataset, tmp_path_factory):
    """(workdir, metrics, detector metrics mtime before the resumed run) of a run stopped
    after its detector stage and then run again to the end."""
    work = tmp_path_factory.mktemp("protocol")
    cfg = _config(dataset)
    cfg.protocol.stop_after = "detector"
    with pytest.raises(SystemExit, match="stopped after stage 'detector'"):
        protocol.run_protocol(cfg, str(work))
    det_metrics = work / "fold_test3" / "detector" / "metrics.json"
    assert det_metrics.is_file() and not (work / "models" / "pictorial_rgbd").exists()
    before = det_metrics.stat().st_mtime_ns
    cfg.protocol.stop_after = ""
    metrics = protocol.run_protocol(cfg, str(work))
    return work, metrics, before


def test_protocol_end_to_end(finished):
    work, metrics, _ = finished
    saved = json.loads((work / "metrics.json").read_text())
    assert saved["test_days"] == [3] and set(saved["runs"]) == set(protocol.RUNS)
    for run in saved["runs"].values():
        assert set(run["pck"]) == {"Head", "Shou", "Hip", "Elbo", "Wris", "mean"}
        est, lo, hi = run["pck_interval"]["mean"]
        assert lo <= est <= hi and run["persons"] > 0
        assert 0.0 <= run["ap3d"] <= 1.0
    for name in ("adapted - shipped", "adapted - detector", "detector - shipped"):
        d = saved["differences"][name]
        est, lo, hi = d["pck"]["mean"]
        assert lo <= est <= hi
    # The pooled PCK is the runs' own: the single fold's pipeline metrics agree.
    fold = saved["folds"][0]
    for r, run in saved["runs"].items():
        assert run["pck"]["mean"] == pytest.approx(fold["runs"][r]["pck2d"]["mean"])
    assert set(fold["stage_seconds"]) == set(protocol.STAGES)
    models = work / "models"
    for sub in ("detector_rgbd/config.json", "pictorial_rgbd/params.json", "part_lengths.json"):
        assert (models / sub).is_file(), sub
    meta = json.loads((models / "pictorial_rgbd" / "params.json").read_text())["metadata"]
    assert meta["fit_days"] == [1] and meta["val_days"] == [2]
    assert meta["chosen"] == max(meta["val_pck"], key=meta["val_pck"].get)
    assert "--config.models.detector=" in fold["run_pipeline_overrides"]


def test_adapted_models_load_in_run_pipeline(finished, dataset):
    from mvpose_jax import pipeline

    work, _, _ = finished
    cfg = load_config(REPO / "configs" / "pipeline.py", "smoke")
    cfg.models.detector = str(work / "models" / "detector_rgbd")
    cfg.models.pictorial = str(work / "models" / "pictorial_rgbd")
    cfg.refine.part_lengths = tuple(
        json.loads((work / "models" / "part_lengths.json").read_text())["part_lengths_mm"]
    )
    pl = pipeline.Pipeline(cfg)
    ds = pipeline.open_dataset(str(dataset), days=(3,))
    out = pl.run([pipeline.load_frame(ds, ds.frame_ids[0])], prior=False)
    assert out[0]["frame_id"] == ds.frame_ids[0]
    adapted = json.loads((work / "models" / "pictorial_rgbd" / "params.json").read_text())
    assert pl.pictorial_params.config.threshold == pytest.approx(adapted["config"]["threshold"])


def test_resume_keeps_finished_stages(finished, dataset):
    work, metrics, before = finished
    det_metrics = work / "fold_test3" / "detector" / "metrics.json"
    assert det_metrics.stat().st_mtime_ns == before  # not trained again
    stamps = {
        p: p.stat().st_mtime_ns
        for p in [det_metrics, work / "models" / "pictorial_rgbd" / "params.npz"]
        + sorted((work / "fold_test3" / "runs").glob("*/results.jsonl"))
    }
    again = protocol.run_protocol(_config(dataset), str(work))
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert json.loads(json.dumps(again["runs"])) == json.loads(json.dumps(metrics["runs"]))


def test_fold_errors(dataset):
    days = [1, 2, 3]
    with pytest.raises(
        ValueError, match=r"day\(s\) \[7\] not in the dataset, whose days are \[1, 2, 3\]"
    ):
        protocol.make_folds(_config(dataset, test_days=(7,)), days)
    with pytest.raises(ValueError, match=r"test_days \[2\] are also training"):
        protocol.make_folds(_config(dataset, test_days=(2, 3)), days)
    with pytest.raises(ValueError, match="name a validation day"):
        protocol.make_folds(_config(dataset, train_days=(1,)), days)
    folds = protocol.make_folds(_config(dataset, train_days=(1,), val_days=(2,)), days)
    assert [(f.fit, f.val, f.test) for f in folds] == [((1,), (2,), (3,))]
    cfg = _config(dataset)
    cfg.protocol.folds = "all"
    folds = protocol.make_folds(cfg, days)
    assert [(f.fit, f.val, f.test) for f in folds] == [
        ((2,), (3,), (1,)),
        ((1,), (3,), (2,)),
        ((1,), (2,), (3,)),
    ]
    with pytest.raises(ValueError, match="at least 3 recording days"):
        protocol.make_folds(cfg, [1, 2])


@pytest.mark.parametrize("strip", ["annotations3D", "keypoints"])
def test_training_days_without_truth(dataset, tmp_path, strip):
    raw = json.loads(dataset.read_text())
    if strip == "annotations3D":
        raw["annotations3D"] = []
        match = r"no 3D persons \('annotations3D'\)"
    else:
        for a in raw["annotations"]:
            a["keypoints"] = [0] * len(a["keypoints"])
            a["only_bbox"] = 1
        match = "no 2D keypoints"
    ann = tmp_path / "annotations" / "mvor.json"
    ann.parent.mkdir()
    ann.write_text(json.dumps(raw))
    cfg = _config(ann, root=str(dataset.parent.parent))
    with pytest.raises(ValueError, match=match):
        protocol.run_protocol(cfg, str(tmp_path / "w"))
    assert not (tmp_path / "w" / "fold_test3" / "detector").exists()  # nothing trained


def test_report_counts_missing_views_and_depth(dataset, tmp_path):
    root = tmp_path / "rec"
    shutil.copytree(dataset.parent.parent, root)
    depth = sorted((root / "day1" / "cam2" / "depth").glob("*.png"))
    depth[0].unlink()  # a dropped view
    for p in sorted((root / "day2" / "cam3" / "depth").glob("*.png")):  # a blind camera
        cv2.imwrite(str(p), np.zeros_like(cv2.imread(str(p), cv2.IMREAD_UNCHANGED)))
    from mvpose_jax.data.mvor import load_mvor

    ds = load_mvor(root / "annotations" / "mvor.json", root=root)
    fold = protocol.Fold((1,), (2,), (3,))
    rep = protocol.recording_report(ds, fold, 0.25)
    cams = rep["view_quality"]["cameras"]
    assert cams["cam2"]["dropped"] == 1 and cams["cam2"]["frames"] == 6
    assert cams["cam3"]["no_depth"] == 2 and cams["cam3"]["low_depth"] == 2
    assert cams["cam1"] == {**cams["cam1"], "dropped": 0, "no_depth": 0, "low_depth": 0}
    from mvpose_jax.pipeline import format_view_quality

    text = format_view_quality(rep["view_quality"])
    assert "cam2: 1 of 6 views dropped" in text and "cam3:" in text and "cam1" not in text


def _mvor_script_pck(gt, dt) -> np.ndarray:
    out = subprocess.run(
        [sys.executable, str(MVOR_SCRIPT), "--gt", str(gt), "--dt", str(dt)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    numbers = re.findall(r"\[([^\[\]]+)\]\s*\[\s*([\d.]+)\s*\]", out.stdout)
    assert numbers, out.stdout
    cols, mean = numbers[-1]
    return np.array([float(x) for x in cols.split()] + [float(mean)])


def test_coco_keypoints_scored_by_mvor_script(finished, dataset, tmp_path):
    if not MVOR_SCRIPT.is_file():
        pytest.skip(f"MVOR's evaluation script not found at {MVOR_SCRIPT}")
    work, _, _ = finished
    run = work / "fold_test3" / "runs" / "adapted"
    dets = json.loads((run / "detections2d.json").read_text())
    assert dets and all(len(d["coco_keypoints"]) == 51 for d in dets)
    # The test day's annotations alone (MVOR's script scores every image of the file).
    raw = json.loads(dataset.read_text())
    keep = {im["id"] for im in raw["images"] if im["day_id"] == 3}
    raw["images"] = [im for im in raw["images"] if im["id"] in keep]
    raw["annotations"] = [a for a in raw["annotations"] if a["image_id"] in keep]
    gt = tmp_path / "gt.json"
    gt.write_text(json.dumps(raw))
    # Distinct scores: MVOR's script breaks score ties differently (evaluate/pck.py).
    for k, d in enumerate(dets):
        d["score"] = float(d["score"]) + 1e-6 * k
    dt = tmp_path / "dt.json"
    dt.write_text(json.dumps(dets))
    theirs = _mvor_script_pck(gt, dt)
    cols = ("Head", "Shou", "Hip", "Elbo", "Wris", "mean")
    ours = evaluate.pck2d(gt, dets, keypoints="coco_keypoints")
    np.testing.assert_allclose(theirs, [ours[c] for c in cols], atol=0.051)  # printed to 0.1
    # The 10-joint reading differs only where the neck is: MVOR's neck is the shoulders'
    # mid-point, the method's own is predicted.
    own = evaluate.pck2d(gt, dets, keypoints="keypoints")
    assert all(own[c] == ours[c] for c in ("Shou", "Hip", "Elbo", "Wris"))
    assert own["per_joint"]["head"] == ours["per_joint"]["head"]


@pytest.mark.slow  # nine pipeline runs; the folds themselves are checked by test_fold_errors
def test_leave_one_day_out_pools_every_fold(dataset, tmp_path):
    cfg = _config(dataset, train_days=(), test_days=())
    cfg.protocol.folds = "all"
    metrics = protocol.run_protocol(cfg, str(tmp_path))
    assert metrics["test_days"] == [1, 2, 3]
    assert [f["fold"]["test"] for f in metrics["folds"]] == [(1,), (2,), (3,)]
    for f in metrics["folds"]:
        models = tmp_path / f"fold_test{f['fold']['test'][0]}" / "models"
        assert (models / "pictorial_rgbd" / "params.json").is_file()
    persons = sum(f["runs"]["adapted"]["pck2d"]["num_persons"] for f in metrics["folds"])
    assert metrics["runs"]["adapted"]["persons"] == persons  # every test day, pooled
