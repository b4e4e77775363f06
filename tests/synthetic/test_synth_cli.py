"""The command line, end to end in a subprocess (tiny images)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _run(*args):
    return subprocess.run(
        [sys.executable, "-m", "mvpose_jax.data.synthetic", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_generate_and_render_mvor_cli(tmp_path, mvor_sample):
    small = [
        "--config",
        str(ROOT / "configs/synthetic.py:smoke"),
        "--config.image.width=64",
        "--config.image.height=48",
        "--quiet",
    ]
    r = _run(
        "generate",
        "--out",
        str(tmp_path / "g"),
        "--frames",
        "2",
        "--seed",
        "4",
        "--days",
        "2",
        "--preview",
        str(tmp_path / "g.png"),
        *small,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    data = json.loads((tmp_path / "g/annotations/mvor.json").read_text())
    assert len(data["multiview_images"]) == 2
    assert sorted({i["day_id"] for i in data["images"]}) == [1, 2]
    assert data["info"]["seed"] == 4
    assert (tmp_path / "g.png").is_file()
    assert len(list((tmp_path / "g").rglob("depth/*.png"))) == 6
    r = _run(
        "render-mvor",
        "--annotations",
        str(mvor_sample),
        "--out",
        str(tmp_path / "m"),
        "--frames",
        "1",
        *small,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads((tmp_path / "m/annotations/mvor.json").read_text())
    assert len(out["multiview_images"]) == 1


@pytest.mark.parametrize(
    "args, message",
    [
        (["frobnicate", "--out", "x"], "usage"),
        (["generate"], "--out is required"),
        (["render-mvor", "--out", "x"], "needs --annotations"),
    ],
)
def test_cli_usage_errors(args, message):
    r = _run(*args)
    assert r.returncode != 0
    assert message in r.stderr + r.stdout
