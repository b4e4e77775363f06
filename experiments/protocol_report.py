"""The protocol's report (``experiments/protocol.py``): the runs' measures pooled over the
folds' test days, their paired differences, and the printed tables."""

from __future__ import annotations

import json
import pathlib

import numpy as np

from mvpose_jax import evaluate
from mvpose_jax.detector.evaluation import PEAK_PCK_COLUMNS, peak_pck_columns
from mvpose_jax.skeleton import NUM_JOINTS, PCK_GROUPS
from mvpose_jax.stats import bootstrap_ratio, bootstrap_ratio_difference

#: the pipeline runs compared on the test days: (detector adapted, 3DPS adapted, prior and
#: part lengths fitted on the training days).
RUNS = {
    "shipped": (False, False, False),
    "detector": (True, False, True),
    "adapted": (True, True, True),
}
#: the paired differences reported.
DIFFERENCES = (("adapted", "shipped"), ("adapted", "detector"), ("detector", "shipped"))


def _load_list(path) -> list:
    return json.loads(pathlib.Path(path).read_text())


def _pooled_peaks(fold_dirs: list[pathlib.Path], boot: dict) -> dict:
    """Detector peak PCK (%) of the shipped and fine-tuned detectors over the folds' test
    images, with intervals and the paired difference."""
    cols = {}
    for name in ("shipped", "adapted"):
        hit, counted = [], []
        for fold_dir in fold_dirs:
            saved = json.loads((fold_dir / "peaks.json").read_text())[name]
            hit.append(np.asarray(saved["hit"], bool).reshape(-1, NUM_JOINTS))
            counted.append(np.asarray(saved["counted"], bool).reshape(hit[-1].shape))
        cols[name] = peak_pck_columns(np.concatenate(hit), np.concatenate(counted))
    out = {
        name: {c: _percent(bootstrap_ratio(*cols[name][c], **boot)) for c in PEAK_PCK_COLUMNS}
        for name in cols
    }
    out["adapted - shipped"] = {
        c: _percent(bootstrap_ratio_difference(*cols["adapted"][c], *cols["shipped"][c], **boot))
        for c in PEAK_PCK_COLUMNS
    }
    out["images"] = int(len(cols["shipped"]["mean"][0]))
    return out


def _percent(t) -> tuple[float, float, float]:
    return tuple(100.0 * float(x) for x in t)


def _support_table(records: list[dict], name: str, config) -> dict:
    """Per support: skeletons, mean avg† error (cm) with its interval, median, gross share."""
    boot = dict(n_boot=int(config.eval.n_boot), seed=int(config.eval.seed))
    means = evaluate.error_intervals(records, (name,), name, **boot)
    spread = evaluate.error_spread(records, (name,), gross_mm=float(config.eval.gross_mm))
    return {
        s: {
            "skeletons": means[s]["skeletons"],
            "mean_cm": means[s]["parts"]["avg"][name],
            "median_cm": spread[s][name]["median"],
            "gross_share": spread[s][name]["gross_share"],
        }
        for s in means
    }


def summarise(ds, test_days, fold_dirs: list[pathlib.Path], config) -> dict:
    """The runs' measures pooled over the folds' test days (each fold's outputs in its
    folder of ``fold_dirs``), and their paired differences."""
    test_days = sorted(int(d) for d in test_days)
    test_ds = ds.split(test_days)
    thresh = float(config.eval.pck_thresh)
    boot = dict(n_boot=int(config.eval.n_boot), seed=int(config.eval.seed))
    dets = {r: [] for r in RUNS}
    preds = {r: [] for r in RUNS}
    for fold_dir in fold_dirs:
        for r in RUNS:
            run_dir = fold_dir / "runs" / r
            dets[r] += _load_list(run_dir / "detections2d.json")
            preds[r] += _load_list(run_dir / "predictions3d.json")
    reports, runs = {}, {}
    for r in RUNS:
        reports[r] = evaluate.pck2d(
            test_ds, dets[r], thresh, keypoints="keypoints", return_rows=True
        )
        records = evaluate.paired_errors3d(test_ds, {r: preds[r]}, r)
        det3d = evaluate.detect3d(test_ds, preds[r])
        runs[r] = {
            "pck": {k: reports[r][k] for k in (*PCK_GROUPS, "mean")},
            "pck_interval": evaluate.pck_intervals(reports[r], **boot),
            "persons": reports[r]["num_persons"],
            "errors3d": _support_table(records, r, config),
            "ap3d": det3d["ap"],
        }
    paired = evaluate.truth_paired_errors3d(test_ds, preds, "adapted")
    peaks = _pooled_peaks(fold_dirs, boot)
    diffs = {}
    for a, b in DIFFERENCES:
        iv = evaluate.error_intervals(paired, (a, b), b, **boot)
        diffs[f"{a} - {b}"] = {
            "pck": evaluate.pck_differences(reports[a], reports[b], **boot),
            "error3d_cm": {
                s: {"skeletons": g["skeletons"], "mean": g["parts"]["avg"][f"{a} - {b}"]}
                for s, g in iv.items()
            },
            "median3d_cm": evaluate.median_difference(paired, a, b, **boot),
        }
    return {
        "test_days": test_days,
        "detector_peak_pck": peaks,
        "runs": runs,
        "differences": diffs,
        "paired_persons3d": len(paired),
        "note": (
            f"pck: every single-view skeleton, MVOR's PCK@{thresh} on the 10 joints; "
            "errors3d: avg† (every joint but head and neck), each run's own matched skeletons "
            "by its support; "
            "differences: pck paired by person (intervals over test images), 3D paired by "
            "annotated person matched in every run, grouped by the adapted run's support"
        ),
    }


def _ci(t, digits=1) -> str:
    est, lo, hi = t
    return f"{est:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def format_summary(summary: dict) -> str:
    """The protocol's tables: single-view PCK, 3D error by support, AP, paired differences."""
    runs = summary["runs"]
    peaks = summary["detector_peak_pck"]
    cols = (*PCK_GROUPS, "mean")
    lines = [f"Test days {summary['test_days']}", "", "Detector peak PCK@0.2 (%)"]
    for name in ("shipped", "adapted", "adapted - shipped"):
        lines.append(
            f"{name:<18}"
            + "".join(f"{peaks[name][c][0]:8.1f}" for c in cols)
            + f"   mean {_ci(peaks[name]['mean'])}"
        )
    lines += ["", "Single-view PCK@0.2 (%)"]
    lines.append(f"{'run':<10}" + "".join(f"{c:>8}" for c in cols) + "   mean, 95 % interval")
    for r, m in runs.items():
        lines.append(
            f"{r:<10}"
            + "".join(f"{m['pck'][c]:8.1f}" for c in cols)
            + f"   {_ci(m['pck_interval']['mean'])} ({m['persons']} persons)"
        )
    lines += ["", "3D error of the refined parts (avg†, cm): mean [95 %], median, share > 50 cm"]
    for r, m in runs.items():
        for s, g in m["errors3d"].items():
            lines.append(
                f"{r:<10} support {s:>3} ({g['skeletons']:>4} skeletons): {_ci(g['mean_cm'])}, "
                f"median {g['median_cm']:.1f}, {100 * g['gross_share']:.1f} %"
            )
        lines.append(f"{r:<10} 3D detection AP {m['ap3d']:.3f}")
    lines += ["", f"Paired differences ({summary['paired_persons3d']} 3D persons in every run)"]
    for name, d in summary["differences"].items():
        lines.append(f"{name}: PCK mean {_ci(d['pck']['mean'])} points")
        for s, g in d["error3d_cm"].items():
            med = d["median3d_cm"].get(s)
            lines.append(
                f"    3D support {s:>3} ({g['skeletons']:>4}): mean {_ci(g['mean'])} cm"
                + (f", median {_ci(med)} cm" if med else "")
            )
    return "\n".join(lines)
