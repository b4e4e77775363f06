"""Table 2 of the paper: multi-view RGB-D refinement, errors by number of supporting views.

    python -m experiments.multiview --config=configs/multiview.py[:smoke] \
        [--workdir=outputs/multiview]
    python -m experiments.multiview --config=configs/multiview.py:chain \
        --workdir=outputs/multiview_chain   # real chain; :chain_smoke runs one frame

Writes ``metrics.json``, ``table2.txt``, ``skeletons3d_*.png`` (before / after / truth) and
``projections_*.png`` (every view) under the workdir.

Inputs of the refinement per frame come from a named source pairing (``config.init``,
``config.scores``): the stand-ins ``("perturbed_gt", "gt_blobs")``
(:func:`experiments.refine_inputs.frame_inputs`) or the real chain ``("pipeline", "detector")``
(:class:`ChainSource`). ``errors3d`` matches predictions to the ground truth (head and neck
within 10 cm, one to one); unmatched predictions and missed people are counted, not scored.
Depth is always the dataset's own depth images; the 3D truth is the dataset's own
(``data.truth = "centres"``) or re-annotated on the depth surface (``"surface"``,
:func:`experiments.datasets.with_truth`); ``metrics.json`` → ``sources`` names them.
"""

import pathlib
import time

import jax.numpy as jnp
import numpy as np

from experiments import cli, datasets, refine_inputs
from experiments.refine_inputs import ChainSource, energy_of
from mvpose_jax import geometry, stats, viz
from mvpose_jax.data.mvor import load_mvor
from mvpose_jax.data.shards import dataset_paths, read_manifest
from mvpose_jax.evaluate import (
    PAIRED_GROUPS,
    error_intervals,
    error_spread,
    errors3d,
    median_difference,
    paired_errors3d,
    predictions3d_from_arrays,
)
from mvpose_jax.files import write_json
from mvpose_jax.multiview import associate
from mvpose_jax.multiview import refine as R

GROUPS = ("Head", "Neck", "Shld", "Hip", "Elbow", "Wrist", "avg")


def format_table(metrics: dict, columns: list[str]) -> str:
    """Table 2's layout: per part group, mean ± std of every column by supporting views."""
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
    """3D plots (truth, initial, refined) and projections into every view of the examples."""
    paths = []
    counts: dict[str, int] = {}
    for ex in examples:
        frame, inp, out = ex["frame"], ex["inp"], ex["out"]
        tag = ex.get("tag", "")
        n = counts.get(tag, 0)
        counts[tag] = n + 1
        prefix = f"{tag}_" if tag else ""
        P, N = len(inp.gt), len(inp.init)
        col = ex.get("column", "after_opt")
        joints = np.concatenate([inp.gt, out["initial"], out[col]])
        valid = np.concatenate([inp.valid, inp.init_valid, inp.init_valid])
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
            title=f"{frame.frame_id}: -- truth, : initial, - refined"
            + (" (among the worst refined)" if tag == "worst" else ""),
        )
        paths.append(viz.save_figure(fig, workdir / f"{prefix}skeletons3d_{n}.png"))
        uv, vis = viz.project_skeletons(
            frame.rig,
            np.concatenate([out["initial"], out[col]]),
            np.concatenate([inp.init_valid] * 2),
        )
        cols = [(0.6, 0.6, 0.6)] * N + [viz.person_color(p) for p in range(N)]
        fig = viz.overlay_views(
            frame.color if frame.color is not None else frame.depth,
            uv,
            valid=vis,
            colors=cols,
            titles=[f"view {v + 1}: grey initial, colour refined" for v in range(frame.num_views)],
        )
        paths.append(viz.save_figure(fig, workdir / f"{prefix}projections_{n}.png"))
    return paths


def refine_frame(
    inp,
    rig,
    lambdas,
    mu,
    config,
    polish_steps=0,
    schedule=None,
    maps=None,
    energy=None,
    association=None,
):
    """Refines a frame's skeletons in padded chunks of ``config.max_people``.

    ``schedule`` overrides ``config.schedule`` (a diagnostic column); ``energy`` is the
    :class:`refine.EnergyConfig` (default: the inputs' own reading of the score maps with
    ``config.energy``); ``maps`` are the frame's :func:`refine.prepare_maps` for it when the
    caller already has them; ``association`` is the first stage's
    :class:`refine.AssociationSettings` (None: the cube-only schedule).

    Returns:
      (N, J, 3) room mm (unpadded) and the last chunk's :class:`refine.RefineResult`.
    """
    ecfg = energy if energy is not None else energy_of(inp, config.get("energy", {}))
    if maps is None:
        maps = R.prepare_maps(inp.scores, inp.depth, ecfg)
    settings = R.RefineSettings(
        part_lengths=mu,
        schedule=tuple(tuple(s) for s in (schedule or config.schedule)),
        config=ecfg,
        polish_steps=polish_steps,
        association=association,
    )
    m = int(config.max_people)
    out, res = [], None
    for start in range(0, len(inp.init), m):
        x = refine_inputs.pad(inp.init[start : start + m].astype(np.float32), m, 0.0)
        v = refine_inputs.pad(inp.init_valid[start : start + m], m, False)
        res = R.refine_batch(x, v, maps, rig, lambdas, settings)
        out.append(np.asarray(res.joints)[: min(m, len(inp.init) - start)])
    return np.concatenate(out), res


def table2_columns(config) -> dict:
    """The columns of Table 2: None for the initial skeletons, else (λ, polish steps,
    schedule, energy settings, association settings or None): the configured refinement
    without the association (``after_opt``, today's), with it (``after_assoc``, when
    ``config.association.enabled``), without Φdepth, with the polish, and the
    ``config.diagnostic`` columns (e.g. the paper's energy and schedule)."""
    energy = dict(config.get("energy", {}))
    sched = tuple(tuple(s) for s in config.schedule)
    cols = {
        "initial": None,
        "after_opt": (tuple(config.lambdas), 0, sched, energy, None),
    }
    assoc = associate.from_config(config.get("association", {}))
    if assoc is not None:
        cols["after_assoc"] = (tuple(config.lambdas), 0, sched, energy, assoc)
    cols["opt_no_depth"] = ((config.lambdas[0], 0.0), 0, sched, energy, None)
    if config.polish_steps > 0:
        cols["after_opt_polish"] = (
            tuple(config.lambdas),
            config.polish_steps,
            sched,
            energy,
            None,
        )
    for name, spec in dict(config.get("diagnostic", {})).items():
        cols[name] = (
            tuple(spec["lambdas"]),
            0,
            tuple(tuple(s) for s in spec["schedule"]),
            dict(energy, **dict(spec.get("energy", {}))),
            None,
        )
    return cols


def to_predictions(frame, joints_room, valid, support, score=None):
    """Results-format 3D predictions (camera-1 frame) of room-frame skeletons (N, J, 3)."""
    ref = np.asarray(geometry.world_to_ref(frame.rig, jnp.asarray(joints_room, jnp.float32)))
    score = np.ones(len(ref)) if score is None else np.asarray(score, np.float64)
    return predictions3d_from_arrays(frame.frame_id, ref, valid, score, support)


def format_intervals(
    intervals: dict,
    columns: list[str],
    title: str = "avg† error (cm), 95 % bootstrap intervals over skeletons",
) -> str:
    """The avg† row of Table 2 with 95 % intervals, per supporting-view count."""
    lines = [title]
    for s, g in intervals.items():
        cell = g["parts"]["avg"]
        parts = [f"{c} {stats.format_ci(*cell[c], scale=1.0)}" for c in columns]
        parts += [
            f"{c} - initial {stats.format_ci(*cell[c + ' - initial'], scale=1.0)}"
            for c in columns
            if c != "initial"
        ]
        lines.append(f"  support {s} ({g['skeletons']} skeletons): " + "; ".join(parts))
    return "\n".join(lines)


def format_spread(spread: dict, columns: list[str]) -> str:
    """Median, 90th percentile and share of gross (> 50 cm) errors of the avg† joints."""
    lines = ["avg† joint errors: median / 90th percentile (cm), share of joints off by > 50 cm"]
    for s, cell in spread.items():
        parts = []
        for c in columns:
            m = cell[c]
            parts.append(f"{c} {m['median']:.1f} / {m['p90']:.1f}, {100 * m['gross_share']:.1f} %")
        lines.append(f"  support {s} ({cell['joints']} joints): " + "; ".join(parts))
    return "\n".join(lines)


def format_ablation(ablation: dict) -> str:
    """The paired avg† difference of the refinement without Φdepth and with it."""
    lines = [
        "Φdepth ablation: opt_no_depth - after_opt, avg† (cm), 95 % paired intervals over "
        "skeletons: of the mean; of the median joint error"
    ]
    for s, g in ablation.items():
        est = g["parts"]["avg"]["opt_no_depth - after_opt"]
        med = g.get("median_difference")
        cell = f"mean {stats.format_ci(*est, scale=1.0)}"
        if med is not None:
            cell += f"; median {stats.format_ci(*med, scale=1.0)}"
        lines.append(f"  support {s} ({g['skeletons']} skeletons): {cell}")
    return "\n".join(lines)


def frame_columns(inp, variants: dict, mu, config) -> dict:
    """One frame's skeletons (N, J, 3) per Table 2 column (:func:`table2_columns`)."""
    maps = {}  # once per frame and energy reading
    out = {}
    for name, spec in variants.items():
        if spec is None:
            out[name] = inp.init
            continue
        ecfg = energy_of(inp, spec[3])
        if ecfg not in maps:
            maps[ecfg] = R.prepare_maps(inp.scores, inp.depth, ecfg)
        out[name], _ = refine_frame(
            inp,
            inp.rig,
            np.asarray(spec[0], np.float32),
            mu,
            config,
            polish_steps=spec[1],
            schedule=spec[2],
            maps=maps[ecfg],
            energy=ecfg,
            association=spec[4],
        )
    return out


def _by_support(records: list[dict]):
    """("all", every record), then ("1", the one-view records), ... (non-empty)."""
    if records:
        yield "all", records
    for x in sorted({r["support"] for r in records}):
        yield str(x), [r for r in records if r["support"] == x]


def joint_measures(
    records: list[dict],
    columns,
    reference: str,
    *,
    near_mm: float = 100.0,
    gross_mm: float = 500.0,
    n_boot: int = 2000,
    seed: int = 0,
) -> dict:
    """Shares of joints within ``near_mm`` of the truth and off by more than ``gross_mm``,
    per support and part group, with 95 % bootstrap intervals over skeletons, and their
    paired differences ``column - reference``.

    Returns:
      {support: {"skeletons", "parts": {group: {column: {"within": (est, lo, hi),
      "gross": ...}, "c - ref": {"within": ..., "gross": ...}}}}}, shares in [0, 1].
    """
    out = {}
    for s, recs in _by_support(records):
        group = {"skeletons": len(recs), "parts": {}}
        for g, joints in PAIRED_GROUPS.items():
            counts = {}
            for c in columns:
                e = np.array([r["errors"][c][list(joints)] for r in recs])
                ok = np.isfinite(e)
                counts[c] = (
                    (np.where(ok, e, np.inf) <= near_mm).sum(1),
                    (np.where(ok, e, 0.0) > gross_mm).sum(1),
                    ok.sum(1),
                )
            cell = {}
            for c, (near, gross, n) in counts.items():
                kw = dict(n_boot=n_boot, seed=seed)
                cell[c] = {
                    "within": stats.bootstrap_ratio(near, n, **kw),
                    "gross": stats.bootstrap_ratio(gross, n, **kw),
                }
                if c != reference:
                    rn, rg, rc = counts[reference]
                    cell[f"{c} - {reference}"] = {
                        "within": stats.bootstrap_ratio_difference(near, n, rn, rc, **kw),
                        "gross": stats.bootstrap_ratio_difference(gross, n, rg, rc, **kw),
                    }
            group["parts"][g] = cell
        out[s] = group
    return out


def format_measures(
    intervals: dict, spread: dict, measures: dict, association: dict | None, columns
) -> str:
    """Per support: mean, median, share within 10 cm and beyond 50 cm (avg† joints) of each
    column, then the new refinement minus today's, paired, with 95 % intervals."""
    lines = [
        "avg† joints per support: mean (cm) | median (cm) | within 10 cm (%) | > 50 cm (%), "
        "95 % bootstrap intervals over skeletons"
    ]
    for s, g in intervals.items():
        lines.append(f"  support {s} ({g['skeletons']} skeletons)")
        for c in columns:
            mean = g["parts"]["avg"][c]
            share = measures[s]["parts"]["avg"][c]
            lines.append(
                f"    {c:<18} {stats.format_ci(*mean, scale=1.0)} | "
                f"{spread[s][c]['median']:.1f} | {stats.format_ci(*share['within'])} | "
                f"{stats.format_ci(*share['gross'])}"
            )
    if association:
        lines.append("after_assoc - after_opt (paired): mean (cm) | median (cm) | within | > 50")
        for s, g in association.items():
            d = g["parts"]["avg"]["after_assoc - after_opt"]
            med = g.get("median_difference")
            share = measures[s]["parts"]["avg"].get("after_assoc - after_opt")
            cell = f"{stats.format_ci(*d, scale=1.0)}"
            cell += f" | {stats.format_ci(*med, scale=1.0)}" if med else " | -"
            if share:
                cell += (
                    f" | {stats.format_ci(*share['within'])} | {stats.format_ci(*share['gross'])}"
                )
            lines.append(f"  support {s}: {cell}")
        lines.append("per part, > 50 cm (%): after_opt -> after_assoc")
        for s in measures:
            parts = measures[s]["parts"]
            row = ", ".join(
                f"{g} {100 * parts[g]['after_opt']['gross'][0]:.1f} -> "
                f"{100 * parts[g]['after_assoc']['gross'][0]:.1f}"
                for g in PAIRED_GROUPS
                if g != "avg"
            )
            lines.append(f"  support {s}: {row}")
    return "\n".join(lines)


def worst_frames(records: list[dict], num: int, column: str = "after_opt") -> list[str]:
    """Frame ids with the largest mean avg† joint error of ``column`` over their matched
    skeletons (paired records), worst first."""
    joints = list(PAIRED_GROUPS["avg"])
    by_frame: dict[str, list[np.ndarray]] = {}
    for r in records:
        by_frame.setdefault(r["frame_id"], []).append(r["errors"][column][joints])
    means = {}
    for fid, errs in by_frame.items():
        e = np.concatenate(errs)
        if np.isfinite(e).any():
            means[fid] = float(np.nanmean(e))
    return sorted(means, key=lambda f: -means[f])[:num]


def run_table2(dataset, mu, config, progress=print, chain=None):
    """Initial / after opt. / opt. without Phi_depth (/ + polish) predictions and errors3d.

    Args:
      dataset: the test frames (with images).
      mu: (9,) mean part lengths, mm.
      config: ``configs/multiview.py``.
      progress: a print function, or None.
      chain: a :class:`ChainSource` to reuse when ``config.init == "pipeline"`` (default: one
        built from the config).

    Returns:
      (metrics per column, predictions per column, figure examples, seconds, intervals:
      :func:`error_intervals` of the matched skeletons, analysis: ``"sides"`` the same with
      left/right labels re-assigned by the truth's shoulders, ``"spread"``
      :func:`error_spread`, ``"measures"`` :func:`joint_measures`, ``"association"`` the
      paired ``after_assoc - after_opt`` of the mean and the median (with the association
      on), ``"ablation"`` the paired ``opt_no_depth - after_opt`` of the
      mean and the median).
      On the real chain the examples are the first ``config.num_figures`` frames and then,
      tagged ``"worst"``, the frames with the largest refined error (run again).
    """
    refine_inputs.check_sources(config)
    rng = np.random.default_rng(config.seed)
    if config.init == "pipeline" and chain is None:
        chain = ChainSource(config)
    elif config.init != "pipeline":
        chain = None
    variants = table2_columns(config)
    preds = {k: [] for k in variants}
    examples = []
    t0 = time.perf_counter()
    frame_ids = dataset.frame_ids[: config.max_frames] if config.max_frames else dataset.frame_ids
    for i, fid in enumerate(frame_ids):
        frame = dataset.frame(fid)
        inp = chain.frame_inputs(frame) if chain else refine_inputs.frame_inputs(frame, rng, config)
        if inp is None:
            continue
        out = frame_columns(inp, variants, mu, config)
        for name, joints in out.items():
            preds[name] += to_predictions(frame, joints, inp.init_valid, inp.support, inp.score)
        if len(examples) < config.num_figures:
            examples.append(dict(frame=frame, inp=inp, out=out))
        if progress and (i + 1) % 10 == 0:
            progress(f"  {i + 1}/{len(frame_ids)} frames, {time.perf_counter() - t0:.0f} s")
    run = dataset.subset(frame_ids)  # missed people counted on the frames run only
    metrics = {k: errors3d(run, p) for k, p in preds.items()}
    boot = dict(n_boot=int(config.get("n_boot", 2000)), seed=int(config.seed))
    records = paired_errors3d(run, preds, "initial")
    intervals = error_intervals(records, list(variants), "initial", **boot)
    new = "after_assoc" if "after_assoc" in variants else "after_opt"
    analysis = _analysis(run, records, preds, list(variants), new, boot)
    if chain is not None:  # the chain is deterministic: the worst frames can be run again
        two = {k: variants[k] for k in ("initial", new)}
        for fid in worst_frames(records, int(config.num_figures), new):
            frame = dataset.frame(fid)
            inp = chain.frame_inputs(frame)
            out = frame_columns(inp, two, mu, config)
            examples.append(dict(frame=frame, inp=inp, out=out, tag="worst", column=new))
        for m in metrics.values():
            m["chain"] = dict(prior=chain.uses_prior, prior_file=str(config.chain.prior))
    return metrics, preds, examples, time.perf_counter() - t0, intervals, analysis


def _analysis(run, records, preds, columns: list[str], new: str, boot: dict) -> dict:
    """Table 2's analyses beside its intervals: per-joint measures, the side-agnostic
    intervals, the spread, the paired Φdepth ablation and, when ``new`` is not today's
    refinement, ``new`` against it (mean and median, paired)."""
    # The ablation of Phi_depth, paired: the refinement without it minus with it.
    ablation = error_intervals(records, ["after_opt", "opt_no_depth"], "after_opt", **boot)
    for s, med in median_difference(records, "opt_no_depth", "after_opt", **boot).items():
        ablation[s]["median_difference"] = med
    analysis = {
        "measures": joint_measures(records, columns, "after_opt", **boot),
        "sides": error_intervals(
            paired_errors3d(run, preds, "initial", sides="shoulders"), columns, "initial", **boot
        ),
        "spread": error_spread(records, columns),
        "ablation": ablation,
    }
    if new != "after_opt":  # the new refinement against today's, paired
        vs = error_intervals(records, ["after_opt", new], "after_opt", **boot)
        for s, med in median_difference(records, new, "after_opt", **boot).items():
            vs[s]["median_difference"] = med
        analysis["association"] = vs
    return analysis


def table2_data(config):
    """(training frames for the part lengths, test frames, description) of ``config.data``:
    a corpus's ``data.train_split`` / ``data.test_split`` rigs, or days of one dataset."""
    d = config.data
    if d.get("corpus", ""):
        manifest = read_manifest(d.corpus)
        splits = []
        for split in (d.train_split, d.test_split):
            ann, root = dataset_paths(manifest, split)
            splits.append(load_mvor(ann, root=root))
        train, test = splits[0], datasets.with_truth(splits[1], d)
        return train, test, f"corpus {d.corpus} ({d.test_split} rigs)"
    ds = datasets.load_dataset(d)
    ds = datasets.with_truth(ds.split(list(d.train_days) + list(d.test_days)), d)
    return ds.split(list(d.train_days)), ds.split(list(d.test_days)), f"days {list(d.test_days)}"


def run_multiview(config, workdir) -> dict:
    """Table 2: writes ``metrics.json``, ``table2.txt`` and the figures into ``workdir``."""
    workdir = pathlib.Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    train, test, where = table2_data(config)
    mu = R.mean_part_lengths([train.frame(f, load_images=False) for f in train.frame_ids])
    print(f"{where}: {len(test)} test frames; part lengths (mm) {np.round(mu).tolist()}")
    metrics, _, examples, seconds, intervals, analysis = run_table2(test, mu, config)
    columns = list(metrics)
    by_sides, spread, ablation = analysis["sides"], analysis["spread"], analysis["ablation"]
    assoc = analysis.get("association")
    table = (
        format_table(metrics, columns)
        + "\n\n"
        + format_intervals(intervals, columns)
        + "\n\n"
        + format_intervals(
            by_sides,
            columns,
            "the same with left/right labels re-assigned by the truth's shoulders (side-agnostic)",
        )
        + "\n\n"
        + format_spread(spread, columns)
        + "\n\n"
        + format_ablation(ablation)
        + "\n\n"
        + format_measures(intervals, spread, analysis["measures"], assoc, columns)
    )
    print(table)
    (workdir / "table2.txt").write_text(table + "\n")
    figs = figures(examples, workdir)
    out = dict(
        columns=columns,
        errors3d=metrics,
        intervals=intervals,
        intervals_side_agnostic=by_sides,
        spread=spread,
        ablation_depth=ablation,
        measures=analysis["measures"],
        association=assoc,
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
    write_json(workdir / "metrics.json", out, indent=2)
    print(f"wrote {workdir / 'metrics.json'} ({seconds:.0f} s)")
    return out


if __name__ == "__main__":
    cli.run_script(run_multiview, "configs/multiview.py", "outputs/multiview", "where results go")
