"""Audits the refinement's energy on the real chain: is the truth's energy below the initial
skeleton's, does the solution move toward the truth, which term pulls where.

    python -m experiments.audit_energy --config=configs/audit_energy.py \
        --workdir=outputs/audit_energy

Writes ``metrics.json`` (per variant and supporting-view count: the audit summary of
:func:`mvpose_jax.multiview.audit.summarize_audits`), ``audit.txt``, ``energy_gap.png``
(histograms of E(truth) - E(initial)) and ``stage_error.png`` (mean error after each stage).
"""

from __future__ import annotations

import pathlib
import time

import numpy as np

from experiments import cli, datasets, figures
from experiments.refine_inputs import ChainSource, energy_variant, matched_inputs
from mvpose_jax import viz
from mvpose_jax.data.mvor import load_mvor
from mvpose_jax.data.shards import dataset_paths, read_manifest
from mvpose_jax.files import write_json
from mvpose_jax.multiview import associate
from mvpose_jax.multiview import audit as A
from mvpose_jax.multiview import refine as R


def run(config, workdir):
    workdir = pathlib.Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    manifest = read_manifest(config.data.corpus)
    ann, root = dataset_paths(manifest, config.data.split)
    ds = datasets.with_truth(load_mvor(ann, root=root), config.data)
    fit_ann, fit_root = dataset_paths(manifest, config.data.train_split)
    fit = load_mvor(fit_ann, root=fit_root)
    mu = R.mean_part_lengths([fit.frame(f, load_images=False) for f in fit.frame_ids])
    chain = ChainSource(config)
    audits = {name: [] for name in config.variants}
    frame_ids = ds.frame_ids[: config.max_frames] if config.max_frames else ds.frame_ids
    t0 = time.time()
    for i, fid in enumerate(frame_ids):
        inp = chain.frame_inputs(ds.frame(fid))
        m = None if inp is None else matched_inputs(inp)
        if m is None:
            continue
        for name, spec in config.variants.items():
            ecfg, lam, sched = energy_variant(m.energy_config, spec)
            maps = R.prepare_maps(m.scores, m.depth, ecfg)
            settings = R.RefineSettings(
                part_lengths=mu,
                schedule=sched,
                config=ecfg,
                association=associate.from_config(spec.get("association", {})),
            )
            audits[name].append(
                A.audit_frame(
                    m.init,
                    m.init_valid,
                    m.gt,
                    m.valid,
                    maps,
                    m.rig,
                    lam,
                    settings,
                    support=m.support,
                )
            )
        if (i + 1) % 10 == 0:
            print(f"  {i + 1}/{len(frame_ids)} frames, {time.time() - t0:.0f} s")
    summary = {name: A.summarize_audits(a) for name, a in audits.items() if a}
    text = format_summary(summary)
    print(text)
    (workdir / "audit.txt").write_text(text + "\n")
    _figures(audits, summary, workdir)
    write_json(
        workdir / "metrics.json",
        {
            "split": config.data.split,
            "frames": len(frame_ids),
            "truth": config.data.get("truth", "centres"),
            "summary": summary,
            "variants": config.variants.to_dict(),
            "seconds": time.time() - t0,
        },
    )
    return summary


def format_summary(summary: dict) -> str:
    lines = [
        f"{'variant':<22}{'support':>8}{'skel':>6}{'E(truth)<E(init)':>18}"
        f"{'closer':>8}{'init cm':>9}{'refined cm':>11}   terms init (conf/depth/pair) -> truth"
    ]
    for name, groups in summary.items():
        for g, s in groups.items():
            ti, tt = s["terms"]["initial"], s["terms"]["truth"]
            lines.append(
                f"{name:<22}{g:>8}{s['skeletons']:>6}{100 * s['truth_below_initial']:>17.0f}%"
                f"{100 * s['solution_closer']:>7.0f}%{s['error_initial_mm'] / 10:>9.1f}"
                f"{s['error_solution_mm'] / 10:>11.1f}   "
                f"{ti['conf']:.2f}/{ti['depth']:.2f}/{ti['pair']:.2f} -> "
                f"{tt['conf']:.2f}/{tt['depth']:.2f}/{tt['pair']:.2f}"
            )
    lines.append(
        "gross initial joints (> 50 cm): truth alone lowers E / end within 10 cm / still > 50 cm;"
        " association labels: won (share of joints), right after the association stage / at "
        "the end (within 10 cm); refined joints > 50 cm"
    )
    for name, groups in summary.items():
        for g, s in groups.items():
            j = s["joints"]
            pc = lambda x: "-" if x != x else f"{100 * x:.0f}%"
            lines.append(
                f"{name:<22}{g:>8} gross {j['gross_initial']:>4}: "
                f"{pc(j['gross_truth_below_initial'])}"
                f" / {pc(j['gross_final_within_near'])} / {pc(j['gross_final_still_gross'])};"
                f" assoc {j['association_labels']} ({pc(j['association_share'])}): "
                f"{pc(j['association_right'])} / {pc(j['association_right_final'])};"
                f" > 50 cm {pc(j['gross_share_initial'])} -> {pc(j['gross_share_final'])}"
            )
    return "\n".join(lines)


def _figures(audits, summary, workdir) -> None:
    plt = figures.pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    for k, (name, a) in enumerate(audits.items()):
        if not a:
            continue
        gap = np.concatenate([x.energy_truth - x.energy_initial for x in a])
        ax.hist(gap, bins=40, alpha=0.5, color=viz.person_color(k), label=name)
    ax.axvline(0, color="k", lw=1)
    ax.set_xlabel("E(truth) - E(initial)  (< 0: the energy prefers the truth)")
    ax.set_ylabel("skeletons")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(workdir / "energy_gap.png", dpi=100)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 4))
    for k, (name, groups) in enumerate(summary.items()):
        e = np.asarray(groups["all"]["stage_error_mm"]) / 10
        ax.plot(range(len(e)), e, "o-", color=viz.person_color(k), label=name)
    ax.set_xlabel("stage (0 = initial)")
    ax.set_ylabel("mean error of the free joints (cm)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(workdir / "stage_error.png", dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    cli.run_script(run, "configs/audit_energy.py", "outputs/audit_energy", "output folder")
