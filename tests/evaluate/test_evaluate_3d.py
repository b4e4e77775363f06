"""3D part errors, 3D detection PR and AP, the 3D result layouts and the paired
comparisons."""

from __future__ import annotations

import json

import numpy as np
import pytest
from evaluate_data import (
    gt_json,
    pred3,
    skel,
)

from mvpose_jax.data.mvor import image_id_of
from mvpose_jax.evaluate import (
    average_precision,
    detect3d,
    errors3d,
    match_frame3d,
    predictions3d_from_arrays,
)
from mvpose_jax.skeleton import (
    FLIP_PERM,
    LR_PAIRS,
    NUM_JOINTS,
)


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
