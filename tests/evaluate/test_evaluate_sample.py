"""The evaluators on MVOR's published sample and the command line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from evaluate_data import (
    REPO,
    det,
    gt_json,
    pck_oracle,
    person,
    pred3,
    skel,
)

from mvpose_jax.data.mvor import load_mvor
from mvpose_jax.evaluate import (
    detect3d,
    errors3d,
    pck2d,
)


def sample_detections(raw: dict) -> list[dict]:
    anns = [a for a in raw["annotations"] if not a["only_bbox"]]
    return [
        {"image_id": a["image_id"], "score": 1.0 - 0.01 * k, "keypoints": a["keypoints"]}
        for k, a in enumerate(anns)
    ]


def sample_predictions(raw: dict) -> list[dict]:
    out = []
    for k, a in enumerate(raw["annotations3D"]):
        pts = np.asarray(a["keypoints3D"]).reshape(-1, 4)[:10, :3]
        out.append(
            {
                "image_ids": a["image_ids"],
                "keypoints3D": pts.reshape(-1).tolist(),
                "score": 1.0 - 0.1 * k,
                "support": 1 + k % 3,
            }
        )
    return out


def test_sample_ground_truth_against_itself(mvor_sample):
    raw = json.loads(mvor_sample.read_text())
    dets = sample_detections(raw)
    # The protocol lets a higher-scoring neighbour's detection take a person when it covers
    # more than 0.3 of the person's box (persons 1 and 2 of image 20010000228 do), so the
    # ground truth scored against itself is 100 % only on the images without such overlaps.
    res = pck2d(mvor_sample, dets)
    np.testing.assert_allclose(
        np.array(list(res["per_joint"].values())) / 100, pck_oracle(raw, dets, 0.2)
    )
    clean = {k: v for k, v in raw.items()}
    clean["annotations"] = [a for a in raw["annotations"] if a["image_id"] != 20010000228]
    res = pck2d(clean, [d for d in dets if d["image_id"] != 20010000228])
    assert res["mean"] == 100.0 and res["num_matched"] == res["num_persons"] == 10
    preds = sample_predictions(raw)
    e = errors3d(mvor_sample, preds)
    assert e["num_matched"] == len(raw["annotations3D"]) == 6
    assert e["all"]["parts"]["avg"]["mean"] == 0.0 and e["all"]["mvor"]["Average"] == 0.0
    assert detect3d(mvor_sample, preds)["ap"] == 1.0
    ds = load_mvor(mvor_sample).split([4])
    assert detect3d(ds, [p for p in preds if p["image_ids"].startswith("4")])["ap"] == 1.0


def run_cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "mvpose_jax.evaluate", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=300,
    )


def test_cli(tmp_path):
    a, b = person(), person(np.random.default_rng(2), 300, 400, missing=(5,))
    gt = gt_json([[a, b]], frames3d=[[skel()]])
    gt_path = tmp_path / "gt.json"
    gt_path.write_text(json.dumps(gt))
    dt_path = tmp_path / "dt.json"
    dt_path.write_text(json.dumps([det(0, a, 0.9), det(0, b, 0.8)]))
    out = tmp_path / "out/pck.json"
    r = run_cli("pck2d", "--gt", gt_path, "--dt", dt_path, "--json", out)
    assert r.returncode == 0, r.stderr
    assert "[Head Shou  Hip Elbo Wris] [ mean ]" in r.stdout
    assert "[100.0 100.0 75.0 100.0 100.0] [ 95.0 ]" in r.stdout
    assert json.loads(out.read_text()) == pck2d(gt, json.loads(dt_path.read_text()))
    pred_path = tmp_path / "pred.json"
    pred_path.write_text(json.dumps([pred3(0, skel() + 10, 0.9, 2)]))
    r = run_cli("errors3d", "--gt", gt_path, "--pred", pred_path, "--json", tmp_path / "e.json")
    assert r.returncode == 0, r.stderr
    assert "2 views (100%)" in r.stdout and "avg†" in r.stdout and "MVOR MPJPE" in r.stdout
    e = json.loads((tmp_path / "e.json").read_text())
    assert e["groups"]["2"]["parts"]["Head"]["mean"] == pytest.approx(np.sqrt(300) / 10)
    r = run_cli("detect3d", "--gt", gt_path, "--pred", pred_path, "--json", tmp_path / "d.json")
    assert r.returncode == 0 and "AP = 1.000" in r.stdout
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps([{"image_id": 777, "score": 1, "keypoints": [1] * 30}]))
    r = run_cli("pck2d", "--gt", gt_path, "--dt", bad)
    assert r.returncode == 2 and "image_id 777 is not an image of the ground truth" in r.stderr


def test_sample_3d_ground_truth_as_predictions_in_mvor_layout(mvor_sample):
    """The sample's own ``keypoints3D`` (MVOR's 12 x (X, Y, Z, v), 48 numbers) read as
    predictions give zero error for every matched joint."""
    raw = json.loads(Path(mvor_sample).read_text())
    preds = [
        {"image_ids": a["image_ids"], "keypoints3D": a["keypoints3D"], "score": 1.0, "support": 3}
        for a in raw["annotations3D"]
    ]
    assert {len(p["keypoints3D"]) for p in preds} == {48}
    res = errors3d(mvor_sample, preds)
    assert res["num_matched"] == len(preds) == res["num_gt"]
    assert res["all"]["parts"]["avg"]["mean"] == 0.0
    assert detect3d(mvor_sample, preds)["ap"] == 1.0
