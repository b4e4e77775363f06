"""MVOR's 2D PCK: the matching rule, the oracle, result files, detections; the
operating point, the ceilings of the protocol and the failures of a PCK."""

from __future__ import annotations

import json

import numpy as np
import pytest
from evaluate_data import (
    _write,
    box_person,
    det,
    gt_json,
    pck_oracle,
    person,
)

from mvpose_jax.data.mvor import image_id_of
from mvpose_jax.evaluate import (
    best_candidate_detections,
    box_coverage,
    coco17_to_mvor10_eval,
    detections_from_arrays,
    format_failures,
    keypoint_box,
    match_detection,
    pck2d,
    pck_failures,
    pck_per_joint,
    truth_detections,
)
from mvpose_jax.evaluate.ceilings import OUTSIDE
from mvpose_jax.skeleton import (
    FLIP_PERM,
    HEAD,
    JOINT_NAMES,
    LELB,
    LWRI,
    NUM_JOINTS,
    RWRI,
    coco17_to_mvor10,
)


def test_pck_perfect_and_missing_joints():
    a = person(missing=(8,))  # left wrist not annotated
    res = pck2d(gt_json([[a]]), [det(0, a)])
    assert res["Head"] == res["Shou"] == res["Hip"] == res["Elbo"] == 100.0
    assert res["Wris"] == 50.0  # unannotated joints count as wrong
    assert res["per_joint"]["left_wrist"] == 0.0 and res["per_joint"]["right_wrist"] == 100.0
    assert res["mean"] == pytest.approx(90.0)
    assert res["num_persons"] == 1 and res["num_matched"] == 1


def test_pck_unmatched_person_and_only_bbox():
    a, b = person(lo=100, hi=200), person(np.random.default_rng(1), lo=400, hi=450)
    res = pck2d(gt_json([[a, b, None]]), [det(0, a)])  # b has no detection; None: only_bbox
    assert res["num_persons"] == 2 and res["num_matched"] == 1
    assert res["mean"] == pytest.approx(50.0)
    res = pck2d(gt_json([[a], [b]]), [])  # nothing detected at all
    assert res["mean"] == 0.0 and res["num_matched"] == 0


def test_pck_head_column_averages_head_and_neck_and_left_right():
    a = person()
    d = a.copy()
    d[1, :2] += 1000  # neck wrong
    d[3, :2] += 1000  # right shoulder wrong
    res = pck2d(gt_json([[a]]), [det(0, d)])
    assert res["Head"] == 50.0 and res["Shou"] == 50.0 and res["Hip"] == 100.0
    # A detection can serve several people (no exclusivity), as in MVOR's script.
    res = pck2d(gt_json([[a, a.copy()]]), [det(0, a)])
    assert res["num_matched"] == 2 and res["mean"] == 100.0


def test_pck_overlap_rule_is_strictly_more_than_03():
    g = box_person(10, 10, 19, 19)  # 10 x 10 px with the +1 convention
    assert box_coverage(np.array([[10, 10, 12, 19]]), np.array([10, 10, 19, 19]))[
        0
    ] == pytest.approx(0.3)
    at = box_person(10, 10, 12, 19)  # covers 3 x 10 = 30 % : not matched
    above = box_person(10, 10, 13, 19)  # 40 %: matched
    assert pck2d(gt_json([[g]]), [det(0, at)])["num_matched"] == 0
    assert pck2d(gt_json([[g]]), [det(0, above)])["num_matched"] == 1
    assert pck2d(gt_json([[g]]), [det(0, at)], overlap=0.29)["num_matched"] == 1


def test_pck_highest_score_among_overlapping_and_ties():
    g = person()
    good, bad = g.copy(), g.copy()
    bad[:, :2] += 30  # still overlapping, every joint wrong (size ~100, thresh ~20)
    far = person(lo=500, hi=600)
    gt = gt_json([[g]])
    assert pck2d(gt, [det(0, good, 0.5), det(0, bad, 0.9)])["mean"] == 0.0  # score decides
    assert pck2d(gt, [det(0, good, 0.9), det(0, bad, 0.5)])["mean"] == 100.0
    # A higher-scoring detection elsewhere does not take the person.
    assert pck2d(gt, [det(0, far, 5.0), det(0, good, 0.1)])["mean"] == 100.0
    # Ties: the first listed wins.
    assert pck2d(gt, [det(0, good, 0.7), det(0, bad, 0.7)])["mean"] == 100.0
    assert pck2d(gt, [det(0, bad, 0.7), det(0, good, 0.7)])["mean"] == 0.0
    # Detections on another image do not count.
    assert pck2d(gt_json([[g], []]), [det(1, good)])["mean"] == 0.0


def test_pck_threshold_boundary():
    g = box_person(0, 0, 99, 49)  # size = max side + 1 = 100 → threshold 20 px at 0.2
    g[:, 0] += 1  # keep clear of (0, 0), which means "not annotated"
    for shift, ok in ((19.99, True), (20.0, True), (20.01, False)):
        d = g.copy()
        d[2, 1] += shift
        correct = pck_per_joint(d[:, :2], g, 0.2)
        assert bool(correct[2]) is ok and correct.sum() == NUM_JOINTS - (not ok)
    assert pck_per_joint(g[:, :2] + 5, g, 0.04).sum() == 0  # 7.07 px > 4 px
    assert pck_per_joint(g[:, :2] + 5, g, 0.1).all()


def test_pck_per_joint_edge_cases():
    g = person(missing=(0, 5))
    pred = g[:, :2].copy()
    pred[3] = np.nan  # prediction lacks a joint
    pred[4] = 0  # (0, 0) also means absent
    c = pck_per_joint(pred, g)
    assert c.tolist() == [False, True, True, False, False, False, True, True, True, True]
    assert not pck_per_joint(pred, np.zeros((NUM_JOINTS, 3))).any()
    with pytest.raises(ValueError, match=r"expected pred_uv \(J, 2\) and gt \(J, 3\)"):
        pck_per_joint(pred[:, :1], g)
    with pytest.raises(ValueError, match="thresh must be > 0"):
        pck_per_joint(pred, g, 0.0)


def test_match_detection_helpers():
    gt_box = np.array([0.0, 0.0, 9.0, 9.0])
    boxes = np.array([[0, 0, 9, 9], [0, 0, 9, 9], [50, 50, 60, 60], [np.nan] * 4])
    assert match_detection(gt_box, boxes, np.array([0.5, 0.5, 0.9, 1.0])) == 0
    assert match_detection(gt_box, boxes, np.array([0.5, 0.6, 0.9, 1.0])) == 1
    assert match_detection(gt_box, np.zeros((0, 4)), np.zeros(0)) == -1
    assert keypoint_box(np.full((3, 2), np.nan)) is None
    np.testing.assert_array_equal(
        keypoint_box(np.array([[1, 5], [3, 2], [np.nan, 0]])), [1, 2, 3, 5]
    )


def test_coco_conversion_matches_mvor_rules():
    rng = np.random.default_rng(0)
    for _ in range(20):
        coco = rng.uniform(1, 600, (17, 2))
        coco[rng.random(17) < 0.3] = np.nan
        ours = coco17_to_mvor10_eval(coco)
        # Where both eyes (or ears) and both shoulders exist, the project's general converter
        # agrees; single-sided fall-backs follow MVOR's order (right before left).
        ok = ~np.isnan(coco).any(1)
        lead = coco17_to_mvor10(np.concatenate([np.nan_to_num(coco), ok[:, None] * 1.0], 1))
        np.testing.assert_allclose(ours[2:], np.where(lead[2:, 2:] > 0, lead[2:, :2], np.nan))
        if ok[1] and ok[2]:
            np.testing.assert_allclose(ours[0], coco[1:3].mean(0))
        if ok[5] and ok[6]:
            np.testing.assert_allclose(ours[1], coco[5:7].mean(0))
    coco = np.full((17, 2), np.nan)
    coco[1], coco[2], coco[6] = (10, 10), (30, 30), (5, 7)  # both eyes, right shoulder only
    out = coco17_to_mvor10_eval(coco)
    np.testing.assert_array_equal(out[0], (20, 20))
    np.testing.assert_array_equal(out[1], (5, 7))
    coco[1] = np.nan  # right eye only
    coco[5] = (1, 1)
    out = coco17_to_mvor10_eval(coco)
    np.testing.assert_array_equal(out[0], (30, 30))
    np.testing.assert_array_equal(out[1], (3, 4))


def test_pck_with_coco_keypoints():
    g = person()
    coco = np.zeros((17, 3))
    coco[0] = (*g[0, :2], 2)  # nose = head
    for c, j in zip(range(5, 13), (2, 3, 6, 7, 8, 9, 4, 5)):
        coco[c] = (*g[j, :2], 2)
    res = pck2d(gt_json([[g]]), [det(0, coco, key="coco_keypoints")])
    # Neck from the shoulder mid-point: correct only if close to the annotated neck.
    mid = (g[2, :2] + g[3, :2]) / 2
    size = np.max(g[:, :2].max(0) - g[:, :2].min(0) + 1)
    neck_ok = np.linalg.norm(mid - g[1, :2]) <= 0.2 * size
    assert res["per_joint"]["head"] == 100.0
    assert res["per_joint"]["neck"] == (100.0 if neck_ok else 0.0)
    assert res["Shou"] == res["Hip"] == res["Elbo"] == res["Wris"] == 100.0


@pytest.mark.parametrize("seed", range(4))
def test_pck_against_oracle(seed):
    rng = np.random.default_rng(seed)
    images, dets = [], []
    for i in range(5):
        people = []
        for _ in range(rng.integers(0, 4)):
            x, y = rng.uniform(0, 500, 2)
            kp = person(rng, 0, rng.uniform(40, 150))
            kp[:, :2] += (x, y)
            kp[rng.random(NUM_JOINTS) < 0.15] = 0
            people.append(kp)
            for _ in range(rng.integers(0, 3)):
                d = kp.copy()
                d[:, :2] += rng.normal(0, rng.uniform(2, 30), (NUM_JOINTS, 2))
                d[rng.random(NUM_JOINTS) < 0.1] = 0
                dets.append(det(i, d, float(rng.integers(0, 5))))  # integer scores: ties
        images.append(people)
        for _ in range(rng.integers(0, 2)):  # false positives
            dets.append(det(i, person(rng, 0, 600), float(rng.integers(0, 5))))
    gt = gt_json(images)
    if not any(images):
        pytest.skip("no people drawn")
    thresh = float(rng.uniform(0.1, 0.5))
    res = pck2d(gt, dets, thresh)
    want = pck_oracle(gt, dets, thresh)
    got = np.array(list(res["per_joint"].values())) / 100
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_pck_bad_input():
    gt = gt_json([[person()]])
    with pytest.raises(ValueError, match="image_id 12345 is not an image of the ground truth"):
        pck2d(gt, [{"image_id": 12345, "score": 1, "keypoints": [1] * 30}])
    with pytest.raises(ValueError, match=r"\[0\]: 'keypoints' must have 30 values"):
        pck2d(gt, [det(0, np.ones(27))])
    with pytest.raises(ValueError, match="'coco_keypoints' must have 51 values"):
        pck2d(gt, [det(0, np.ones(30), key="coco_keypoints")])
    with pytest.raises(ValueError, match=r"\[0\]: no keypoints: .*both are missing or empty"):
        pck2d(gt, [det(0, []) | {"coco_keypoints": []}])
    with pytest.raises(ValueError, match=r"\[0\]: 'keypoints' must have 30 values .*got 27"):
        pck2d(gt, [det(0, np.ones(27)) | {"coco_keypoints": [1.0] * 51}])
    with pytest.raises(ValueError, match="'coco_keypoints' must be a list of 51 numbers"):
        pck2d(gt, [det(0, person()) | {"coco_keypoints": "none"}])
    with pytest.raises(ValueError, match="missing key 'score'"):
        pck2d(gt, [{"image_id": image_id_of(1, 1, 0), "keypoints": [1] * 30}])
    with pytest.raises(ValueError, match="must be a JSON list"):
        pck2d(gt, {"image_id": 1})
    with pytest.raises(ValueError, match="no person with keypoints"):
        pck2d(gt_json([[None]]), [])
    with pytest.raises(ValueError, match="missing key 'annotations3D'"):
        pck2d({k: v for k, v in gt.items() if k != "annotations3D"}, [])


def mvor_to_coco17(kp10: np.ndarray, conf) -> np.ndarray:
    """(17, 3) COCO keypoints whose MVOR conversion gives back ``kp10``'s joints (its neck must
    be the shoulder mid-point): both eyes on the head, no nose, ears, knees or ankles."""
    coco = np.zeros((17, 3))
    coco[[1, 2], :2] = kp10[0, :2]
    for c, m in zip((5, 6, 7, 8, 9, 10, 11, 12), (2, 3, 6, 7, 8, 9, 4, 5)):
        coco[c, :2] = kp10[m, :2]
    coco[[1, 2, *range(5, 13)], 2] = conf
    return coco


def published_entry(style: str, image_index: int, coco: np.ndarray, kp10, score) -> dict:
    """One entry in the layout of MVOR's ``detections_results/*_kps.json`` (key order too)."""
    iid = image_id_of(1, 1, image_index)
    kp = [] if kp10 is None else np.asarray(kp10, np.float64).reshape(-1).tolist()
    if style == "openpose":  # float confidences, string category, both keypoint lists filled
        return {
            "coco_keypoints": coco.reshape(-1).tolist(),
            "score": score,
            "image_id": iid,
            "keypoints": kp,
            "category_id": "1",
        }
    # rtpose: integer pixels, integer category, empty MVOR keypoints, scores in the hundreds
    return {
        "image_id": iid,
        "category_id": 1,
        "keypoints": kp,
        "score": score,
        "coco_keypoints": np.round(coco).astype(int).reshape(-1).tolist(),
    }


@pytest.mark.parametrize("style", ["openpose", "rtpose"])
def test_pck_reads_mvor_published_result_files(tmp_path, style):
    from mvpose_jax.evaluate import main

    rng = np.random.default_rng(7)
    people = []
    for _ in range(3):
        p = np.round(person(rng))
        p[1, :2] = (p[2, :2] + p[3, :2]) / 2  # neck on the shoulder mid-point, as COCO's
        people.append(p)
    gt = gt_json([[people[0]], [people[1]], [people[2]]])
    far = people[0].copy()
    far[:, 0] += 400  # 'keypoints' nowhere near the person: only coco_keypoints can match
    entries = [
        published_entry(style, 0, mvor_to_coco17(people[0], 0.8), far, 0.48),
        published_entry(style, 1, mvor_to_coco17(people[1], 1), None, 172.9),
        published_entry(style, 2, mvor_to_coco17(people[2], 0.3), people[2], 489.3),
    ]
    path = tmp_path / f"{style}_kps.json"
    path.write_text(json.dumps(entries))
    res = pck2d(gt, path)
    assert res["mean"] == 100.0 and res["num_matched"] == 3
    # the same as giving only the COCO keypoints; reading 'keypoints' would lose person 0
    only_coco = [{k: v for k, v in e.items() if k != "keypoints"} for e in entries]
    assert pck2d(gt, only_coco) == res
    assert pck2d(gt, [e | {"coco_keypoints": []} for e in entries[::2]])["num_matched"] == 1
    assert main(["pck2d", "--gt", str(_write(tmp_path, gt)), "--dt", str(path)]) == 0


@pytest.mark.parametrize(
    "scores", [(150.0, 300.0), (0.15, 0.3), (-1 / 150, -1 / 300), (-300.0, 1e6)]
)
def test_pck_score_scale_does_not_matter_only_order(scores):
    p = np.round(person(np.random.default_rng(8)))
    gt = gt_json([[p]])
    off = p.copy()
    off[:, :2] += 35  # still covers > 0.3 of the person's box, every joint wrong
    dets = [det(0, off, scores[0]), det(0, p, scores[1])]  # the better one listed second
    res = pck2d(gt, dets)
    assert res["mean"] == 100.0
    flipped = [det(0, off, scores[1]), det(0, p, scores[0])]
    assert pck2d(gt, flipped)["mean"] == 0.0


def test_detections_from_arrays_round_trip():
    rng = np.random.default_rng(3)
    people = [person(rng, 100 + 200 * k, 180 + 200 * k) for k in range(2)]
    uv = np.stack([p[:, :2] for p in people])
    valid = np.ones((2, NUM_JOINTS), bool)
    valid[1, 4] = False
    dets = detections_from_arrays(image_id_of(1, 1, 0), uv, valid, np.array([0.9, 0.8]))
    res = pck2d(gt_json([people]), dets)
    assert res["per_joint"]["left_hip"] == 50.0 and res["Hip"] == 75.0
    assert res["mean"] == pytest.approx(95.0)
    with pytest.raises(ValueError, match=r"expected uv \(P, 10, 2\)"):
        detections_from_arrays(1, uv[:, :5], valid, np.ones(2))


def test_pck_rows_and_detect2d_known_curve():
    from mvpose_jax.evaluate import detect2d

    a, b = person(np.random.default_rng(1)), person(np.random.default_rng(2), lo=400, hi=500)
    gt = gt_json([[a, b], [a]])
    wrong = a.copy()
    wrong[:, :2] += 300  # far from every person
    half = a.copy()
    half[:6, :2] += 80  # 4 of 10 joints correct: under min_correct
    dets = [
        det(0, a, 0.9),  # TP (person a of image 0)
        det(0, a, 0.8),  # duplicate of a: FP (a is used)
        det(1, wrong, 0.7),  # FP
        det(0, b, 0.6),  # TP (person b)
        det(1, half, 0.5),  # covers a of image 1 but only 4 correct joints: FP
    ]
    r = detect2d(gt, dets)
    assert r["num_gt"] == 3 and r["num_predictions"] == 5
    np.testing.assert_allclose(r["precision"], [1, 1 / 2, 1 / 3, 2 / 4, 2 / 5])
    np.testing.assert_allclose(r["recall"], [1 / 3, 1 / 3, 1 / 3, 2 / 3, 2 / 3])
    np.testing.assert_allclose(r["scores"], [0.9, 0.8, 0.7, 0.6, 0.5])
    assert r["f1"].max() == pytest.approx(2 * 0.5 * (2 / 3) / (0.5 + 2 / 3))
    assert detect2d(gt, dets, min_correct=0.4)["recall"][-1] == pytest.approx(1.0)
    rep = pck2d(gt, dets, return_rows=True)
    assert rep["rows"]["correct"].shape == (3, NUM_JOINTS)
    assert list(rep["rows"]["image_ids"]) == [image_id_of(1, 1, 0)] * 2 + [image_id_of(1, 1, 1)]
    assert rep["rows"]["correct"][:2].all()


def test_best_operating_point():
    from mvpose_jax.evaluate import best_operating_point

    a, b = person(np.random.default_rng(1)), person(np.random.default_rng(2), lo=400, hi=500)
    gt = gt_json([[a, b], [a]])
    wrong = a.copy()
    wrong[:, :2] += 300
    dets = [det(0, a, 5.0), det(0, b, 3.0), det(1, wrong, 4.0), det(1, a, 1.0), det(1, wrong, 0.5)]
    op = best_operating_point(gt, dets, limits=(1, 2, 3))
    # limit 2: ranking a(5) TP, wrong(4) FP, b(3) TP, a1(1) TP -> F1 = 6/7 with everything kept
    assert op["max_per_image"] == 2 and op["f1"] == pytest.approx(6 / 7)
    assert op["threshold"] < 1.0 and op["recall"] == pytest.approx(1.0)
    assert set(op["per_limit"]) == {1, 2, 3}
    with pytest.raises(ValueError, match="no detections"):
        best_operating_point(gt, [])


def test_best_pck_operating_point_keeps_what_pck_rewards():
    from mvpose_jax.evaluate import best_operating_point, best_pck_operating_point

    a, b = person(np.random.default_rng(1)), person(np.random.default_rng(2), lo=400, hi=500)
    gt = gt_json([[a, b], [a]])
    wrong = a.copy()
    wrong[:, :2] += 300  # covers nobody: it costs F1, never PCK
    dets = [det(0, a, 5.0), det(0, b, 3.0), det(1, wrong, 4.0), det(1, a, 1.0), det(1, wrong, 0.5)]
    op = best_pck_operating_point(gt, dets, limits=(1, 2, 3))
    # image 1's person needs its own skeleton, ranked below the wrong one: limit >= 2 and a
    # threshold below 1.0; then every person is right
    assert op["max_per_image"] == 2 and op["threshold"] < 1.0
    assert op["pck"] == pytest.approx(100.0)
    assert op["per_limit"][1] < 100.0 and op["per_limit"][3] == pytest.approx(100.0)
    images = {d["image_id"] for d in dets}
    ranked = [
        sorted((d for d in dets if d["image_id"] == i), key=lambda d: -d["score"]) for i in images
    ]
    kept = [e for r in ranked for e in r[:2] if e["score"] > op["threshold"]]
    assert pck2d(gt, kept)["mean"] == pytest.approx(op["pck"])
    assert best_operating_point(gt, dets, limits=(1, 2, 3))["threshold"] < 1.0
    with pytest.raises(ValueError, match="no detections"):
        best_pck_operating_point(gt, [])


def test_choose_operating_point_refuses_an_unknown_criterion():
    from mvpose_jax.pipeline import adapt

    with pytest.raises(ValueError, match="criterion must be one of"):
        adapt.choose_operating_point(None, [], None, criterion="recall")


def test_truth_detections_score_the_annotated_share_when_people_are_apart():
    a = person(np.random.default_rng(1), 100, 200, missing=(3, 7))
    b = person(np.random.default_rng(2), 400, 500)
    gt = gt_json([[a, b]])
    dets = truth_detections([(image_id_of(1, 1, 0), np.stack([a, b]))])
    assert len(dets) == 2
    r = pck2d(gt, dets)
    assert r["num_matched"] == 2
    assert np.mean(list(r["per_joint"].values())) == pytest.approx(100 * 18 / 20)


def test_truth_detections_lose_a_person_inside_a_neighbours_box():
    """MVOR's matching gives a person the best-scoring detection covering > 0.3 of its box:
    a small person inside a larger one's box takes the larger skeleton when that one scores
    higher, so the truth itself scores below 100 %."""
    big = person(np.random.default_rng(3), 100, 400)
    small = person(np.random.default_rng(4), 200, 260)
    gt = gt_json([[big, small]])
    iid = image_id_of(1, 1, 0)
    outcomes = set()
    for seed in range(8):
        dets = truth_detections([(iid, np.stack([big, small]))], seed=seed)
        big_first = dets[0]["score"] > dets[1]["score"]
        outcomes.add((big_first, pck2d(gt, dets)["mean"] == pytest.approx(100.0)))
    assert outcomes == {(True, False), (False, True)}


def test_truth_detections_score_orders_decide_the_nested_person():
    big = person(np.random.default_rng(3), 100, 400)
    small = person(np.random.default_rng(4), 200, 260)
    gt = gt_json([[big, small]])
    views = [(image_id_of(1, 1, 0), np.stack([big, small]))]
    small_first = truth_detections(views, order="small first")
    assert small_first[1]["score"] > small_first[0]["score"]
    assert pck2d(gt, small_first)["mean"] == pytest.approx(100.0)
    assert pck2d(gt, truth_detections(views, order="large first"))["mean"] < 100.0
    with pytest.raises(ValueError, match="order must be one of"):
        truth_detections(views, order="by height")


def test_best_candidate_detections_hit_only_within_the_radius():
    kp = person(np.random.default_rng(5), 100, 300)
    g = kp[:, :2]
    radius = 0.2 * np.max(g.max(0) - g.min(0) + 1)
    cand = np.full((NUM_JOINTS, 3, 2), 5000.0)
    ok = np.ones((NUM_JOINTS, 3), bool)
    cand[:4, 0] = g[:4] + [0.5 * radius, 0.0]  # in reach
    cand[4:6, 1] = g[4:6] + [0.0, 1.01 * radius]  # just out of reach
    cand[6:8, 2] = g[6:8]  # exact, but not a valid candidate
    ok[6:8, 2] = False
    iid = image_id_of(1, 1, 0)
    dets = best_candidate_detections([(iid, kp[None], cand, ok)])
    r = pck2d(gt_json([[kp]]), dets)
    correct = np.array([r["per_joint"][n] for n in JOINT_NAMES]) > 50
    np.testing.assert_array_equal(correct, np.arange(NUM_JOINTS) < 4)
    # the person's box is the truth's: a wrong joint sits just outside its radius
    uv = np.asarray(dets[0]["keypoints"]).reshape(NUM_JOINTS, 3)[:, :2]
    np.testing.assert_allclose(np.linalg.norm(uv[4:] - g[4:], axis=1), OUTSIDE * radius)


def test_best_candidate_detections_bad_shapes():
    kp = person()
    iid = image_id_of(1, 1, 0)
    with pytest.raises(ValueError, match="candidate pixels"):
        best_candidate_detections([(iid, kp[None], np.zeros((NUM_JOINTS, 2)), np.ones(2, bool))])
    with pytest.raises(ValueError, match="validity"):
        best_candidate_detections(
            [(iid, kp[None], np.zeros((NUM_JOINTS, 2, 2)), np.ones((NUM_JOINTS, 3), bool))]
        )
    with pytest.raises(ValueError, match="keypoints"):
        truth_detections([(iid, kp)])


def test_pck_failures_sorts_people_and_joints():
    """Three people: one without a detection, one matched to its own skeleton whose left
    wrist sits on its right wrist and whose left elbow sits on a neighbour, one matched to
    the neighbour's skeleton (a higher-scoring detection covers its box)."""
    a = person(np.random.default_rng(1), 100, 200)
    a[LWRI, :2], a[RWRI, :2] = (102.0, 104.0), (198.0, 196.0)  # wrists far apart
    b = person(np.random.default_rng(2), 400, 500)
    c = person(np.random.default_rng(3), 150, 180)  # inside a's box
    far = person(np.random.default_rng(4), 2000, 2100)
    gt = gt_json([[a, b, c, far]])
    pred_a = a.copy()
    pred_a[LWRI, :2] = a[RWRI, :2]
    pred_a[LELB, :2] = b[HEAD, :2]
    dets = [det(0, pred_a, 2.0), det(0, b, 1.0)]
    f = pck_failures(gt, dets)
    assert f["persons"] == 4
    assert f["outcomes"] == pytest.approx(
        {"unmatched": 0.25, "neighbour's skeleton": 0.25, "own skeleton": 0.5}
    )
    assert f["joints"]["left_wrist"]["other side"] == pytest.approx(0.5)  # a's, of a and b
    assert f["joints"]["left_elbow"]["on a neighbour"] == pytest.approx(0.5)
    assert f["joints"]["head"]["correct"] == pytest.approx(1.0)
    assert f["pck"]["mean"] == pytest.approx(pck2d(gt, dets)["mean"])
    assert f["pck_side_agnostic"]["mean"] >= f["pck"]["mean"]
    assert "neighbour's skeleton 25.0 %" in format_failures(f, "t")


def test_pck_failures_side_agnostic_reads_a_mirrored_skeleton_as_correct():
    a = person(np.random.default_rng(5), 100, 300)
    gt = gt_json([[a]])
    f = pck_failures(gt, [det(0, a[FLIP_PERM])])
    assert f["pck_side_agnostic"]["mean"] == pytest.approx(100.0)
    assert f["pck"]["mean"] < 100.0


def test_pck_failures_splits_a_neighbours_skeleton_by_cause():
    """A small person inside a larger one's box is given the larger one's skeleton (the
    higher score wins MVOR's matching): "own skeleton outscored" when its own skeleton is
    among the detections, "no own skeleton" when it is not."""
    a = person(np.random.default_rng(1), 100, 200)
    c = person(np.random.default_rng(3), 150, 180)  # inside a's box
    gt = gt_json([[a, c]])
    outscored = pck_failures(gt, [det(0, a, 2.0), det(0, c, 1.0)])
    missing = pck_failures(gt, [det(0, a, 2.0)])
    for f in (outscored, missing):
        assert f["outcomes"]["neighbour's skeleton"] == pytest.approx(0.5)
        assert sum(f["neighbour_causes"].values()) == pytest.approx(0.5)
    assert outscored["neighbour_causes"]["own skeleton outscored"] == pytest.approx(0.5)
    assert missing["neighbour_causes"]["no own skeleton"] == pytest.approx(0.5)
    assert "own skeleton outscored 50.0 %" in format_failures(outscored, "t")
