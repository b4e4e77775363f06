"""Evaluation protocols on hand-made cases with known answers, oracles, the sample and the CLI."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mvpose_jax import geometry as geo
from mvpose_jax.data.mvor import MVORWriter, image_id_of, load_mvor, multiview_id
from mvpose_jax.data.types import MultiViewFrame, Person2D, Person3D
from mvpose_jax.evaluate import (
    average_precision,
    best_candidate_detections,
    box_coverage,
    coco17_to_mvor10_eval,
    detect3d,
    detections_from_arrays,
    errors3d,
    format_failures,
    keypoint_box,
    match_detection,
    match_frame3d,
    pck2d,
    pck_failures,
    pck_per_joint,
    predictions3d_from_arrays,
    truth_detections,
)
from mvpose_jax.evaluate.ceilings import OUTSIDE
from mvpose_jax.skeleton import (
    FLIP_PERM,
    HEAD,
    JOINT_NAMES,
    LELB,
    LR_PAIRS,
    LWRI,
    NUM_JOINTS,
    RWRI,
    coco17_to_mvor10,
)

REPO = Path(__file__).resolve().parents[1]
RIG = geo.make_rig([geo.make_camera([500.0, 500.0], [320.0, 240.0], np.eye(4))])


def gt_json(
    images2d: list[list[np.ndarray]] | None = None, frames3d: list[list[np.ndarray]] | None = None
) -> dict:
    """Ground truth with one single-view frame per entry.

    images2d[i]: the (10, 3) keypoints of the people of image i (None = only_bbox person).
    frames3d[i]: the (10, 3) joints (NaN = missing) of the people of frame i.
    """
    n = max(len(images2d or []), len(frames3d or []))
    w = MVORWriter("/nonexistent")
    for i in range(n):
        iid = image_id_of(1, 1, i)
        p2 = []
        for k, kp in enumerate((images2d or [[]] * n)[i] if images2d and i < len(images2d) else []):
            only = kp is None
            kp = np.zeros((NUM_JOINTS, 3)) if only else np.asarray(kp, np.float64)
            p2.append(Person2D(iid, k, "clinician", kp, [0, 0, 1, 1], only_bbox=only))
        p3 = []
        for k, j in enumerate(frames3d[i] if frames3d and i < len(frames3d) else []):
            j = np.asarray(j, np.float64)
            vis = np.where(np.isnan(j).any(1), 0, 2)
            p3.append(Person3D(str(iid), k, np.nan_to_num(j), vis))
        w.add(MultiViewFrame(multiview_id([iid]), (iid,), 1, RIG, persons2d=[p2], persons3d=p3))
    return w.to_json()


def person(rng=None, lo=100, hi=200, missing=()):
    rng = rng or np.random.default_rng(0)
    kp = np.concatenate([rng.uniform(lo, hi, (NUM_JOINTS, 2)), np.full((NUM_JOINTS, 1), 2.0)], 1)
    kp[list(missing)] = 0
    return kp


def det(image_index, kp, score=1.0, key="keypoints"):
    return {
        "image_id": image_id_of(1, 1, image_index),
        "score": score,
        key: np.asarray(kp, np.float64).reshape(-1).tolist(),
    }


# ============================================================================= 2D PCK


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


def box_person(x1, y1, x2, y2):
    """Keypoints whose box is exactly [x1, y1, x2, y2]."""
    kp = np.zeros((NUM_JOINTS, 3))
    xs = np.linspace(x1, x2, NUM_JOINTS)
    ys = np.linspace(y1, y2, NUM_JOINTS)
    kp[:, 0], kp[:, 1], kp[:, 2] = xs, ys[::-1], 2
    return kp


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


def pck_oracle(gt: dict, dets: list[dict], thresh: float) -> np.ndarray:
    """MVOR's protocol written out directly, per ground-truth person and joint."""
    rows = []
    for img in gt["images"]:
        mine = [d for d in dets if d["image_id"] == img["id"]]
        for a in gt["annotations"]:
            if a["image_id"] != img["id"] or a["only_bbox"]:
                continue
            g = np.asarray(a["keypoints"], float).reshape(10, 3)
            present = [j for j in range(10) if not (g[j, 0] == 0 and g[j, 1] == 0)]
            if not present:
                continue
            xs, ys = g[present, 0], g[present, 1]
            area = (xs.max() - xs.min() + 1) * (ys.max() - ys.min() + 1)
            best, best_score = None, -np.inf
            for d in mine:
                k = np.asarray(d["keypoints"], float).reshape(10, 3)
                pts = [j for j in range(10) if not (k[j, 0] == 0 and k[j, 1] == 0)]
                if not pts:
                    continue
                iw = min(xs.max(), k[pts, 0].max()) - max(xs.min(), k[pts, 0].min()) + 1
                ih = min(ys.max(), k[pts, 1].max()) - max(ys.min(), k[pts, 1].min()) + 1
                if max(iw, 0) * max(ih, 0) / area > 0.3 and d["score"] > best_score:
                    best, best_score = k, d["score"]
            size = max(xs.max() - xs.min() + 1, ys.max() - ys.min() + 1)
            row = np.zeros(10)
            for j in present:
                if best is not None and not (best[j, 0] == 0 and best[j, 1] == 0):
                    row[j] = np.hypot(*(best[j, :2] - g[j, :2])) <= thresh * size
            rows.append(row)
    return np.mean(rows, 0)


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


def _write(tmp_path, data) -> Path:
    path = tmp_path / "gt.json"
    path.write_text(json.dumps(data))
    return path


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


# ============================================================================= 3D


def skel(offset=(0.0, 0.0, 3000.0), rng=None):
    rng = rng or np.random.default_rng(0)
    return rng.normal(0, 200, (NUM_JOINTS, 3)) + np.asarray(offset)


def pred3(frame_index, joints, score=1.0, support=1):
    return {
        "image_ids": str(image_id_of(1, 1, frame_index)),
        "keypoints3D": [None if np.isnan(c) else float(c) for c in np.asarray(joints).reshape(-1)],
        "score": score,
        "support": support,
    }


def test_errors3d_known_values():
    A, B = skel(), skel((2000, 0, 3000), np.random.default_rng(1))
    pa = A.copy()
    pa[2] += (30, 40, 0)  # left shoulder 5 cm off
    pa[3] += (0, 0, 100)  # right shoulder 10 cm off
    pa[4] += (60, 0, 0)  # left hip 6 cm: hip centre moves 3 cm
    pa[8] = np.nan  # left wrist not predicted
    pb = B.copy()
    pb[0] += (0, 290, 0)  # head 29 cm: still matched
    far = skel((-3000, 0, 3000))
    gt = gt_json(frames3d=[[A, B]])
    res = errors3d(
        gt,
        [pred3(0, pa, 0.9, support=2), pred3(0, pb, 0.8, support=3), pred3(0, far, 0.7, support=1)],
    )
    assert res["num_matched"] == 2 and res["num_unmatched_predictions"] == 1
    assert res["num_gt"] == 2 and res["num_missed_gt"] == 0
    assert set(res["groups"]) == {"2", "3"}
    g2, g3 = res["groups"]["2"], res["groups"]["3"]
    assert g2["share"] == 50.0 and g3["share"] == 50.0 and g2["count"] == 1
    assert g2["parts"]["Shld"]["mean"] == pytest.approx(7.5)
    assert g2["parts"]["Shld"]["std"] == pytest.approx(2.5)
    assert g2["parts"]["Hip"]["mean"] == pytest.approx(3.0)
    assert g2["parts"]["Wrist"]["n"] == 1 and g2["parts"]["Wrist"]["mean"] == pytest.approx(0.0)
    assert g2["parts"]["avg"]["n"] == 7
    assert g2["parts"]["avg"]["mean"] == pytest.approx((5 + 10 + 6) / 7)
    assert g3["parts"]["Head"]["mean"] == pytest.approx(29.0)
    assert g3["parts"]["Neck"]["mean"] == pytest.approx(0.0)
    assert g2["mvor"]["Shoulder"] == pytest.approx(7.5)
    assert g2["mvor"]["Hip"] == pytest.approx(3.0)
    # The MVOR variant averages the left and right means: no left wrist, no Wrist value.
    assert g2["mvor"]["Wrist"] is None and g2["mvor"]["Average"] is None
    assert res["all"]["mvor"]["Shoulder"] == pytest.approx((2.5 + 5.0) / 2)
    assert res["all"]["mvor"]["Hip"] == pytest.approx(1.5)
    assert res["all"]["mvor"]["Average"] == pytest.approx((3.75 + 1.5) / 4)
    assert res["all"]["count"] == 2
    assert res["all"]["parts"]["Head"]["mean"] == pytest.approx(14.5)
    assert res["all"]["parts"]["Head"]["std"] == pytest.approx(14.5)


def test_errors3d_matching_rule():
    A = skel()
    near, nearer = A.copy(), A.copy()
    near[:2] += (0, 0, 100)
    nearer[:2] += (0, 0, 50)
    gt = gt_json(frames3d=[[A]])
    res = errors3d(gt, [pred3(0, near, 0.9), pred3(0, nearer, 0.1)])
    # One-to-one: the closer prediction takes the skeleton even with a lower score.
    assert res["num_matched"] == 1
    assert res["all"]["parts"]["Head"]["mean"] == pytest.approx(5.0)
    tied = A.copy()
    tied[:2] += (0, 0, 50)
    res = errors3d(gt, [pred3(0, tied, 0.2, 2), pred3(0, tied, 0.9, 3)])
    assert list(res["groups"]) == ["3"]  # tie → higher score
    off = A.copy()
    off[1] += (0, 0, 301)  # neck beyond 30 cm
    assert errors3d(gt, [pred3(0, off)])["num_matched"] == 0
    off[1] = np.nan  # no neck at all
    assert errors3d(gt, [pred3(0, off)])["num_matched"] == 0
    assert errors3d(gt, [pred3(0, off)], max_dist_mm=400)["num_matched"] == 0
    ok = A.copy()
    ok[1] += (0, 0, 301)
    assert errors3d(gt, [pred3(0, ok)], max_dist_mm=400)["num_matched"] == 1
    # Greedy, not a global assignment: the closest pair first (p-A 1 cm), then q-B (29 cm),
    # although p-B (24 cm) + q-A (4 cm) would have a lower total.
    B = A + (250, 0, 0)
    p = A + (10, 0, 0)
    q = A + (-40, 0, 0)
    pairs = match_frame3d(
        np.stack([p, q]), np.ones((2, 10), bool), [1, 1], np.stack([A, B]), np.ones((2, 10), bool)
    )
    assert pairs == [(0, 0), (1, 1)]
    assert (
        match_frame3d(
            np.zeros((0, 10, 3)), np.zeros((0, 10), bool), [], np.stack([A]), np.ones((1, 10), bool)
        )
        == []
    )


def test_errors3d_mvor_zero_joints_missing_and_support_groups():
    rng = np.random.default_rng(5)
    frames = [[skel((1000 * k, 0, 3000), rng) for k in range(3)] for _ in range(4)]
    gt = gt_json(frames3d=frames)
    preds = []
    for f, people in enumerate(frames):
        for k, s in enumerate(people):
            p = s + rng.normal(0, 20, s.shape)
            preds.append(pred3(f, p, float(rng.random()), support=1 + (f + k) % 3))
    res = errors3d(gt, preds)
    assert res["num_matched"] == 12 and sum(g["count"] for g in res["groups"].values()) == 12
    assert sum(g["share"] for g in res["groups"].values()) == pytest.approx(100.0)
    # Oracle: pooled errors by group.
    for s, g in res["groups"].items():
        errs = []
        for f, people in enumerate(frames):
            for k, person3 in enumerate(people):
                e = preds[f * 3 + k]
                if e["support"] == int(s):
                    p = np.asarray(e["keypoints3D"]).reshape(10, 3)
                    errs.append(np.linalg.norm(p - person3, axis=1)[[6, 7]])
        errs = np.concatenate(errs) / 10
        assert g["parts"]["Elbow"]["mean"] == pytest.approx(errs.mean())
        assert g["parts"]["Elbow"]["std"] == pytest.approx(errs.std())


def test_detect3d_known_curve():
    A, B, C = (skel((1000 * k, 0, 3000), np.random.default_rng(k)) for k in range(3))
    gt = gt_json(frames3d=[[A, B], [C]])
    preds = [
        pred3(0, A, 0.9),
        pred3(0, skel((-4000, 0, 3000)), 0.8),
        pred3(1, C + 10, 0.7),
        pred3(0, A + 5, 0.6),
    ]  # the last duplicates A: false positive
    res = detect3d(gt, preds)
    assert res["tp"] == [True, False, True, False]
    np.testing.assert_allclose(res["precision"], [1, 0.5, 2 / 3, 0.5])
    np.testing.assert_allclose(res["recall"], [1 / 3, 1 / 3, 2 / 3, 2 / 3])
    assert res["ap"] == pytest.approx(1 / 3 + 1 / 3 * 2 / 3)
    assert res["num_gt"] == 3 and res["max_recall"] == pytest.approx(2 / 3)
    # Score order decides which duplicate is the true positive.
    res = detect3d(gt, [pred3(0, A + 5, 0.95), pred3(0, A, 0.9)])
    assert res["tp"] == [True, False]
    # A ground truth without a neck cannot be matched and is left out of recall.
    Cn = C.copy()
    Cn[1] = np.nan
    res = detect3d(gt_json(frames3d=[[A, Cn]]), [pred3(0, A)])
    assert res["num_gt"] == 1 and res["num_gt_ignored"] == 1 and res["ap"] == 1.0
    assert detect3d(gt, [])["ap"] == 0.0


def ap_oracle(tp: np.ndarray, num_gt: int) -> float:
    """AP by its definition: mean over recall steps of the best precision at that recall or
    beyond (all-point interpolation)."""
    n = len(tp)
    prec = [tp[: i + 1].sum() / (i + 1) for i in range(n)]
    rec = [tp[: i + 1].sum() / num_gt for i in range(n)]
    ap = 0.0
    for i in range(n):
        if tp[i]:
            ap += max(prec[j] for j in range(n) if rec[j] >= rec[i]) / num_gt
    return ap


@pytest.mark.parametrize("seed", range(5))
def test_average_precision_against_definition(seed):
    rng = np.random.default_rng(seed)
    n, num_gt = int(rng.integers(1, 30)), int(rng.integers(1, 20))
    tp = rng.random(n) < 0.6
    tp[np.cumsum(tp) > num_gt] = False
    ctp = np.cumsum(tp)
    ap = average_precision(ctp / num_gt, ctp / np.arange(1, n + 1))
    assert ap == pytest.approx(ap_oracle(tp, num_gt), abs=1e-12)


def test_predictions3d_from_arrays_and_bad_input():
    A = skel()
    gt = gt_json(frames3d=[[A]])
    fid = str(image_id_of(1, 1, 0))
    valid = np.ones((1, 10), bool)
    valid[0, 9] = False
    preds = predictions3d_from_arrays(fid, A[None], valid, np.array([0.5]), np.array([2]))
    assert preds[0]["keypoints3D"][27:] == [None, None, None]
    res = errors3d(gt, json.loads(json.dumps(preds)))
    assert res["groups"]["2"]["parts"]["Wrist"]["n"] == 1
    with pytest.raises(ValueError, match="image_ids '1_2' is not a frame of the ground truth"):
        errors3d(gt, [pred3(0, A) | {"image_ids": "1_2"}])
    with pytest.raises(ValueError, match=r"\[0\]: 'keypoints3D': 36 numbers is not an accepted"):
        detect3d(gt, [pred3(0, A) | {"keypoints3D": [1.0] * 36}])
    with pytest.raises(ValueError, match="missing key 'support'"):
        errors3d(gt, [{k: v for k, v in pred3(0, A).items() if k != "support"}])
    detect3d(gt, [{k: v for k, v in pred3(0, A).items() if k != "support"}])
    with pytest.raises(ValueError, match="support must be >= 1"):
        errors3d(gt, [pred3(0, A, support=0)])
    with pytest.raises(ValueError, match="score nan is not finite"):
        detect3d(gt, [pred3(0, A, float("nan"))])
    with pytest.raises(ValueError, match=r"expected joints \(N, 10, 3\)"):
        predictions3d_from_arrays(fid, A[None, :5], valid, np.ones(1), np.ones(1))


def keypoints3d_layouts(joints: np.ndarray, missing: int) -> dict[str, list]:
    """One skeleton (10, 3) with joint ``missing`` absent, in every accepted layout."""
    rows3 = [None if j == missing else joints[j].tolist() for j in range(NUM_JOINTS)]
    flat3 = [None if r is None else c for r in rows3 for c in (r or [None] * 3)]
    # with v: the missing joint keeps finite coordinates and says v = 0
    rows4 = [[*joints[j].tolist(), 0.0 if j == missing else 2.0] for j in range(NUM_JOINTS)]
    extra = [[1.0, 2.0, 3.0, 2.0], [4.0, 5.0, 6.0, 1.0]]  # MVOR's two extra points: ignored
    return {
        "flat 30": flat3,
        "ten triples": rows3,
        "flat 40": [c for r in rows4 for c in r],
        "ten 4-lists": rows4,
        "flat 48 (MVOR)": [c for r in rows4 + extra for c in r],
        "twelve 4-lists (MVOR)": rows4 + extra,
    }


def test_keypoints3d_layouts_give_the_same_skeleton_and_metrics():
    from mvpose_jax.evaluate import parse_keypoints3d

    A = skel()
    P = A + np.random.default_rng(2).normal(0, 30, A.shape)
    gt = gt_json(frames3d=[[A]])
    want = P.copy()
    want[7] = np.nan
    results = {}
    for name, kp in keypoints3d_layouts(P, missing=7).items():
        np.testing.assert_array_equal(parse_keypoints3d(kp), want, err_msg=name)
        entry = pred3(0, A) | {"keypoints3D": json.loads(json.dumps(kp))}
        results[name] = (errors3d(gt, [entry]), detect3d(gt, [entry]))
        assert results[name][0]["all"]["parts"]["Elbow"]["n"] == 1, name  # joint 7 missing
    first = next(iter(results.values()))
    assert all(r == first for r in results.values())
    np.testing.assert_array_equal(parse_keypoints3d(np.asarray(P)), P)  # an array works too


@pytest.mark.parametrize(
    "kp,message",
    [
        ([[0.0] * 10] * 3, r"shape \(3, 10\) is not an accepted layout"),
        ([[1.0, 2.0, 3.0]] * 5 + [[1.0, 2.0, 3.0, 2.0]] * 5, r"10 lists of lengths \[3, 4\]"),
        ([[1.0, 2.0, 3.0]] * 12, r"shape \(12, 3\) is not an accepted layout"),
        ([1.0] * 36, "36 numbers is not an accepted layout"),
        ([1.0] * 120, "120 numbers is not an accepted layout"),
        ([[1.0, 2.0, 3.0]] * 9 + [4.0], "mixes numbers and lists"),
        ([1.0] * 29 + ["7"], r"\[point 9\]: '7' is not a number"),
        ([1.0] * 29 + [float("inf")], "infinite coordinates"),
        ({"x": 1}, "expected a list .*got dict"),
    ],
)
def test_keypoints3d_ambiguous_or_malformed_layouts_are_refused(kp, message):
    gt = gt_json(frames3d=[[skel()]])
    good = pred3(0, skel())
    for evaluate in (errors3d, detect3d):
        with pytest.raises(ValueError, match=r"<predictions>\[1\]: 'keypoints3D'.*" + message):
            evaluate(gt, [good, good | {"keypoints3D": kp}])


# ============================================================================= MVOR sample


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


# ============================================================================= CLI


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


def test_paired_errors3d_and_intervals():
    from mvpose_jax.evaluate import (
        PAIRED_GROUPS,
        error_intervals,
        error_spread,
        median_difference,
        paired_errors3d,
    )

    rng = np.random.default_rng(3)
    truths = [[skel(rng=rng)] for _ in range(40)]
    gt = gt_json(frames3d=truths)
    initial, refined = [], []
    for i, (t,) in enumerate(truths):
        a = t + rng.normal(0, 80, t.shape)
        a[:2] = t[:2] + 10.0  # head and neck within the matching distance
        b = t + (a - t) * 0.5  # every joint halfway to the truth
        initial.append(pred3(i, a, support=1 + i % 2))
        refined.append(pred3(i, b, support=1 + i % 2))
    recs = paired_errors3d(gt, {"initial": initial, "refined": refined}, "initial")
    assert len(recs) == 40 and {r["support"] for r in recs} == {1, 2}
    np.testing.assert_allclose(recs[0]["errors"]["refined"], recs[0]["errors"]["initial"] / 2)
    iv = error_intervals(recs, ("initial", "refined"), "initial", n_boot=300)
    est, lo, hi = iv["all"]["parts"]["avg"]["refined - initial"]
    assert hi < 0 and lo <= est <= hi and iv["1"]["skeletons"] == 20
    with pytest.raises(ValueError, match="differ in length"):
        paired_errors3d(gt, {"initial": initial, "refined": refined[:-1]}, "initial")
    with pytest.raises(ValueError, match="no prediction set named"):
        paired_errors3d(gt, {"initial": initial}, "refined")
    with pytest.raises(ValueError, match="sides"):
        paired_errors3d(gt, {"initial": initial}, "initial", sides="mirror")
    spread = error_spread(recs, ("initial", "refined"), gross_mm=100.0)
    body = list(PAIRED_GROUPS["avg"])
    e = np.concatenate([r["errors"]["initial"][body] for r in recs])
    assert spread["all"]["joints"] == e.size
    assert spread["all"]["initial"]["median"] == pytest.approx(np.median(e) / 10)
    assert spread["all"]["initial"]["gross_share"] == pytest.approx(np.mean(e > 100.0))
    assert spread["all"]["refined"]["median"] == pytest.approx(np.median(e) / 20)
    med = median_difference(recs, "refined", "initial", n_boot=200)
    est, lo, hi = med["all"]
    assert est == pytest.approx(-np.median(e) / 20) and lo <= est <= hi < 0
    assert set(med) == {"all", "1", "2"}


def test_paired_errors3d_side_agnostic_reads_a_mirrored_skeleton_as_its_truth():
    from mvpose_jax.evaluate import paired_errors3d

    rng = np.random.default_rng(4)
    truths = [[skel(rng=rng)] for _ in range(6)]
    gt = gt_json(frames3d=truths)
    mirrored, exact = [], []
    for i, (t,) in enumerate(truths):
        mirrored.append(pred3(i, t[FLIP_PERM]))  # every left/right label wrong
        exact.append(pred3(i, t))
    preds = {"mirrored": mirrored, "exact": exact}
    labelled = paired_errors3d(gt, preds, "exact")
    agnostic = paired_errors3d(gt, preds, "exact", sides="shoulders")
    body = [j for a, b in LR_PAIRS for j in (a, b)]
    for lab, agn in zip(labelled, agnostic):
        assert np.all(lab["errors"]["mirrored"][body] > 1.0)  # the sides differ by > 1 mm
        np.testing.assert_allclose(agn["errors"]["mirrored"], 0.0, atol=1e-6)
        np.testing.assert_allclose(agn["errors"]["exact"], lab["errors"]["exact"])


# ============================================================================= ceilings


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


# ============================================================================= failures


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
