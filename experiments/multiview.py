"""Table 2 of the paper: multi-view RGB-D refinement, errors by number of supporting views.

    python -m experiments.multiview --config=configs/multiview.py[:smoke] \
        [--workdir=outputs/multiview]
    python -m experiments.multiview --config=configs/multiview.py:chain \
        --workdir=outputs/multiview_chain   # real chain; :chain_smoke runs one frame

Writes ``metrics.json``, ``table2.txt``, ``skeletons3d_*.png`` (before / after / truth) and
``projections_*.png`` (every view) under the workdir.
"""

import json
import pathlib

import numpy as np
from absl import app, flags
from ml_collections import config_flags

from mvpose_jax import runtime

_CONFIG = config_flags.DEFINE_config_file("config", "configs/multiview.py", lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", "outputs/multiview", "where results go")

GROUPS = ("Head", "Neck", "Shld", "Hip", "Elbow", "Wrist", "avg")


def format_table(metrics: dict, columns: list[str]) -> str:
    lines = []
    head = f"{'Part':<7}" + "".join(
        f"| {s} view(s): " + " / ".join(columns) + " " for s in ("1", "2", "3")
    )
    lines.append(head)
    for g in GROUPS:
        row = f"{g:<7}"
        for s in ("1", "2", "3"):
            cells = []
            for c in columns:
                part = metrics[c]["groups"].get(s, {}).get("parts", {}).get(g)
                cells.append(
                    "-"
                    if not part or part.get("mean") is None
                    else f"{part['mean']:.0f}±{part['std']:.0f}"
                )
            row += "| " + " / ".join(f"{x:>7}" for x in cells) + " "
        lines.append(row)
    share = {s: metrics[columns[0]]["groups"].get(s, {}).get("share") for s in ("1", "2", "3")}
    lines.append(
        "supporting views: "
        + ", ".join(f"{s}: {v:.0f}%" if v is not None else f"{s}: -" for s, v in share.items())
    )
    return "\n".join(lines)


def figures(examples, workdir: pathlib.Path) -> list[str]:
    from mvpose_jax import viz

    paths = []
    for n, ex in enumerate(examples):
        frame, inp, out = ex["frame"], ex["inp"], ex["out"]
        P, N = len(inp["gt"]), len(inp["init"])
        joints = np.concatenate([inp["gt"], out["initial"], out["after_opt"]])
        valid = np.concatenate([inp["valid"], inp["init_valid"], inp["init_valid"]])
        colors = [viz.person_color(p) for p in range(P)] + [
            viz.person_color(p) for p in range(N)
        ] * 2
        styles = ["--"] * P + [":"] * N + ["-"] * N
        labels = (
            [f"truth {p}" for p in range(P)]
            + [f"initial {p}" for p in range(N)]
            + [f"refined {p}" for p in range(N)]
        )
        fig = viz.plot_skeletons_3d(
            joints,
            valid,
            colors=colors,
            styles=styles,
            labels=labels,
            rig=frame.rig,
            title=f"{frame.frame_id}: -- truth, : initial, - refined",
        )
        paths.append(viz.save_figure(fig, workdir / f"skeletons3d_{n}.png"))
        uv, vis = viz.project_skeletons(
            frame.rig,
            np.concatenate([out["initial"], out["after_opt"]]),
            np.concatenate([inp["init_valid"]] * 2),
        )
        cols = [(0.6, 0.6, 0.6)] * N + [viz.person_color(p) for p in range(N)]
        fig = viz.overlay_views(
            frame.color if frame.color is not None else frame.depth,
            uv,
            valid=vis,
            colors=cols,
            titles=[f"view {v + 1}: grey initial, colour refined" for v in range(frame.num_views)],
        )
        paths.append(viz.save_figure(fig, workdir / f"projections_{n}.png"))
    return paths


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments {argv[1:]}")
    runtime.configure()  # CPU-only: no accelerator probe; persistent compilation cache
    from mvpose_jax.multiview import refine as R
    from mvpose_jax.multiview.refine_experiment import run_table2, with_truth
    from mvpose_jax.prior.experiment import load_dataset

    config = _CONFIG.value
    workdir = pathlib.Path(_WORKDIR.value)
    workdir.mkdir(parents=True, exist_ok=True)
    ds = load_dataset(config.data)
    ds = with_truth(
        ds.split(list(config.data.train_days) + list(config.data.test_days)), config.data
    )
    train = ds.split(list(config.data.train_days))
    mu = R.mean_part_lengths([train.frame(f, load_images=False) for f in train.frame_ids])
    test = ds.split(list(config.data.test_days))
    print(
        f"test days {list(config.data.test_days)}: {len(test)} frames; part lengths (mm) "
        f"{np.round(mu).tolist()}"
    )
    metrics, _, examples, seconds = run_table2(test, mu, config)
    columns = list(metrics)
    table = format_table(metrics, columns)
    print(table)
    (workdir / "table2.txt").write_text(table + "\n")
    figs = figures(examples, workdir)
    out = dict(
        columns=columns,
        errors3d=metrics,
        part_lengths_mm=mu.tolist(),
        seconds=seconds,
        figures=figs,
        sources=dict(
            init=config.init,
            scores=config.scores,
            depth="dataset depth",
            truth=config.data.get("truth", "centres"),
            prior=(config.chain.prior or "none") if config.init == "pipeline" else None,
        ),
        config=config.to_dict(),
    )
    (workdir / "metrics.json").write_text(json.dumps(out, indent=2, default=str))
    print(f"wrote {workdir / 'metrics.json'} ({seconds:.0f} s)")


if __name__ == "__main__":
    app.run(main)
