"""Kernels of ``mvpose_jax.ops`` side by side with peers; writes ``ops.json``.

Usage::

    python -m benchmarks.bench_ops [--out outputs/bench] [--quick]

1. Generalized distance transform (2-D, exact) vs a NumPy implementation of the same
   dense algorithm, the NumPy lower-envelope algorithm, and (binary case: 0 inside, -inf
   outside, a = 1, b = 0) ``scipy.ndimage.distance_transform_edt`` squared; on 10 maps of
   60 x 80 (stride-8 score maps) and on one 480 x 640 map.
2. Tree max-product on the 10-node MVOR tree with 343 states per node and dense float32
   tables, batched over 256 problems: root max-marginals plus the decoded best
   configuration, vs a NumPy reference of the same algorithm and vs PGMax (max-product BP,
   temperature 0, 10 undamped iterations, run on fewer problems because it is slow).
3. Masked 7 x 7 median filter at 480 x 640 (no peer with the same missing-value rule is
   fast enough to time at that size; scipy's generic_filter is timed on a 60 x 80 crop).

Every timing is the best of a few repeats after a warm-up call (compilation excluded).
Peers that are not installed are reported as "not installed".
"""

from __future__ import annotations

import argparse
import functools
import os
import pathlib
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.machine import write_json
from mvpose_jax import ops
from mvpose_jax.skeleton import PARENTS

try:
    import scipy.ndimage as ndi
except ImportError:  # pragma: no cover - scipy is a project dependency
    ndi = None


#: process CPU seconds of the best-wall-time run of every timing, by call order; on a
#: shared machine CPU time is far less sensitive to other users' load than wall time.
CPU_SECONDS: list[float] = []


def _best_time(fn, repeats: int, *args) -> float:
    """Best wall time in seconds of ``fn(*args)`` over ``repeats`` runs (results blocked on)."""
    best, best_cpu = float("inf"), float("inf")
    for _ in range(repeats):
        c0 = time.process_time()
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        wall = time.perf_counter() - t0
        if wall < best:
            best, best_cpu = wall, time.process_time() - c0
    CPU_SECONDS.append(best_cpu)
    return best


# ----------------------------------------------------------------- distance transforms


def numpy_dt_dense_lines(f: np.ndarray, a: float, b: float, chunk: int = 32) -> np.ndarray:
    """Dense O(n^2) transform of every row of f (L, n), the algorithm ops uses for n <= 1024."""
    n = f.shape[-1]
    p = np.arange(n, dtype=np.float32)
    d = p[:, None] - p[None, :]
    cost = (a * d * d + b * d).astype(np.float32)
    out = np.empty_like(f)
    for s in range(0, f.shape[0], chunk):
        out[s : s + chunk] = np.max(f[s : s + chunk, None, :] - cost, axis=-1)
    return out


def numpy_dt_envelope_line(f: np.ndarray, a: float, b: float) -> np.ndarray:
    """Felzenszwalb-Huttenlocher lower envelope for one line (Python loop)."""
    n = f.shape[0]
    v = np.zeros(n, np.int64)
    z = np.zeros(n + 1)
    k = -1
    key = -f.astype(np.float64) + a * np.arange(n, dtype=np.float64) ** 2
    for q in range(n):
        if not np.isfinite(key[q]):
            continue
        while k >= 0:
            s = (key[q] - key[v[k]]) / (2 * a * (q - v[k]))
            if s <= z[k]:
                k -= 1
            else:
                break
        if k < 0:
            k = 0
            v[0] = q
            z[0] = -np.inf
        else:
            k += 1
            v[k] = q
            z[k] = s
        z[k + 1] = np.inf
    out = np.full(n, -np.inf, np.float32)
    if k < 0:
        return out
    shift = b / (2 * a)
    j = 0
    for p in range(n):
        while z[j + 1] <= p + shift:
            j += 1
        d = p - v[j]
        out[p] = f[v[j]] - a * d * d - b * d
    return out


def numpy_dt_2d(f: np.ndarray, line_fn) -> np.ndarray:
    """Separable 2-D transform of maps (..., H, W) with a = 1, b = 0 per axis."""
    h, w = f.shape[-2:]
    g = line_fn(f.reshape(-1, w)).reshape(f.shape)
    gt = np.swapaxes(g, -1, -2).reshape(-1, h)
    return np.swapaxes(line_fn(gt).reshape(*f.shape[:-2], w, h), -1, -2)


def bench_dt(rng, repeats: int, envelope_numpy: bool) -> dict:
    results = {}
    dense_np = lambda x: numpy_dt_dense_lines(x, 1.0, 0.0)
    env_np = lambda x: np.stack([numpy_dt_envelope_line(r, 1.0, 0.0) for r in x])
    for name, shape in (("10x60x80", (10, 60, 80)), ("1x480x640", (1, 480, 640))):
        inside = rng.random(shape) < 0.01
        binary = np.where(inside, 0.0, -np.inf).astype(np.float32)
        scores = (rng.random(shape) * 10.0).astype(np.float32)
        row = {"maps": shape[0], "height": shape[1], "width": shape[2]}
        for case, f in (("binary", binary), ("scores", scores)):
            fj = jnp.asarray(f)
            entry = {}
            outs = {}
            for method in ("auto", "dense", "envelope", "hybrid"):
                fn = jax.jit(
                    functools.partial(
                        ops.distance_transform_2d, a=(1.0, 1.0), b=(0.0, 0.0), method=method
                    )
                )
                outs[method] = np.asarray(fn(fj))
                entry[f"ops_{method}_s"] = _best_time(fn, repeats, fj)
                entry[f"ops_{method}_cpu_s"] = CPU_SECONDS[-1]
            out = outs["auto"]
            fn_arg = jax.jit(
                functools.partial(
                    ops.distance_transform_2d, a=(1.0, 1.0), b=(0.0, 0.0), return_argmax=True
                )
            )
            fn_arg(fj)
            entry["ops_auto_argmax_s"] = _best_time(fn_arg, repeats, fj)
            t0 = time.perf_counter()
            ref_dense = numpy_dt_2d(f, dense_np)
            entry["numpy_dense_s"] = time.perf_counter() - t0
            # Integer-valued inputs must match bit for bit; float scores up to rounding.
            if case == "binary":
                entry["equal_numpy_dense"] = bool(np.array_equal(out, ref_dense))
            else:
                entry["equal_numpy_dense"] = bool(np.allclose(out, ref_dense, rtol=1e-6, atol=1e-5))
                entry["max_abs_diff_numpy_dense"] = float(np.max(np.abs(out - ref_dense)))
            # The Python-loop envelope takes seconds per 480 x 640 map: run it once there.
            if envelope_numpy and (shape[0] > 1 or case == "binary"):
                t0 = time.perf_counter()
                ref_env = numpy_dt_2d(f, env_np)
                entry["numpy_envelope_s"] = time.perf_counter() - t0
                entry["equal_numpy_envelope"] = bool(
                    np.allclose(out, ref_env, rtol=1e-6, atol=1e-4)
                )
            if case == "binary":
                if ndi is None:
                    entry["scipy_edt_s"] = "not installed"
                else:
                    # ops auto and EDT alternate, best of 10 each, so both see the same
                    # load on a shared machine.
                    fn_auto = jax.jit(
                        functools.partial(ops.distance_transform_2d, a=(1.0, 1.0), b=(0.0, 0.0))
                    )
                    best, best_cpu, best_ops = float("inf"), float("inf"), float("inf")
                    for _ in range(max(repeats, 10)):
                        t0 = time.perf_counter()
                        jax.block_until_ready(fn_auto(fj))
                        best_ops = min(best_ops, time.perf_counter() - t0)
                        c0, t0 = time.process_time(), time.perf_counter()
                        edt = np.stack([ndi.distance_transform_edt(~m) ** 2 for m in inside])
                        wall = time.perf_counter() - t0
                        if wall < best:
                            best, best_cpu = wall, time.process_time() - c0
                    entry["scipy_edt_cpu_s"] = best_cpu
                    entry["scipy_edt_s"] = best
                    entry["ops_auto_beside_edt_s"] = best_ops
                    entry["equal_scipy_edt"] = bool(np.array_equal(-out, np.round(edt)))
            row[case] = entry
        results[name] = row
    return results


# ----------------------------------------------------------------------- tree kernel


def numpy_tree_solve(unaries: np.ndarray, tables: list, parents: np.ndarray, chunk: int = 1):
    """NumPy reference of the same upward pass + backtrack, batched over problems.

    Args:
      unaries: (P, N, S); tables: list of N entries, (P, S, S) arrays (None at the root).
      chunk: problems per vectorised add-and-max. One problem at a time keeps the
        (S, S) temporary in cache; at S = 343 that was measured about 1.25x faster (in
        CPU seconds) than chunks of 8, and faster than every larger chunk.

    Returns:
      (root_scores (P, S), states (P, N)) for the best root state of every problem.
    """
    structure = ops.tree_structure(parents)
    p_count, n, s = unaries.shape
    beliefs = unaries.astype(np.float32).copy()
    for level in reversed(structure.levels):
        for c in level:
            msg = np.empty((p_count, s), np.float32)
            for k in range(0, p_count, chunk):
                msg[k : k + chunk] = np.max(
                    tables[c][k : k + chunk] + beliefs[k : k + chunk, c, None, :], axis=-1
                )
            beliefs[:, structure.parents[c]] += msg
    root_scores = beliefs[:, structure.root]
    states = np.zeros((p_count, n), np.int64)
    states[:, structure.root] = np.argmax(root_scores, axis=-1)
    rows = np.arange(p_count)
    for level in structure.levels:
        for c in level:
            sp = states[:, structure.parents[c]]
            states[:, c] = np.argmax(tables[c][rows, sp] + beliefs[:, c], axis=-1)
    return root_scores, states


def config_scores(unaries, tables, parents, states) -> np.ndarray:
    rows = np.arange(unaries.shape[0])
    total = unaries[rows[:, None], np.arange(unaries.shape[1]), states].sum(-1).astype(np.float64)
    for c, t in enumerate(tables):
        if t is not None:
            total += t[rows, states[:, parents[c]], states[:, c]]
    return total


def pgmax_solver(parents: np.ndarray, num_states: int):
    """Builds a jitted, vmapped PGMax max-product solver.

    Returns:
      ``(solve, kids)``; None when PGMax is not installed; a message string when it is
      installed but fails to import.
    """
    try:
        import jax.extend

        if not hasattr(jax.lib, "xla_bridge"):
            # PGMax 0.6.1 calls jax.lib.xla_bridge.get_backend(), which moved here.
            jax.lib.xla_bridge = jax.extend.backend
        from pgmax import fgraph, fgroup, infer, vgroup
    except ImportError:
        return None
    except Exception as exc:  # noqa: BLE001 - an incompatible peer must not stop the bench
        return f"unavailable ({type(exc).__name__}: {exc})"
    n = len(parents)
    variables = vgroup.NDVarArray(num_states=num_states, shape=(n,))
    graph = fgraph.FactorGraph(variable_groups=[variables])
    kids = [c for c in range(n) if parents[c] >= 0]
    factor = fgroup.PairwiseFactorGroup(
        variables_for_factors=[[variables[int(parents[c])], variables[c]] for c in kids],
        log_potential_matrix=np.zeros((len(kids), num_states, num_states), np.float32),
    )
    graph.add_factors(factor)
    bp = infer.build_inferer(graph.bp_state, backend="bp")

    def solve(u, tables):
        arrays = bp.init(evidence_updates={variables: u}, log_potentials_updates={factor: tables})
        arrays = bp.run(arrays, num_iters=10, damping=0.0, temperature=0.0)
        beliefs = bp.get_beliefs(arrays)[variables]
        return beliefs, jnp.argmax(beliefs, axis=-1)

    return jax.jit(jax.vmap(solve)), kids


def bench_tree(rng, problems: int, pgmax_problems: int, repeats: int) -> dict:
    parents = np.asarray(PARENTS)
    n, s = len(parents), 343
    root = int(np.flatnonzero(parents == -1)[0])
    unaries = rng.standard_normal((problems, n, s), dtype=np.float32)
    tables = [
        None if c == root else rng.standard_normal((problems, s, s), dtype=np.float32)
        for c in range(n)
    ]
    out = {
        "nodes": n,
        "states": s,
        "problems": problems,
        "table_bytes_per_problem": 4 * (n - 1) * s * s,
    }

    def solve(u, pw):
        res = ops.tree_max_product(u, pw, parents)
        best = jnp.argmax(res.root_scores)
        return res.root_scores, ops.tree_backtrack(res, best)

    solve_batched = jax.jit(jax.vmap(solve))

    # The floor of any exact max-product over dense tables: every table read once, its
    # child belief added and each row reduced, one fused XLA op per edge and nothing else
    # (no message accumulation, no backtracking). It bounds what the kernel can reach here.
    @jax.jit
    def add_max_only(u, pw):
        return [jnp.max(t + u[:, c, None, :], axis=-1) for c, t in enumerate(pw) if t is not None]

    # Tables are put on the device once, outside every timed call; NumPy reads its own arrays.
    uj = jax.device_put(unaries)
    tj = [None if t is None else jax.device_put(t) for t in tables]
    scores_ops, states_ops = solve_batched(uj, tj)
    scores_np, states_np = numpy_tree_solve(unaries, tables, parents)
    # Ours and the NumPy reference (also with its former chunk of 8 problems) interleaved
    # in one loop, best wall time of each, so a change in the machine's load hits all alike.
    peers = {
        "ops_per_edge_tables": lambda tj=tj: solve_batched(uj, tj),
        "floor_add_max_only": lambda tj=tj: add_max_only(uj, tj),
        "numpy": lambda: numpy_tree_solve(unaries, tables, parents),
        "numpy_chunk8": lambda: numpy_tree_solve(unaries, tables, parents, chunk=8),
    }
    best = {name: (float("inf"), float("inf")) for name in peers}
    for _ in range(max(repeats, 5)):
        for name, fn in peers.items():
            c0, t0 = time.process_time(), time.perf_counter()
            jax.block_until_ready(fn())
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            if wall < best[name][0]:
                best[name] = (wall, cpu)
    for name, (wall, cpu) in best.items():
        out[f"{name}_problems_per_s"] = problems / wall
        out[f"{name}_problems_per_cpu_s"] = problems / cpu
    out["equal_numpy_root_scores"] = bool(
        np.allclose(np.asarray(scores_ops), scores_np, rtol=1e-5, atol=1e-4)
    )
    out["equal_numpy_states"] = bool(np.array_equal(np.asarray(states_ops), states_np))
    best_ops = config_scores(unaries, tables, parents, np.asarray(states_ops))
    out["ops_config_score_is_max"] = bool(
        np.allclose(best_ops, np.asarray(scores_ops).max(-1), rtol=1e-5, atol=1e-3)
    )
    del peers, tj

    _stacked_layout(out, solve_batched, tables, uj, scores_ops, repeats)
    _pgmax_peer(out, parents, s, unaries, tables, uj, scores_ops, pgmax_problems, repeats)
    return out


def _stacked_layout(out, solve_batched, tables, uj, scores_ops, repeats) -> None:
    """The stacked (N, S, S) table layout's rate and agreement, into ``out``."""
    n, s = len(tables), uj.shape[-1]
    root = next(c for c, t in enumerate(tables) if t is None)
    # XLA copies each edge slice before reducing it.
    stacked_count = min(len(uj), 128)
    stacked = np.zeros((stacked_count, n, s, s), np.float32)
    for c in range(n):
        if c != root:
            stacked[:, c] = tables[c][:stacked_count]
    sj = jnp.asarray(stacked)
    del stacked
    us = uj[:stacked_count]
    got = solve_batched(us, sj)
    out["equal_stacked_layout"] = bool(
        np.array_equal(np.asarray(got[0]), np.asarray(scores_ops[:stacked_count]))
    )
    t = _best_time(solve_batched, repeats, us, sj)
    out["ops_stacked_table_problems_per_s"] = stacked_count / t
    del sj


def _pgmax_peer(out, parents, s, unaries, tables, uj, scores_ops, pgmax_problems, repeats) -> None:
    """PGMax's loopy max-product on the same trees (when installed): rate and agreement."""
    root = int(np.flatnonzero(parents == -1)[0])
    built = pgmax_solver(parents, s)
    if built is None or isinstance(built, str):
        out["pgmax_problems_per_s"] = "not installed" if built is None else built
    else:
        pg_solve, kids = built
        k = pgmax_problems
        pg_tables = jnp.asarray(np.stack([tables[c][:k] for c in kids], axis=1))
        beliefs, pg_states = pg_solve(uj[:k], pg_tables)
        t = _best_time(pg_solve, max(1, repeats - 1), uj[:k], pg_tables)
        out["pgmax_problems"] = k
        out["pgmax_problems_per_s"] = k / t
        out["pgmax_problems_per_cpu_s"] = k / CPU_SECONDS[-1]
        rb = np.asarray(beliefs)[:, root]
        ours = np.asarray(scores_ops[:k])
        out["pgmax_root_max_marginals_match"] = bool(
            np.allclose(
                rb - rb.max(-1, keepdims=True), ours - ours.max(-1, keepdims=True), atol=1e-3
            )
        )
        pg_scores = config_scores(
            unaries[:k],
            [None if t is None else t[:k] for t in tables],
            parents,
            np.asarray(pg_states),
        )
        out["pgmax_map_score_matches"] = bool(
            np.allclose(pg_scores, ours.max(-1), rtol=1e-5, atol=1e-3)
        )


# -------------------------------------------------------------------------- median


def bench_median(rng, repeats: int) -> dict:
    depth = rng.integers(500, 5000, (480, 640)).astype(np.uint16)
    depth[rng.random(depth.shape) < 0.3] = 0
    dj = jnp.asarray(depth)
    fn = jax.jit(ops.masked_median_filter)
    fn(dj)
    out = {"ops_480x640_s": _best_time(fn, repeats, dj)}
    if ndi is None:
        out["scipy_generic_filter_60x80_s"] = "not installed"
        return out
    crop = depth[:60, :80]

    def lower_median(w):
        v = np.sort(w[w != 0])
        return 0.0 if v.size == 0 else v[(v.size - 1) // 2]

    t0 = time.perf_counter()
    ref = ndi.generic_filter(
        crop.astype(np.float64), lower_median, size=7, mode="constant", cval=0.0
    )
    out["scipy_generic_filter_60x80_s"] = time.perf_counter() - t0
    cj = jnp.asarray(crop)
    got = fn(cj)
    out["ops_60x80_s"] = _best_time(fn, repeats, cj)
    out["equal_scipy_60x80"] = bool(np.array_equal(np.asarray(got), ref.astype(np.uint16)))
    return out


# --------------------------------------------------------------------------- report


def _fmt(x) -> str:
    return x if isinstance(x, str) else f"{x:.4g}"


def _ratio(a, b) -> str:
    if isinstance(a, str) or isinstance(b, str):
        return "-"
    return f"{a / b:.2f}x"


def print_tables(res: dict) -> None:
    print(
        "\n== ops: distance transform 2-D (seconds per batch of maps; ratio = peer / ops auto;"
        " vs EDT: both alternating, best of 10) =="
    )
    print(
        f"{'maps':<11}{'case':<8}{'ops auto':>10}{'ops dense':>10}{'ops env':>10}"
        f"{'ops hyb':>10}{'ops +arg':>10}{'np dense':>10}{'np env':>10}{'scipy EDT':>11}"
        f"{'vs np':>8}{'vs EDT':>8}  exact"
    )
    for name, row in res["distance_transform"].items():
        for case in ("binary", "scores"):
            e = row[case]
            edt = e.get("scipy_edt_s", "-")
            env = e.get("numpy_envelope_s", "skipped")
            checks = [k for k in e if k.startswith("equal_")]
            exact = all(e[k] for k in checks)
            vs_edt = _ratio(edt, e.get("ops_auto_beside_edt_s", e["ops_auto_s"]))
            print(
                f"{name:<11}{case:<8}{_fmt(e['ops_auto_s']):>10}{_fmt(e['ops_dense_s']):>10}"
                f"{_fmt(e['ops_envelope_s']):>10}{_fmt(e['ops_hybrid_s']):>10}"
                f"{_fmt(e['ops_auto_argmax_s']):>10}{_fmt(e['numpy_dense_s']):>10}{_fmt(env):>10}"
                f"{_fmt(edt):>11}{_ratio(e['numpy_dense_s'], e['ops_auto_s']):>8}"
                f"{vs_edt if case == 'binary' else '-':>8}  {exact}"
            )
    t = res["tree"]
    print(
        f"\n== ops: tree max-product, {t['nodes']} nodes x {t['states']} states, dense f32 "
        f"(problems/s; ratio = ops / peer) =="
    )
    ops_rate = t["ops_per_edge_tables_problems_per_s"]
    rows = [
        ("ops, per-edge tables", ops_rate, t["problems"]),
        ("ops, stacked (N,S,S)", t["ops_stacked_table_problems_per_s"], min(t["problems"], 128)),
        ("floor: add + max only", t["floor_add_max_only_problems_per_s"], t["problems"]),
        ("numpy reference", t["numpy_problems_per_s"], t["problems"]),
        ("numpy, chunks of 8", t["numpy_chunk8_problems_per_s"], t["problems"]),
        ("pgmax (10 it, T=0)", t["pgmax_problems_per_s"], t.get("pgmax_problems", "-")),
    ]
    for label, rate, count in rows:
        print(
            f"  {label:<24}{_fmt(rate):>12} problems/s  on {count:>4} problems   "
            f"ops/peer {_ratio(ops_rate, rate)}"
        )
    floor = t["floor_add_max_only_problems_per_s"]
    print(
        f"  the add + max floor alone is {_ratio(floor, t['numpy_problems_per_s'])} the NumPy "
        f"reference; the kernel reaches {_ratio(ops_rate, floor)} of that floor"
    )
    print(
        "  checks: "
        + ", ".join(
            f"{k}={v}"
            for k, v in t.items()
            if k.startswith(("equal", "pgmax_root", "pgmax_map", "ops_config"))
        )
    )
    m = res["median"]
    print("\n== ops: masked median 7x7 (seconds) ==")
    print(
        f"  ops 480x640 {_fmt(m['ops_480x640_s'])}   ops 60x80 {_fmt(m.get('ops_60x80_s', '-'))}   "
        f"scipy generic_filter 60x80 {_fmt(m['scipy_generic_filter_60x80_s'])}   "
        f"equal={m.get('equal_scipy_60x80', '-')}"
    )


def main(out_dir: pathlib.Path, quick: bool = False) -> dict:
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    rng = np.random.default_rng(0)
    repeats = 2 if quick else 3
    res = {
        "machine": {
            "platform": platform.platform(),
            "cpu_count": os.cpu_count(),
            "jax": jax.__version__,
            "device": str(jax.devices()[0]),
            "load_average_at_start": os.getloadavg(),
        },
        "distance_transform": bench_dt(rng, repeats, envelope_numpy=not quick),
        "tree": bench_tree(
            rng, problems=64 if quick else 256, pgmax_problems=4 if quick else 8, repeats=repeats
        ),
        "median": bench_median(rng, repeats),
    }
    res["machine"]["load_average_at_end"] = os.getloadavg()
    res["machine"]["seconds"] = time.perf_counter() - started
    write_json(out_dir / "ops.json", res, indent=2)
    print_tables(res)
    machine = res["machine"]
    print(
        f"  (load average {machine['load_average_at_start']} -> {machine['load_average_at_end']}, "
        f"{machine['seconds']:.0f} s)"
    )
    return res


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="outputs/bench")
    parser.add_argument("--quick", action="store_true", help="fewer problems and repeats")
    args = parser.parse_args()
    main(pathlib.Path(args.out), quick=args.quick)
