"""Benchmark JSONs record the machine: benchmarks.machine and the stamping in run_all."""

from __future__ import annotations

import json

from benchmarks import machine, run_all

CPUINFO = """processor\t: 0
vendor_id\t: AuthenticAMD
model name\t: AMD EPYC 7B13
flags\t\t: fpu sse2 avx2 fma
processor\t: 1
model name\t: other
flags\t\t: avx512f
"""


def test_cpu_info_reads_the_first_processor(tmp_path):
    path = tmp_path / "cpuinfo"
    path.write_text(CPUINFO)
    info = machine.cpu_info(path)
    assert info["model"] == "AMD EPYC 7B13"
    assert info["flags"] == ["avx2", "fma", "fpu", "sse2"]
    assert info["cores"] >= 1 and info["versions"]["numpy"]
    missing = machine.cpu_info(tmp_path / "absent")  # no /proc: platform's name, no flags
    assert missing["flags"] == [] and isinstance(missing["model"], str)


def test_run_all_stamps_every_json_once(tmp_path, monkeypatch):
    pkg = tmp_path / "fakebench2"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "bench_plain.py").write_text(
        "import json\ndef main(out_dir):\n    (out_dir / 'plain.json').write_text("
        "json.dumps({'x': 1}))\n"
    )
    (pkg / "bench_own.py").write_text(
        "from benchmarks.machine import write_json\n"
        "def main(out_dir):\n    write_json(out_dir / 'own.json', {'y': 2})\n"
    )
    (pkg / "bench_list.py").write_text(
        "import json\ndef main(out_dir):\n    (out_dir / 'list.json').write_text('[1, 2]')\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    out = tmp_path / "out"
    recs = run_all.run_all(out, package="fakebench2", bench_dir=pkg)
    assert {r["name"]: r["status"] for r in recs} == {"list": "ok", "own": "ok", "plain": "ok"}
    want = machine.cpu_info()
    for name, key, value in (("plain", "x", 1), ("own", "y", 2)):
        data = json.loads((out / f"{name}.json").read_text())
        assert data[key] == value and data["cpu"]["model"] == want["model"]
        assert data["cpu"]["flags"] == want["flags"]
    assert json.loads((out / "list.json").read_text()) == [1, 2]  # not an object: left as is
    assert not machine.stamp_json(out / "own.json")  # once per file
    summary_dir = tmp_path / "summary"
    summary_dir.mkdir()
    monkeypatch.setattr(run_all, "run_all", lambda out_dir, only=None: recs)
    assert run_all.main(["--out", str(summary_dir)]) == 0
    summary = json.loads((summary_dir / "summary.json").read_text())
    assert summary["cpu"]["model"] == want["model"]
    assert [b["name"] for b in summary["benchmarks"]] == ["list", "own", "plain"]
