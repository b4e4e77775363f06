"""(lambda1, lambda2) grid search on 50 frames by vmap, chosen by mean 3D error; heat map.

    python -m experiments.sweep_lambdas --config=configs/sweep_lambdas.py[:smoke] \
        [--workdir=outputs/sweep_lambdas]
"""

import pathlib
import time

import numpy as np

from experiments import cli, datasets, refine_inputs
from experiments.refine_inputs import ChainSource, energy_variant, matched_inputs
from mvpose_jax import viz
from mvpose_jax.data.mvor import load_mvor
from mvpose_jax.data.shards import dataset_paths, read_manifest
from mvpose_jax.files import write_json
from mvpose_jax.multiview import associate
from mvpose_jax.multiview import refine as R
from mvpose_jax.skeleton import HEAD, NECK


def lambda_grid(config):
    """(lambda1 values, lambda2 values, (G, 2) grid of every pair, lambda1 major)."""
    l1 = np.asarray(config.lambda1_values, np.float32)
    l2 = np.asarray(config.lambda2_values, np.float32)
    return l1, l2, np.stack(np.meshgrid(l1, l2, indexing="ij"), -1).reshape(-1, 2)


def run_sweep(dataset, mu, config, progress=print):
    """Mean 3D error (mm, free joints) over a (lambda1, lambda2) grid, vmapped per frame."""
    rng = np.random.default_rng(config.seed)
    l1, l2, grid = lambda_grid(config)
    total = np.zeros(len(grid))
    count = 0
    t0 = time.perf_counter()
    frame_ids = dataset.frame_ids[: config.max_frames]
    chain = ChainSource(config) if config.init == "pipeline" else None
    for i, fid in enumerate(frame_ids):
        frame = dataset.frame(fid)
        if chain is not None:  # the chain's skeletons that match a truth, with that truth
            inp = chain.frame_inputs(frame)
            inp = None if inp is None else matched_inputs(inp)
        else:
            inp = refine_inputs.frame_inputs(frame, rng, config)
        if inp is None:
            continue
        n = len(inp.init)
        ecfg, _, _ = energy_variant(
            inp.energy_config,
            {"energy": config.get("energy", {}), "lambdas": (0, 0), "schedule": ()},
        )
        maps = R.prepare_maps(inp.scores, inp.depth, ecfg)
        size = 4 if n <= 4 else config.max_people  # two padded sizes, two compilations
        x = refine_inputs.pad(inp.init.astype(np.float32), size, 0.0)
        v = refine_inputs.pad(inp.init_valid, size, False)
        settings = R.RefineSettings(
            part_lengths=mu,
            schedule=tuple(tuple(s) for s in config.schedule),
            config=ecfg,
            association=associate.from_config(config.get("association", {})),
        )
        res = R.refine_grid(x, v, maps, frame.rig, grid, settings)
        J = np.asarray(res.joints)[:, :n]  # (G, n, J, 3)
        err = np.linalg.norm(J - inp.gt[None], axis=-1)  # (G, n, J)
        m = inp.valid.copy()
        m[:, [HEAD, NECK]] = False
        total += (err * m[None]).sum((1, 2))
        count += int(m.sum())
        if progress and (i + 1) % 10 == 0:
            progress(f"  {i + 1}/{len(frame_ids)} frames, {time.perf_counter() - t0:.0f} s")
    mean = (total / max(count, 1)).reshape(len(l1), len(l2))
    best = np.unravel_index(np.argmin(mean), mean.shape)
    return dict(
        lambda1=l1.tolist(),
        lambda2=l2.tolist(),
        mean_error_mm=mean.tolist(),
        best=dict(
            lambda1=float(l1[best[0]]), lambda2=float(l2[best[1]]), mean_error_mm=float(mean[best])
        ),
        joints_evaluated=count,
        frames=len(frame_ids),
        seconds=time.perf_counter() - t0,
    )


def run_sweep_lambdas(config, workdir) -> dict:
    """The grid search: writes ``metrics.json`` and ``lambda_heatmap.png`` into ``workdir``."""
    workdir = pathlib.Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    if config.data.get("corpus", ""):  # the corpus's fitting rigs (never a test rig)
        ann, root = dataset_paths(read_manifest(config.data.corpus), config.data.train_split)
        ds = load_mvor(ann, root=root)
    else:
        ds = datasets.load_dataset(config.data).split(list(config.sweep_days))
    ds = datasets.with_truth(ds, config.data)
    mu = R.mean_part_lengths([ds.frame(f, load_images=False) for f in ds.frame_ids])
    res = run_sweep(ds, mu, config)
    mean_cm = np.asarray(res["mean_error_mm"]) / 10.0
    fig = viz.plot_heatmap(
        mean_cm,
        row_labels=[f"{x:g}" for x in res["lambda1"]],
        col_labels=[f"{x:g}" for x in res["lambda2"]],
        xlabel="lambda2",
        ylabel="lambda1",
        title="mean 3D error (cm), free joints",
        mark_min=True,
    )
    res["figure"] = viz.save_figure(fig, workdir / "lambda_heatmap.png")
    res["sources"] = dict(
        init=config.init,
        scores=config.scores,
        depth="dataset depth",
        truth=config.data.get("truth", "centres"),
    )
    res["config"] = config.to_dict()
    write_json(workdir / "metrics.json", res, indent=2)
    print("lambda1 \\ lambda2 " + " ".join(f"{x:6g}" for x in res["lambda2"]))
    for a, row in zip(res["lambda1"], mean_cm):
        print(f"{a:17g} " + " ".join(f"{v:6.1f}" for v in row))
    b = res["best"]
    print(
        f"best: lambda1={b['lambda1']:g} lambda2={b['lambda2']:g} "
        f"({b['mean_error_mm'] / 10:.1f} cm) over {res['frames']} frames, {res['seconds']:.0f} s"
    )
    return res


if __name__ == "__main__":
    cli.run_script(
        run_sweep_lambdas, "configs/sweep_lambdas.py", "outputs/sweep_lambdas", "where results go"
    )
