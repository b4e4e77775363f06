"""The whole pipeline of this checkout against an earlier revision's, side by side.

    python -m benchmarks.against_revision --rev 5a5c3d7 [--rounds 4] [--runs 3]

The revision is checked out into a temporary git worktree (its own code and its own
shipped models), and each checkout's end-to-end pipeline (``bench_pipeline``'s six
640 x 480 frames of 3 views, prior fitted on them, a first pass without and one with the
prior untimed, so that no timed pass compiles) is timed in a fresh process, the two
alternated over ``rounds`` (the order swapped every round), so that the machine's drift
falls on both alike. Writes ``against_<rev>.json`` (seconds per frame
of every run, per stage, the medians and their ratio, the CPU) into ``--out``. The earlier
revision must have ``benchmarks/bench_pipeline.py`` with ``_render``, ``_models``,
``_views_of`` and ``_timed``, as this one does.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import shutil
import statistics
import subprocess
import sys
import tempfile

from benchmarks.machine import cpu_info, write_json

REPO = pathlib.Path(__file__).resolve().parents[1]

#: run in each checkout: prints one line "E2E <json>" with the runs' seconds per frame.
CHILD = r"""
import json, pathlib, sys, tempfile
sys.path.insert(0, ".")
import benchmarks.bench_pipeline as B
from configs.loader import load_config
from mvpose_jax import pipeline
tmp = pathlib.Path(tempfile.mkdtemp(prefix="against_"))
ids = B._render(tmp)
ds = pipeline.open_dataset(str(tmp / "annotations" / "mvor.json"))
frames = {fid: pipeline.load_frame(ds, fid) for fid in ds.frame_ids}
models, note = B._models()
cfg = load_config(B.REPO / "configs" / "pipeline.py")
pl = pipeline.Pipeline(cfg, **models)
e2e = [B._views_of(frames, f, 3) for f in ids["e2e"]]
pl.run(e2e, prior=False)
try:
    forest, _ = pipeline.fit_prior(pl.run(e2e, prior=False, refine=False), ds, cfg.prior.forest)
    pl.set_forest(forest)
except ValueError as exc:
    note += f"; prior not run: {exc}"
pl.run(e2e, prior=pl.forest is not None)  # untimed: the skeletons the prior keeps compile too
runs = []
for _ in range(int(sys.argv[1])):
    wall, stages, nsk = B._timed(pl, e2e, prior=pl.forest is not None)
    n = len(e2e)
    runs.append({"s_per_frame": wall / n, "stages": {k: v / n for k, v in stages.items()},
                 "skeletons": nsk})
print("E2E " + json.dumps({"note": note, "runs": runs}))
"""


def _time_checkout(root: pathlib.Path, script: pathlib.Path, runs: int) -> dict:
    proc = subprocess.run(
        [sys.executable, str(script), str(runs)], cwd=root, capture_output=True, text=True
    )
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("E2E ")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"timing {root} failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
    return json.loads(lines[-1][4:])


def main(rev: str, rounds: int, runs: int, out_dir: pathlib.Path) -> dict:
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="against_revision_"))
    base_root = tmp / "base"
    git = ["git", "-C", str(REPO)]
    try:
        subprocess.run(git + ["worktree", "add", "--detach", str(base_root), rev], check=True)
    except subprocess.CalledProcessError:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    script = tmp / "child.py"
    script.write_text(CHILD)
    sides = {"base": [], "head": []}
    try:
        for r in range(rounds):
            order = (("base", base_root), ("head", REPO))
            for name, root in order if r % 2 == 0 else order[::-1]:
                rec = _time_checkout(root, script, runs)
                sides[name].append(rec)
                ms = [round(1e3 * x["s_per_frame"], 1) for x in rec["runs"]]
                print(f"[against {rev}] round {r + 1} {name}: {ms} ms per frame")
    finally:
        subprocess.run(git + ["worktree", "remove", "--force", str(base_root)], check=False)
        shutil.rmtree(tmp, ignore_errors=True)
    med = {
        k: statistics.median(x["s_per_frame"] for rec in v for x in rec["runs"])
        for k, v in sides.items()
    }
    result = {
        "benchmark": "against_revision",
        "base_revision": rev,
        "head_revision": subprocess.run(
            git + ["rev-parse", "--short", "HEAD"], capture_output=True, text=True
        ).stdout.strip(),
        "head_has_uncommitted_changes": bool(
            subprocess.run(git + ["status", "--porcelain"], capture_output=True, text=True).stdout
        ),
        "cpu": cpu_info(),
        "rounds": rounds,
        "runs_per_round": runs,
        "median_s_per_frame": med,
        "median_frames_per_s": {k: 1.0 / v for k, v in med.items()},
        "head_over_base_time": med["head"] / med["base"],
        "median_stage_s_per_frame": {
            k: {
                s: statistics.median(x["stages"][s] for rec in v for x in rec["runs"])
                for s in v[0]["runs"][0]["stages"]
            }
            for k, v in sides.items()
        },
        "sides": sides,
    }
    path = write_json(pathlib.Path(out_dir) / f"against_{rev}.json", result, indent=1)
    print(
        f"[against {rev}] median {1e3 * med['base']:.1f} ms/frame (base) vs "
        f"{1e3 * med['head']:.1f} (head): head/base time {result['head_over_base_time']:.3f}; "
        f"wrote {path}"
    )
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rev", required=True, help="the earlier revision (any git commit-ish)")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--runs", type=int, default=3, help="timed passes per process")
    ap.add_argument("--out", type=pathlib.Path, default=REPO / "outputs" / "bench")
    a = ap.parse_args()
    main(a.rev, a.rounds, a.runs, a.out)
