"""Benchmark of the multi-view refinement (``make bench`` → ``refine.json``).

Side by side, on the toy scene of :mod:`mvpose_jax.multiview.refine_toy` at MVOR resolution
(3 views, 480 x 640 depth, 60 x 80 score maps):

* the jitted four-stage schedule (``refine_batch``) in skeletons/s at batch 1, 16 and 256;
* the NumPy reference of the same exact algorithm (a few skeletons);
* the refinement with the association stage (the first stage's cube plus 3D hypotheses of
  every view's score-map peaks) at batch 256 against the NumPy reference on the same label
  sets;
* PGMax max-product (10 undamped iterations) on the MRF of one k = 7 stage (the same unaries
  and pair tables), against the jitted k = 7 stage alone;
* the (lambda1, lambda2) grid 11 x 11 by ``jax.vmap`` (``refine_grid``) against a Python
  loop over lambda (``refine_batch`` per lambda), per frame.

Throughput is the best of 5 timed calls after a warm-up (the shared cores are noisy). Sizes
are small enough for a shared 2-core machine; the counts actually run are recorded.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.machine import write_json
from configs import REFINE_ASSOCIATION, REFINE_ENERGY, REFINE_LAMBDAS, REFINE_SCHEDULE
from mvpose_jax.multiview import associate, stages
from mvpose_jax.multiview import energy as RE
from mvpose_jax.multiview import refine as R
from mvpose_jax.multiview import refine_reference as RR
from mvpose_jax.multiview import refine_toy as toy
from mvpose_jax.skeleton import HEAD, LWRI, NECK, NUM_JOINTS


def _best(fn, repeats: int) -> float:
    jax.block_until_ready(fn())
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return best


def _skeletons(people, n, seed, sigma=100.0):
    rng = np.random.default_rng(seed)
    gt = people[np.arange(n) % len(people)]
    x = gt + rng.normal(0, sigma, gt.shape)
    x[:, [HEAD, NECK]] = gt[:, [HEAD, NECK]]
    return x.astype(np.float32), np.ones((n, NUM_JOINTS), bool)


def bench_throughput(scene, maps, mu, batches, repeats):
    out = {}
    for b in batches:
        x, v = _skeletons(scene.people, b, b)
        t0 = time.perf_counter()
        jax.block_until_ready(R.refine_batch(x, v, maps, scene.rig, part_lengths=mu))
        first = time.perf_counter() - t0
        t = _best(lambda x=x, v=v: R.refine_batch(x, v, maps, scene.rig, part_lengths=mu), repeats)
        out[str(b)] = {"seconds": t, "skeletons_per_s": b / t, "first_call_s": first}
    return out


def bench_configured(scene, mu, batch, repeats):
    """The refinement the pipeline runs (configs: REFINE_SCHEDULE, REFINE_LAMBDAS,
    REFINE_ENERGY over the toy's score-map reading), at one batch size."""
    ecfg = dataclasses.replace(R.EnergyConfig(), **REFINE_ENERGY)
    maps = R.prepare_maps(scene.scores, scene.depth, ecfg)
    x, v = _skeletons(scene.people, batch, batch)

    def run():
        return R.refine_batch(
            x,
            v,
            maps,
            scene.rig,
            REFINE_LAMBDAS,
            part_lengths=mu,
            schedule=REFINE_SCHEDULE,
            config=ecfg,
        )

    t = _best(run, repeats)
    return {
        "batch": batch,
        "seconds": t,
        "skeletons_per_s": batch / t,
        "schedule": REFINE_SCHEDULE,
        "lambdas": REFINE_LAMBDAS,
        "energy": REFINE_ENERGY,
    }


def _reference(x, v, conf, depth, rig, mu, hypotheses=None):
    """The NumPy reference on one skeleton: the paper's λ, schedule and energy (with the
    association stage's label sets when ``hypotheses`` are given)."""
    return RR.refine_np(
        x,
        v,
        conf,
        depth,
        rig,
        R.PAPER_LAMBDAS,
        mu,
        R.PAPER_SCHEDULE,
        R.EnergyConfig(),
        hypotheses=hypotheses,
    )


def bench_numpy(scene, maps, mu, n):
    x, v = _skeletons(scene.people, n, 7)
    conf, depth = np.asarray(maps.conf), np.asarray(maps.depth)
    t0 = time.perf_counter()
    res = [_reference(x[i], v[i], conf, depth, scene.rig, mu) for i in range(n)]
    t = time.perf_counter() - t0
    ours = R.refine_batch(x, v, maps, scene.rig, part_lengths=mu)
    same = bool(np.allclose(np.stack([r[0] for r in res]), np.asarray(ours.joints), atol=0.05))
    return {"skeletons": n, "seconds": t, "skeletons_per_s": n / t, "same_joints_as_jax": same}


def bench_association(scene, maps, mu, batch, n_np, repeats):
    """The refinement with the association stage (configs.REFINE_ASSOCIATION) at ``batch``
    against the NumPy reference on the same label sets (the cube plus the hypotheses of
    :func:`refine.association_labels`), side by side; the paper's schedule and energy."""
    assoc = associate.from_config(REFINE_ASSOCIATION)
    settings = R.RefineSettings(part_lengths=mu, association=assoc)
    x, v = _skeletons(scene.people, batch, batch, sigma=150.0)
    x[::4, LWRI] += np.float32(600.0)  # a gross joint in every fourth skeleton

    def run():
        return R.refine_batch(x, v, maps, scene.rig, R.PAPER_LAMBDAS, settings)

    t0 = time.perf_counter()
    ours = jax.block_until_ready(run())
    first = time.perf_counter() - t0
    t = _best(run, repeats)
    hyp = np.asarray(R.association_labels(x[:n_np], v[:n_np], maps, scene.rig, settings))
    conf, depth = np.asarray(maps.conf), np.asarray(maps.depth)
    t0 = time.perf_counter()
    ref = [_reference(x[i], v[i], conf, depth, scene.rig, mu, hyp[i]) for i in range(n_np)]
    t_np = time.perf_counter() - t0
    same = bool(
        np.allclose(np.stack([r[0] for r in ref]), np.asarray(ours.joints)[:n_np], atol=0.05)
    )
    labels = 27 + int(assoc.hypotheses)
    return {
        "batch": batch,
        "labels_first_stage": labels,
        "association": dataclasses.asdict(assoc),
        "seconds": t,
        "first_call_s": first,
        "skeletons_per_s": batch / t,
        "numpy_skeletons": n_np,
        "numpy_seconds": t_np,
        "numpy_skeletons_per_s": n_np / t_np,
        "speedup_vs_numpy": (batch / t) / (n_np / t_np),
        "same_joints_as_numpy": same,
        "associated_share": float(np.asarray(ours.associated).mean()),
    }


def _stage_mrf(scene, maps, mu, x, k, step):
    """Unaries (8, L) and dense pair tables (6, L, L) of one stage, for PGMax (energies)."""
    tree = stages.build_tree(R.FIXED_JOINTS)
    disp = R.label_offsets(k, step)
    lam = np.array(R.PAPER_LAMBDAS)
    cfg = R.EnergyConfig()
    pts = np.stack([x[j] + disp for j in tree.free])  # (8, L, 3)
    c, d = RE._unary_costs(jnp.asarray(pts), tree.free, maps, scene.rig, cfg)
    U = lam[0] * np.asarray(c, np.float64) + lam[1] * np.asarray(d, np.float64)
    slot = {j: n for n, j in enumerate(tree.free)}
    for e, fj, j in tree.folded:
        U[slot[j]] += np.abs(np.linalg.norm(pts[slot[j]] - x[fj], axis=-1) - mu[e]) * 1e-3
    pairs = []
    for e, p, ch in tree.free_edges:
        dist = np.linalg.norm(pts[slot[p]][:, None] - pts[slot[ch]][None], axis=-1)
        pairs.append(np.abs(dist - mu[e]) * 1e-3)
    edges = [(slot[p], slot[ch]) for _, p, ch in tree.free_edges]
    return U, np.stack(pairs), edges


def bench_pgmax(scene, maps, mu, problems, ours_batch, repeats):
    k, step = 7, 20.0
    out = {"k": k, "labels": k**3, "free_joints": 8, "edges": 6}
    tree = stages.build_tree(R.FIXED_JOINTS)
    # Our jitted k = 7 stage alone.
    x, _ = _skeletons(scene.people, ours_batch, 3)
    X = jnp.asarray(np.moveaxis(x, 0, -1))
    lam = jnp.broadcast_to(jnp.asarray(R.PAPER_LAMBDAS, jnp.float32)[:, None], (2, ours_batch))
    const = jnp.zeros((ours_batch,), jnp.float32)
    stage = jax.jit(
        lambda X, lam: stages.cube_stage(
            X, lam, jnp.asarray(mu), maps, scene.rig, k, step, tree, R.EnergyConfig(), const
        )
    )
    t = _best(lambda: stage(X, lam), repeats)
    out["jax_stage_problems"] = ours_batch
    out["jax_stage_problems_per_s"] = ours_batch / t
    try:
        import importlib

        jax_extend = importlib.import_module("jax.extend")
        if not hasattr(jax.lib, "xla_bridge"):
            jax.lib.xla_bridge = jax_extend.backend  # PGMax 0.6.1 still calls the old name
        from pgmax import fgraph, fgroup, infer, vgroup
    except Exception as exc:  # noqa: BLE001 - an absent or broken peer is reported, not fatal
        out["pgmax"] = f"unavailable: {type(exc).__name__}: {exc}"
        return out
    L = k**3
    mrfs = [_stage_mrf(scene, maps, mu, x[i], k, step) for i in range(problems)]
    edges = mrfs[0][2]
    variables = vgroup.NDVarArray(num_states=L, shape=(8,))
    graph = fgraph.FactorGraph(variable_groups=[variables])
    factor = fgroup.PairwiseFactorGroup(
        variables_for_factors=[[variables[p], variables[c]] for p, c in edges],
        log_potential_matrix=np.zeros((len(edges), L, L), np.float32),
    )
    graph.add_factors(factor)
    bp = infer.build_inferer(graph.bp_state, backend="bp")

    def solve(u, pw):
        arrays = bp.init(evidence_updates={variables: -u}, log_potentials_updates={factor: -pw})
        arrays = bp.run(arrays, num_iters=10, damping=0.0, temperature=0.0)
        return jnp.argmax(bp.get_beliefs(arrays)[variables], axis=-1)

    pg = jax.jit(jax.vmap(solve))
    U = jnp.asarray(np.stack([m[0] for m in mrfs]), jnp.float32)
    P = jnp.asarray(np.stack([m[1] for m in mrfs]), jnp.float32)
    t = _best(lambda: pg(U, P), max(1, repeats - 1))
    states = np.asarray(pg(U, P))
    # Energy of PGMax's labels against the exact minimum of our stage.
    e_pg = []
    for i, (u, pw, _) in enumerate(mrfs):
        e = sum(u[n, states[i, n]] for n in range(8))
        e += sum(pw[m, states[i, p], states[i, c]] for m, (p, c) in enumerate(edges))
        e_pg.append(e)
    Xs, e_ours = stage(X, lam)
    # Our stage energy includes the fixed joints' constant (0 here) and nothing else.
    out.update(
        pgmax_problems=problems,
        pgmax_problems_per_s=problems / t,
        pgmax_energy_minus_exact=[float(e_pg[i] - float(e_ours[i])) for i in range(problems)],
    )
    return out


def bench_grid(maps_list, scenes, mu, grid_side, frames_loop):
    lam1 = np.linspace(0.0, 4.0, grid_side)
    lam2 = np.linspace(0.0, 2.0, grid_side)
    grid = np.stack(np.meshgrid(lam1, lam2, indexing="ij"), -1).reshape(-1, 2).astype(np.float32)
    per = [(_skeletons(sc.people, len(sc.people), 11 + i)) for i, sc in enumerate(scenes)]
    # vmap over lambda: one call per frame.
    run_v = lambda i: R.refine_grid(
        per[i][0], per[i][1], maps_list[i], scenes[i].rig, grid, part_lengths=mu
    )
    jax.block_until_ready(run_v(0))
    t0 = time.perf_counter()
    for i in range(len(scenes)):
        jax.block_until_ready(run_v(i))
    t_vmap = (time.perf_counter() - t0) / len(scenes)
    # Python loop over lambda on the first frames.
    run_l = lambda i, g: R.refine_batch(
        per[i][0], per[i][1], maps_list[i], scenes[i].rig, g, part_lengths=mu
    )
    jax.block_until_ready(run_l(0, grid[0]))
    t0 = time.perf_counter()
    for i in range(frames_loop):
        loop = [run_l(i, g) for g in grid]
        jax.block_until_ready(loop)
    t_loop = (time.perf_counter() - t0) / frames_loop
    ref = run_v(frames_loop - 1)
    same = bool(
        np.allclose(
            np.stack([np.asarray(r.joints) for r in loop]), np.asarray(ref.joints), atol=1e-3
        )
    )
    return {
        "grid": [grid_side, grid_side],
        "frames_vmap": len(scenes),
        "frames_loop": frames_loop,
        "skeletons_per_frame": [len(s.people) for s in scenes],
        "vmap_seconds_per_frame": t_vmap,
        "loop_seconds_per_frame": t_loop,
        "speedup": t_loop / t_vmap,
        "same_results_last_frame": same,
        "vmap_seconds_50_frames_estimate": 50 * t_vmap,
        "loop_seconds_50_frames_estimate": 50 * t_loop,
    }


def main(out_dir: pathlib.Path, quick: bool = False) -> dict:
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    cpu0 = time.process_time()
    res = {
        "machine": {
            "platform": platform.platform(),
            "cpu_count": os.cpu_count(),
            "jax": jax.__version__,
            "device": str(jax.devices()[0]),
            "load_average_at_start": os.getloadavg(),
        }
    }
    scene = toy.make_toy_scene(4, seed=1)
    mu = R.mean_part_lengths(scene.people)
    maps = R.prepare_maps(scene.scores, scene.depth)
    res["prepare_maps_seconds"] = _best(lambda: R.prepare_maps(scene.scores, scene.depth), 2)
    batches = (1, 16) if quick else (1, 16, 256)
    res["jax"] = bench_throughput(scene, maps, mu, batches, 5)
    res["configured"] = bench_configured(scene, mu, batches[-1], 5)
    res["numpy"] = bench_numpy(scene, maps, mu, 1 if quick else 3)
    res["association"] = bench_association(
        scene, maps, mu, 16 if quick else 256, 1 if quick else 3, 3 if quick else 5
    )
    res["pgmax"] = bench_pgmax(scene, maps, mu, 1 if quick else 2, 16 if quick else 64, 2)
    nf = 2 if quick else 3
    scenes = [toy.make_toy_scene(2, seed=100 + i) for i in range(nf)]
    maps_list = [R.prepare_maps(s.scores, s.depth) for s in scenes]
    res["lambda_grid"] = bench_grid(maps_list, scenes, mu, 5 if quick else 11, 1)
    res["machine"]["load_average_at_end"] = os.getloadavg()
    res["machine"]["seconds"] = time.perf_counter() - started
    res["machine"]["cpu_seconds"] = time.process_time() - cpu0
    write_json(out_dir / "refine.json", res, indent=2)
    print_table(res)
    return res


def print_table(res: dict) -> None:
    j, n = res["jax"], res["numpy"]
    print("\nrefine: full four-stage schedule, 3 views 480x640, score maps 60x80 (skeletons/s)")
    print(f"  {'batch':>6} {'jax':>10} {'numpy':>10} {'jax/numpy':>10}")
    for b, r in j.items():
        print(
            f"  {b:>6} {r['skeletons_per_s']:10.1f} {n['skeletons_per_s']:10.2f} "
            f"{r['skeletons_per_s'] / n['skeletons_per_s']:10.1f}"
        )
    a = res.get("association")
    if a:
        print(
            f"  with the association stage ({a['labels_first_stage']} labels in the first), "
            f"batch {a['batch']}: {a['skeletons_per_s']:.1f} skeletons/s; NumPy reference on "
            f"the same label sets {a['numpy_skeletons_per_s']:.2f}/s: "
            f"{a['speedup_vs_numpy']:.0f}x (same joints: {a['same_joints_as_numpy']})"
        )
    c = res.get("configured")
    if c:
        print(
            f"  configured refinement (configs.REFINE_*), batch {c['batch']}: "
            f"{c['skeletons_per_s']:.1f} skeletons/s"
        )
    p = res["pgmax"]
    pg = p.get("pgmax_problems_per_s")
    print(
        f"  one k=7 stage: jax {p['jax_stage_problems_per_s']:.1f}/s"
        + (
            f", pgmax (10 it) {pg:.2f}/s, ratio {p['jax_stage_problems_per_s'] / pg:.0f}x, "
            f"pgmax energy - exact {p['pgmax_energy_minus_exact']}"
            if isinstance(pg, float)
            else f", pgmax {p.get('pgmax')}"
        )
    )
    g = res["lambda_grid"]
    print(
        f"  lambda grid {g['grid']}: vmap {g['vmap_seconds_per_frame']:.2f} s/frame, loop "
        f"{g['loop_seconds_per_frame']:.2f} s/frame, speedup {g['speedup']:.1f}x "
        f"(same results: {g['same_results_last_frame']})"
    )
    m = res["machine"]
    print(
        f"  (load average {m['load_average_at_start']} -> {m['load_average_at_end']}, "
        f"{m['seconds']:.0f} s wall, {m['cpu_seconds']:.0f} s CPU)"
    )


if __name__ == "__main__":
    import sys

    main(
        pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else "outputs/bench"),
        quick="--quick" in sys.argv,
    )
