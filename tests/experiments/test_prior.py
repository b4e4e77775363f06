"""The Figure 4 experiments end to end on a tiny synthetic dataset, and their fold checks."""

import json
import pathlib
import sys

import ml_collections
import numpy as np
import pytest

from configs.detection3d import get_config as det_config
from configs.prior import get_config as prior_config
from experiments.detection3d import run_detection3d
from experiments.prior import figure4a, run_prior
from mvpose_jax.prior import crossval
from mvpose_jax.prior.sources import gt_noisy_frame

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "prior"))
from test_prior_sources import _dataset, _frame, _noise  # noqa: E402


def _small(cfg, ann, tmp_path):
    cfg.data.annotations = str(ann)
    cfg.forest.n_estimators = 6
    cfg.forest.n_folds = 2
    cfg.noise.spurious_rate = 1.5
    return cfg


def test_experiments_end_to_end(tmp_path, capsys):
    ann = _dataset(tmp_path)
    cfg = _small(prior_config("smoke"), ann, tmp_path)
    cfg.max_layers = 2
    m = run_prior(cfg, tmp_path / "prior")
    out = capsys.readouterr().out
    assert "Figure 4(a)" in out and "gt_noisy" in out
    saved = json.loads((tmp_path / "prior" / "metrics.json").read_text())
    assert saved["days"] == [1, 2] and len(saved["accuracy"]["flip_True"]) == 2
    assert all(0 <= a <= 1 for a in m["accuracy"]["flip_False"])
    assert (tmp_path / "prior" / "figure4a.png").stat().st_size > 0
    assert (tmp_path / "prior" / "forest.skops.json").is_file()

    cfg = _small(det_config("smoke"), ann, tmp_path)
    m = run_detection3d(cfg, tmp_path / "det")
    out = capsys.readouterr().out
    assert "Figure 4(b)" in out
    s = m["summary"]
    assert s["no_prior"]["num_gt"] == 16  # 8 frames x 2 people
    assert s["prior"]["num_det"] <= s["no_prior"]["num_det"]
    assert 0 <= s["prior"]["ap"] <= 1 and 0 <= s["no_prior"]["ap"] <= 1
    assert (tmp_path / "det" / "figure4b.png").stat().st_size > 0
    preds = json.loads((tmp_path / "det" / "predictions3d_prior.json").read_text())
    assert all(len(p["keypoints3D"]) == 30 for p in preds["predictions"])


def test_cross_validation_needs_two_days(tmp_path):
    rng = np.random.default_rng(0)
    frames = [
        gt_noisy_frame(_frame(1, k, rng)[0], np.random.default_rng(k), _noise(spurious_rate=1.0))
        for k in range(2)
    ]
    table = crossval.skeleton_table(frames)
    fc = ml_collections.ConfigDict(
        dict(n_estimators=3, max_depth=3, n_folds=2, min_samples_leaf=1, n_jobs=1, seed=0)
    )
    with pytest.raises(ValueError, match="at least 2 days"):
        figure4a(table, fc, max_layers=2)
    assert np.all(table.day == 1) and table.features.shape[0] == len(table)
    assert table.features.shape[1] == 176 and np.all(table.frame < 2)
