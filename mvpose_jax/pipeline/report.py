"""The paper-style report of a pipeline run's metrics."""

from __future__ import annotations

from mvpose_jax import evaluate
from mvpose_jax.pipeline.frames import format_view_quality
from mvpose_jax.stats import format_ci

__all__ = ["failure_line", "format_change", "format_report"]


def format_change(change: dict, spread: dict | None = None) -> str:
    """The refined joints' mean error before and after refinement, with 95 % intervals over
    skeletons, per number of supporting views; with ``spread`` (:func:`evaluate.error_spread`)
    also the share of joints off by more than 50 cm, before and after."""
    lines = ["Refined joints (avg†), mean error in cm with 95 % bootstrap intervals over skeletons"]
    for s, g in change.items():
        c = g["parts"]["avg"]
        ci = {k: format_ci(*v, scale=1.0) for k, v in c.items()}
        line = (
            f"  support {s:>3} ({g['skeletons']:>3} skeletons): initial {ci['initial']} -> "
            f"refined {ci['refined']}, refined - initial {ci['refined - initial']}"
        )
        if spread and s in spread:
            a, b = spread[s]["initial"]["gross_share"], spread[s]["refined"]["gross_share"]
            line += f"; joints > 50 cm {100 * a:.1f} -> {100 * b:.1f} %"
        lines.append(line)
    return "\n".join(lines)


def failure_line(metrics: dict) -> str:
    """One line on the failed frames of :func:`evaluate_records`'s metrics ("" if none)."""
    n = metrics.get("num_failed_frames", 0)
    if not n:
        return ""
    total = n + metrics["num_frames"]
    return f"{n} of {total} frames failed: their errors are in {metrics['errors_file']}"


def format_report(metrics: dict, title: str = "") -> str:
    """The paper-style tables of :func:`evaluate_records`'s metrics (a table whose ground
    truth the dataset lacks is replaced by a line saying so)."""
    refined = "refine" in metrics["stages"]
    lines = []
    if title:
        lines += [title, "=" * len(title)]
    failed = failure_line(metrics)
    lines.append(
        f"stages run: {' -> '.join(metrics['stages'])}   frames: {metrics['num_frames']}"
        + (f" ({failed})" if failed else "")
    )
    quality = format_view_quality(metrics["view_quality"]) if metrics.get("view_quality") else ""
    if quality:
        lines += [quality]
    lines += ["", "Single-view PCK@0.2 (MVOR protocol), every single-view skeleton (Table 1)"]
    if metrics["pck2d"] is None:
        lines += ["(no 2D keypoint annotations in the dataset: no PCK)", ""]
    else:
        lines += [evaluate.format_pck(metrics["pck2d"])]
        if "mean_interval" in metrics["pck2d"]:
            est, lo, hi = metrics["pck2d"]["mean_interval"]
            lines += [f"  mean {est:.1f} [{lo:.1f}, {hi:.1f}] (95 % bootstrap over views)"]
        lines += [""]
    if metrics["errors3d"] is None:
        lines += [
            "(no 3D annotations in the dataset: no 3D error or detection tables; "
            f"{metrics['num_skeletons']} 3D skeletons and {metrics['num_detections2d']} "
            f"single-view skeletons written to {metrics['files']['predictions3d']} and "
            f"{metrics['files']['detections2d']})"
        ]
        return "\n".join(lines)
    lines += [
        "Initial 3D skeletons (after fusion)",
        evaluate.format_errors3d(metrics["errors3d_initial"]),
        "",
    ]
    if refined:
        lines += ["After multi-view refinement", evaluate.format_errors3d(metrics["errors3d"]), ""]
    else:
        lines += ["(refinement did not run: no 'after' table)", ""]
    change = metrics.get("refinement_change")
    if change:
        lines += [format_change(change, metrics.get("refinement_spread")), ""]
    lines += [
        "3D detection after fusion" + (" and refinement" if refined else ""),
        evaluate.format_detect3d(metrics["detect3d"]),
    ]
    return "\n".join(lines)
