"""Table 1's report: the paper's table layout, bootstrap intervals and paired differences
over test views, and its figures (detections per setting, precision-recall curves)."""

from __future__ import annotations

import numpy as np

from experiments import figures
from mvpose_jax import evaluate, stats
from mvpose_jax.skeleton import DRAW_EDGES, NUM_JOINTS, PCK_GROUPS

TABLE_GROUPS = ("Head", "Shld", "Elbow", "Wrist", "Hip")


_GROUP = {"Head": "Head", "Shld": "Shou", "Elbow": "Elbo", "Wrist": "Wris", "Hip": "Hip"}


def pck_row(report: dict) -> dict:
    """Table-1 groups (Head, Shld, Elbow, Wrist, Hip, Avg) from a pck2d report (already in %)."""
    groups = report.get("groups", report)
    aliases = {
        "Head": ("Head",),
        "Shld": ("Shld", "Shou"),
        "Elbow": ("Elbow", "Elbo"),
        "Wrist": ("Wrist", "Wris"),
        "Hip": ("Hip",),
    }
    row = {}
    for name, keys in aliases.items():
        val = next((groups[k] for k in keys if k in groups), None)
        if val is None:
            raise ValueError(f"pck2d report has no group {name} (keys {sorted(groups)})")
        row[name] = float(val)
    row["Avg"] = float(np.mean([row[g] for g in TABLE_GROUPS]))
    return row


def format_table(rows: dict[str, dict], title: str) -> str:
    """The paper's Table 1 layout: one row per setting, PCK per part group and average."""
    w = max([26] + [len(n) + 1 for n in rows])
    lines = [title, f"{'Setting':{w}s}" + "".join(f"{g:>7s}" for g in TABLE_GROUPS + ("Avg",))]
    for name, row in rows.items():
        lines.append(f"{name:{w}s}" + "".join(f"{row[g]:7.1f}" for g in TABLE_GROUPS + ("Avg",)))
    return "\n".join(lines)


def format_intervals(records: dict, order, title: str) -> str:
    w = max([26] + [len(n) + 1 for n in order])
    lines = [title, f"{'Setting':{w}s}" + "".join(f"{g:>20s}" for g in TABLE_GROUPS + ("Avg",))]
    for name in order:
        iv = records[name]
        cells = "".join(f"{stats.format_ci(*(x / 100 for x in iv[g])):>20s}" for g in iv)
        lines.append(f"{name:{w}s}{cells}")
    return "\n".join(lines)


#: Table 1's columns and their joints (Avg: every joint, as the mean of the five groups).
TABLE1_COLUMNS = {
    **{name: PCK_GROUPS[_GROUP[name]] for name in TABLE_GROUPS},
    "Avg": tuple(range(NUM_JOINTS)),
}


def pck_intervals(report: dict, n_boot: int, seed: int) -> dict:
    """(estimate, low, high) per Table 1 column from pck2d's rows, resampling test images."""
    return evaluate.pck_intervals(report, columns=TABLE1_COLUMNS, n_boot=n_boot, seed=seed)


def pck_by_size(report: dict, edges, n_boot: int, seed: int) -> list[dict]:
    """PCK by person size (:func:`mvpose_jax.evaluate.pck_by_size`) in Table 1's columns."""
    return evaluate.pck_by_size(report, edges, columns=TABLE1_COLUMNS, n_boot=n_boot, seed=seed)


def format_by_size(records: dict[str, list[dict]], title: str, columns=("Avg", "Wrist")) -> str:
    """One row per setting, per size bin the ``columns`` with their intervals; the header
    gives each bin's edges (an upper edge of 10,000 px or more as none) and its people."""
    first = next(iter(records.values()))
    w = max([26] + [len(n) + 1 for n in records])
    cell = 20
    bins = [
        (f"{b['lo']:.0f}-{b['hi']:.0f} px" if b["hi"] < 1e4 else f">= {b['lo']:.0f} px")
        + f" ({b['persons']} people)"
        for b in first
    ]
    head = "".join(f"{b:^{cell * len(columns)}s}" for b in bins)
    lines = [
        title,
        f"{'':{w}s}" + head,
        f"{'Setting':{w}s}" + "".join(f"{c:>{cell}s}" for _ in first for c in columns),
    ]
    for name, per_bin in records.items():
        cells = ""
        for b in per_bin:
            for c in columns:
                iv = b["pck"].get(c)
                text = stats.format_ci(*(x / 100 for x in iv)) if iv else "-"
                cells += f"{text:>{cell}s}"
        lines.append(f"{name:{w}s}{cells}")
    return "\n".join(lines)


def pck_differences(rep_a: dict, rep_b: dict, n_boot: int, seed: int) -> dict:
    """Paired (estimate, low, high) of PCK(a) - PCK(b) per column, resampling test images."""
    return evaluate.pck_differences(rep_a, rep_b, columns=TABLE1_COLUMNS, n_boot=n_boot, seed=seed)


def worst_views(report: dict, num: int) -> list[int]:
    """Image ids of the ``num`` test views with the most wrong joints (ties: more people)."""
    ids, correct = report["rows"]["image_ids"], report["rows"]["correct"]
    images, inv = np.unique(ids, return_inverse=True)
    wrong = np.bincount(inv, weights=(~correct).sum(1), minlength=len(images))
    people = np.bincount(inv, minlength=len(images))
    order = np.lexsort((-people, -wrong))
    return [int(images[i]) for i in order[:num]]


def draw_detections(path, samples: list[tuple[np.ndarray, dict[str, object], list]], dpi: int = 90):
    """Figure: rows = sample views, columns = settings; skeletons drawn over the image
    (valid ones), annotated joints as white crosses."""
    plt = figures.pyplot()

    names = list(samples[0][1]) if samples else []
    fig, axes = plt.subplots(
        len(samples),
        max(len(names), 1),
        squeeze=False,
        figsize=(3.2 * max(len(names), 1), 2.5 * len(samples)),
    )
    colors = plt.cm.tab10.colors
    for r, (img, by_setting, gt) in enumerate(samples):
        for c, name in enumerate(names):
            ax = axes[r, c]
            ax.imshow(img)
            for kp in gt:
                vis = kp[:, 2] > 0
                ax.plot(kp[vis, 0], kp[vis, 1], "w+", ms=4)
            sk = by_setting[name]
            for p in np.flatnonzero(np.asarray(sk.valid)):
                uv = np.asarray(sk.uv[p])
                for a, b in DRAW_EDGES:
                    ax.plot(uv[[a, b], 0], uv[[a, b], 1], "-", color=colors[p % 10], lw=1.5)
            ax.set_axis_off()
            if r == 0:
                ax.set_title(name, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def draw_pr_curves(path, records: dict, order) -> None:
    plt = figures.pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    for k, name in enumerate(order):
        pr = records[name]["test_precision_recall"]
        if len(pr["recall"]) == 0:
            continue
        ax.plot(
            pr["recall"],
            pr["precision"],
            "-",
            color=plt.cm.tab10.colors[k % 10],
            label=f"{name} (AP {pr['ap']:.2f})",
        )
        p = pr["at_operating_point"]
        ax.plot([p["recall"]], [p["precision"]], "o", color=plt.cm.tab10.colors[k % 10])
    ax.set_xlabel("recall (people)")
    ax.set_ylabel("precision")
    ax.set_title("2D person detection on the test rigs (dots: operating point)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_table1(workdir, rows, extra_rows, figure_samples, sample_ids, order, title) -> str:
    """Prints and writes ``table.txt`` (and the extra datasets' tables) and the figure."""
    table = format_table(rows, title)
    for e_name, e_rows in extra_rows.items():
        table += "\n\n" + format_table(
            {n: e_rows[n] for n in order if n in e_rows}, f"Table 1 on {e_name}"
        )
    print(table)
    (workdir / "table.txt").write_text(table + "\n")
    if sample_ids:
        samples = []
        for iid in sample_ids:
            by = {n: figure_samples[n][iid][1] for n in order if iid in figure_samples.get(n, {})}
            first = figure_samples[order[0]][iid]
            samples.append((first[0], by, list(first[2])))
        draw_detections(workdir / "detections.png", samples)
    return table


def jsonable(x):
    """``x`` with str keys, Python numbers and lists (NaN and inf as None): JSON as is."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if np.isfinite(x) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    return x
