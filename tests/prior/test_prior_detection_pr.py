"""Figure 4(b)'s precision-recall of fused detections, pinned to the numbers it gave before
it moved onto the evaluator's matcher (``evaluate.detection_pr``, ``closest="max"``,
``inclusive=False``).

The expected values below were computed by the prior's own matcher and AP
(``prior/crossval.py``'s ``detection_pr`` and ``average_precision(precision, recall)``)
before they were removed; the input is a fixed random scene plus two frames built to
tell the matching rules apart (a detection exactly ``tp_mm`` away; a detection that is
closer to one person by the mean of its head and neck distances and to another by their
maximum).
"""

import numpy as np
import pytest

from mvpose_jax import evaluate
from mvpose_jax.skeleton import HEAD, NECK, NUM_JOINTS


def _pr_input(seed=26, n_frames=12):
    """(truth per frame, fused detections per frame)."""
    rng = np.random.default_rng(seed)
    truth, fused = [], []
    for _ in range(n_frames):
        g = int(rng.integers(0, 4))
        gt = np.round(rng.uniform(-2000, 2000, (g, NUM_JOINTS, 3)))
        gv = rng.random((g, NUM_JOINTS)) > 0.1
        truth.append((gt, gv))
        dets = []
        for _ in range(int(rng.integers(0, 6))):
            if g and rng.random() < 0.8:
                person = gt[rng.integers(0, g)]
                sigma = rng.choice([30.0, 80.0, 160.0])
                joints = person + rng.normal(0, sigma, (NUM_JOINTS, 3))
            else:
                joints = rng.uniform(-2000, 2000, (NUM_JOINTS, 3))
            valid = rng.random(NUM_JOINTS) > 0.1
            score = float(np.round(rng.random(), 1))  # rounded: ties in the ranking
            dets.append(
                {"joints": joints, "valid": valid, "score": score, "prob_score": rng.random()}
            )
        fused.append(dets)
    a = np.zeros((NUM_JOINTS, 3))
    a[:, 2] = np.arange(NUM_JOINTS) * 100.0
    ok = np.ones(NUM_JOINTS, bool)
    # exactly 300 mm from the person's head and neck: inside "<=", outside "<"
    truth.append((a[None], ok[None]))
    fused.append([{"joints": a + [300.0, 0, 0], "valid": ok, "score": 0.55, "prob_score": 0.55}])
    # people A (a) and B (a + 300 mm in y); the first detection is 100 / 250 mm from A's
    # head / neck and 200 / 200 from B's: A by the mean, B by the max. The second is near
    # A only, so it is a true positive by the max rule and a false one by the mean rule.
    truth.append((np.stack([a, a + [0.0, 300.0, 0.0]]), np.stack([ok, ok])))
    d1 = a.copy()
    d1[HEAD] += [0.0, 100.0, 0.0]
    d1[NECK] += [np.sqrt(27343.75), 187.5, 0.0]
    fused.append(
        [
            {"joints": d1, "valid": ok, "score": 0.95, "prob_score": 0.95},
            {"joints": a + [0.0, -100.0, 0.0], "valid": ok, "score": 0.9, "prob_score": 0.9},
        ]
    )
    return truth, fused


# (score_key, tp_mm) -> (ap, tp flags in ranking order, num_gt, num_det, max_recall,
# precision_at_max_recall, precision_at_recall(0.2)), from the prior's matcher before.
BEFORE = {
    ("score", 300.0): (
        0.13520339309812993,
        "011001000000001000001000010000",
        19,
        30,
        0.3157894736842105,
        0.2,
        0.26666666666666666,
    ),
    ("score", 150.0): (
        0.06585695006747638,
        "001001000000001000001000010000",
        19,
        30,
        0.2631578947368421,
        0.16666666666666666,
        0.19230769230769232,
    ),
    ("prob_score", 300.0): (
        0.1669172932330827,
        "001110100000011000000000000000",
        19,
        30,
        0.3157894736842105,
        0.2,
        0.5714285714285714,
    ),
    ("prob_score", 150.0): (
        0.10275689223057644,
        "000110100000011000000000000000",
        19,
        30,
        0.2631578947368421,
        0.16666666666666666,
        0.3333333333333333,
    ),
}


@pytest.mark.parametrize("score_key, tp_mm", sorted(BEFORE))
def test_detection_pr_gives_the_prior_experiments_numbers(score_key, tp_mm):
    truth, fused = _pr_input()
    ap, flags, num_gt, num_det, max_recall, p_max, p_02 = BEFORE[(score_key, tp_mm)]
    pr = evaluate.detection_pr(truth, fused, tp_mm=tp_mm, score_key=score_key)
    tp = np.array([c == "1" for c in flags])
    ctp = np.cumsum(tp)
    # the matcher's output is bit-identical: the same true positives, hence the same curve
    assert pr["precision"] == (ctp / np.arange(1, num_det + 1)).tolist()
    assert pr["recall"] == (ctp / num_gt).tolist()
    assert (pr["num_gt"], pr["num_det"], pr["num_tp"]) == (num_gt, num_det, int(tp.sum()))
    assert pr["max_recall"] == max_recall and pr["precision_at_max_recall"] == p_max
    assert evaluate.precision_at_recall(pr, 0.2) == p_02
    # AP: the same area; the one average_precision skips the zero-width steps the prior's
    # copy summed, so the float sum may differ in its last bit (a few 1e-16), no more.
    assert pr["ap"] == pytest.approx(ap, rel=0, abs=1e-15)


def test_the_matching_rules_differ_where_the_input_says():
    truth, fused = _pr_input()
    sub = truth[-2:]  # the edge frame, then the tie frame
    dets = [(fi, d["joints"], d["valid"], d["score"]) for fi in (0, 1) for d in fused[-2 + fi]]
    # ranking: the tie frame's two detections (0.95, 0.9), then the edge one (0.55)
    for closest, inclusive, want in (
        ("max", False, [True, True, False]),
        ("max", True, [True, True, True]),
        ("mean", True, [True, False, True]),
        ("mean", False, [True, False, False]),
    ):
        order, tp, num_gt, ignored = evaluate.match_detections3d(
            sub, dets, max_dist_mm=300.0, closest=closest, inclusive=inclusive
        )
        assert order == [1, 2, 0] and tp.tolist() == want and (num_gt, ignored) == (3, 0)
    with pytest.raises(ValueError, match="closest must be one of"):
        evaluate.match_detections3d(sub, dets, closest="min")
