"""The measures of the protocol's comparisons: 3D errors paired by the annotated person,
PCK intervals and paired differences, the COCO-17 export of the 10 joints and which
keypoints a reader takes, per-camera view quality, and the prior's process-independent
digest (what lets a resumed run recognise its own results)."""

from __future__ import annotations

import numpy as np
import pytest
from evaluate_data import gt_json, person, pred3, skel

from mvpose_jax import evaluate, pipeline
from mvpose_jax.evaluate.results import parse_detection
from mvpose_jax.prior import AutoContextForest
from mvpose_jax.skeleton import NUM_JOINTS, coco17_to_mvor10, mvor10_to_coco17


def test_truth_paired_errors3d_pairs_by_person_across_different_lists():
    a, b = skel((0, 0, 3000)), skel((2000, 0, 3000), np.random.default_rng(3))
    gt = gt_json(frames3d=[[a, b], [a]])
    # Set "x" finds both people of frame 0 (b listed first), "y" only person a, offset by
    # 10 mm and 30 mm; frame 1 is found by both.
    x = [pred3(0, b + 20, 0.9, 2), pred3(0, a + 10, 0.8, 3), pred3(1, a + 10, 0.9, 1)]
    y = [pred3(0, a + 30, 0.7, 1), pred3(1, a + 30, 0.9, 2)]
    recs = evaluate.truth_paired_errors3d(gt, {"x": x, "y": y}, "x")
    assert len(recs) == 2  # b is missed by y: not paired
    assert [r["support"] for r in recs] == [3, 1]
    assert [r["supports"] for r in recs] == [{"x": 3, "y": 1}, {"x": 1, "y": 2}]
    for r in recs:
        np.testing.assert_allclose(r["errors"]["x"], np.sqrt(3) * 10)
        np.testing.assert_allclose(r["errors"]["y"], np.sqrt(3) * 30)
    iv = evaluate.error_intervals(recs, ("y", "x"), "x", n_boot=50)
    est = iv["all"]["parts"]["avg"]["y - x"][0]
    assert est == pytest.approx(np.sqrt(3) * 2.0)  # cm
    with pytest.raises(ValueError, match="no prediction set named 'z'"):
        evaluate.truth_paired_errors3d(gt, {"x": x}, "z")


def test_pck_intervals_and_paired_differences():
    a, b = person(np.random.default_rng(1)), person(np.random.default_rng(2), 300, 400)
    gt = gt_json([[a], [b], [a, b]])
    good = [
        {"image_id": iid, "score": 1.0, "keypoints": kp.reshape(-1).tolist()}
        for iid, kp in zip(sorted(evaluate.results.as_dataset(gt).images), (a, b, a))
    ]
    bad = [dict(d, keypoints=(np.asarray(d["keypoints"]) + 500).tolist()) for d in good]
    rg = evaluate.pck2d(gt, good, return_rows=True)
    rb = evaluate.pck2d(gt, bad, return_rows=True)
    iv = evaluate.pck_intervals(rg, n_boot=100)
    assert set(iv) == {"Head", "Shou", "Hip", "Elbo", "Wris", "mean"}
    assert iv["mean"][0] == pytest.approx(rg["mean"])
    d = evaluate.pck_differences(rg, rb, n_boot=100)
    assert d["mean"][0] == pytest.approx(rg["mean"] - rb["mean"])
    assert d["mean"][1] <= d["mean"][0] <= d["mean"][2]
    other = evaluate.pck2d(gt_json([[a]]), good[:1], return_rows=True)
    with pytest.raises(ValueError, match="different people"):
        evaluate.pck_differences(rg, other)
    with pytest.raises(ValueError, match="return_rows=True"):
        evaluate.pck_intervals(evaluate.pck2d(gt, good))


def test_pck_by_size_splits_people_by_their_pck_normaliser():
    rng = np.random.default_rng(4)
    small, large = person(rng), person(rng)
    small[:, :2] = 100 + (small[:, :2] - small[:, :2].min(0)) * 0.25  # a quarter of the size
    gt = gt_json([[small], [large], [small, large]])
    ids = sorted(evaluate.results.as_dataset(gt).images)
    # The small people are found, the large ones missed (their joints 500 px away).
    dets = [
        {"image_id": iid, "score": 1.0, "keypoints": kp.reshape(-1).tolist()}
        for iid, kp in zip(ids, (small, large + 500, small))
    ] + [{"image_id": ids[2], "score": 0.5, "keypoints": (large + 500).reshape(-1).tolist()}]
    rep = evaluate.pck2d(gt, dets, return_rows=True)
    sizes = [evaluate.person_size(p) for p in (small, large)]
    np.testing.assert_allclose(sorted(set(rep["rows"]["size"])), sorted(sizes))
    edge = float(np.mean(sizes))
    bins = evaluate.pck_by_size(rep, (0.0, edge, 1e4), n_boot=50)
    assert [b["persons"] for b in bins] == [2, 2]
    assert bins[0]["pck"]["mean"][0] == pytest.approx(100.0)
    assert bins[1]["pck"]["mean"][0] == pytest.approx(0.0)
    empty = evaluate.pck_by_size(rep, (1e4, 2e4), n_boot=50)
    assert empty == [{"lo": 1e4, "hi": 2e4, "persons": 0, "pck": {}}]
    with pytest.raises(ValueError, match="edges must increase"):
        evaluate.pck_by_size(rep, (100.0, 50.0))
    with pytest.raises(ValueError, match="return_rows=True"):
        evaluate.pck_by_size(evaluate.pck2d(gt, dets), (0.0, 1e4))


def test_coco17_export_round_trip_and_reader_choice():
    rng = np.random.default_rng(0)
    joints = rng.uniform(10, 600, (NUM_JOINTS, 2))
    valid = np.ones(NUM_JOINTS, bool)
    valid[7] = False
    coco = mvor10_to_coco17(joints, valid)
    assert coco.shape == (17, 3) and coco[13:, 2].sum() == 0  # no legs
    back = coco17_to_mvor10(coco)
    keep = [j for j in range(NUM_JOINTS) if j not in (1, 7)]
    np.testing.assert_array_equal(back[keep, :2], joints[keep])
    assert back[7, 2] == 0
    np.testing.assert_allclose(back[1, :2], (joints[2] + joints[3]) / 2)  # neck: shoulders
    kp10 = np.concatenate([joints, np.ones((NUM_JOINTS, 1))], 1)
    entry = {"keypoints": kp10.reshape(-1).tolist(), "coco_keypoints": coco.reshape(-1).tolist()}
    auto, _ = parse_detection(entry, "e")
    own, _ = parse_detection(entry, "e", "keypoints")
    np.testing.assert_array_equal(own, joints)
    np.testing.assert_array_equal(auto, parse_detection(entry, "e", "coco_keypoints")[0])
    assert np.isnan(auto[7]).all() and not np.isnan(own[7]).any()
    with pytest.raises(ValueError, match="'coco_keypoints' .* is missing"):
        parse_detection({"keypoints": entry["keypoints"]}, "e", "coco_keypoints")
    with pytest.raises(ValueError, match="source must be one of"):
        parse_detection(entry, "e", "coco")
    with pytest.raises(ValueError, match="expected"):
        mvor10_to_coco17(joints[:5])


def test_view_quality_counts_per_camera():
    records = [
        {"views": [0, 1, 2], "missing_views": [], "depth_valid": [0.9, 0.1, 0.8]},
        {"views": [0, 2], "missing_views": [1], "depth_valid": [0.95, 0.0]},
        {"frame_id": "x", "error": "unreadable"},
    ]
    q = pipeline.view_quality(records, min_depth_share=0.25)
    c = q["cameras"]
    assert c["cam1"] == {
        "frames": 2,
        "dropped": 0,
        "no_depth": 0,
        "low_depth": 0,
        "median_depth_share": pytest.approx(0.925),
    }
    assert (c["cam2"]["dropped"], c["cam2"]["low_depth"], c["cam2"]["no_depth"]) == (1, 1, 0)
    assert (c["cam3"]["no_depth"], c["cam3"]["low_depth"]) == (1, 1)
    text = pipeline.format_view_quality(q)
    assert "cam1" not in text and "cam2: 1 of 2 views dropped" in text


def test_forest_digest_is_stable_across_loads(tmp_path):
    rng = np.random.default_rng(0)
    f = AutoContextForest(n_layers=1, n_estimators=3, max_depth=3, n_folds=2, seed=0)
    from mvpose_jax.prior.features import FEATURE_NAMES

    x = rng.normal(size=(40, len(FEATURE_NAMES)))
    y = (x[:, 0] > 0).astype(int)
    f.fit(x, y, groups=np.arange(40) // 4)
    path = f.save(tmp_path / "f.skops")
    one, two = AutoContextForest.load(path), AutoContextForest.load(path)
    assert one.digest() == two.digest() == f.digest()
    g = AutoContextForest(n_layers=1, n_estimators=3, max_depth=3, n_folds=2, seed=1)
    g.fit(x, y, groups=np.arange(40) // 4)
    assert g.digest() != f.digest()
