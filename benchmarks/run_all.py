"""Runs every benchmark module and prints a summary (what `make bench` runs).

Usage::

    python -m benchmarks.run_all [--only NAME ...] [--out outputs/bench]

Each ``benchmarks/bench_<name>.py`` module exposes ``main(out_dir: pathlib.Path)``, writes
``<name>.json`` into ``out_dir`` and prints its own side-by-side table. A module that fails
to import or raises is reported with its traceback and does not stop the others; the exit
status is 1 when any module failed. The summary is also written to ``out_dir/summary.json``
(``{"cpu": ..., "benchmarks": [...]}``). Every JSON records the machine once under ``"cpu"``
(model, flags, cores: :mod:`benchmarks.machine`); a module's JSON without it gets it here.
"""

from __future__ import annotations

import argparse
import importlib
import pathlib
import sys
import time
import traceback

from benchmarks import machine

BENCH_DIR = pathlib.Path(__file__).resolve().parent


def discover(bench_dir: pathlib.Path = BENCH_DIR) -> list[str]:
    """Module names (``bench_*``) of the benchmark files in ``bench_dir``, sorted."""
    return sorted(p.stem for p in bench_dir.glob("bench_*.py"))


def run_module(name: str, out_dir: pathlib.Path, package: str = "benchmarks") -> dict:
    """Imports ``package.name`` and calls its ``main(out_dir)``; never raises.

    Returns:
      {"name", "status": "ok" | "failed", "seconds", "error" (on failure), "json" (the path
      of ``<name without bench_>.json`` when the module wrote it)}.
    """
    short = name.removeprefix("bench_")
    t0 = time.perf_counter()
    started = time.time()
    record = {"name": short}
    try:
        module = importlib.import_module(f"{package}.{name}")
        main = getattr(module, "main", None)
        if not callable(main):
            raise TypeError(f"{package}.{name} has no callable main(out_dir)")
        main(out_dir)
        record["status"] = "ok"
    except BaseException as exc:  # noqa: BLE001 - one benchmark must not stop the others
        if isinstance(exc, KeyboardInterrupt):
            raise
        record["status"] = "failed"
        record["error"] = f"{type(exc).__name__}: {exc}"
        record["traceback"] = traceback.format_exc()
        print(record["traceback"], file=sys.stderr)
    record["seconds"] = round(time.perf_counter() - t0, 2)
    out_json = out_dir / f"{short}.json"
    if out_json.exists() and out_json.stat().st_mtime >= started - 1.0:
        record["json"] = str(out_json)
        try:
            machine.stamp_json(out_json)
        except (OSError, ValueError) as exc:  # a result that is not a JSON object stays
            record["cpu_stamp_error"] = f"{type(exc).__name__}: {exc}"
    return record


def run_all(
    out_dir: pathlib.Path,
    only: list[str] | None = None,
    package: str = "benchmarks",
    bench_dir: pathlib.Path = BENCH_DIR,
) -> list[dict]:
    """Runs the selected benchmark modules in name order and returns their records."""
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    names = discover(bench_dir)
    if only:
        wanted = {n.removeprefix("bench_") for n in only}
        unknown = wanted - {n.removeprefix("bench_") for n in names}
        if unknown:
            raise ValueError(
                f"unknown benchmark(s) {sorted(unknown)}; available: "
                f"{[n.removeprefix('bench_') for n in names]}"
            )
        names = [n for n in names if n.removeprefix("bench_") in wanted]
    records = []
    for name in names:
        print(f"\n=== benchmark {name.removeprefix('bench_')} ===", flush=True)
        records.append(run_module(name, out_dir, package))
    return records


def print_summary(records: list[dict]) -> None:
    """Prints one line per benchmark: status, wall time, output JSON or the error."""
    print("\n=== summary ===")
    print(f"{'benchmark':<20} {'status':<8} {'seconds':>8}  result")
    for r in records:
        detail = r.get("json", "") if r["status"] == "ok" else r.get("error", "")
        print(f"{r['name']:<20} {r['status']:<8} {r['seconds']:>8.1f}  {detail}")
    failed = [r["name"] for r in records if r["status"] != "ok"]
    print(
        f"{len(records) - len(failed)}/{len(records)} benchmarks ran"
        + (f"; failed: {', '.join(failed)}" if failed else "")
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="outputs/bench", help="output folder")
    parser.add_argument("--only", nargs="*", help="benchmark names (without bench_)")
    args = parser.parse_args(argv)
    out_dir = pathlib.Path(args.out)
    records = run_all(out_dir, args.only)
    print_summary(records)
    summary = [{k: v for k, v in r.items() if k != "traceback"} for r in records]
    machine.write_json(out_dir / "summary.json", {"benchmarks": summary})
    return 0 if all(r["status"] == "ok" for r in records) else 1


if __name__ == "__main__":
    sys.exit(main())
