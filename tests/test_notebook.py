"""The walkthrough notebook runs end to end (smoke setting, Agg backend, as a script)."""

import os
import pathlib
import subprocess
import sys

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
NOTEBOOK = REPO / "notebooks" / "walkthrough.py"


def _models(tmp_path) -> dict:
    """Shipped models when the package has them, else tiny untrained ones (plumbing only)."""
    assets = REPO / "mvpose_jax" / "assets"
    if (assets / "detector_rgbd").is_dir() and (assets / "pictorial_rgbd").is_dir():
        return {}
    sys.path.insert(0, str(REPO / "tests" / "pipeline"))
    try:
        import ml_collections
        from test_pipeline_e2e import tiny_detector

        from mvpose_jax import detector, pictorial
    finally:
        sys.path.pop(0)
    det_cfg = ml_collections.ConfigDict(
        {
            "model": {"arch": "tiny", "width": 8, "locref": False, "head_bias_init": 1.0},
            "data": {"modality": "rgbd", "scale": 1.0},
            "seed": 0,
        }
    )
    detector.export_detector(tiny_detector(det_cfg), det_cfg, tmp_path / "det")
    ps = pictorial.init_params(
        pictorial.PSConfig(num_candidates=6, max_people=3, num_roots=6, threshold=-1e9),
        trained=True,
    )
    pictorial.save_params(ps, tmp_path / "ps")
    return {"MVPOSE_DETECTOR": str(tmp_path / "det"), "MVPOSE_PICTORIAL": str(tmp_path / "ps")}


def test_notebook_is_valid_jupytext():
    jupytext = pytest.importorskip("jupytext")
    nb = jupytext.read(NOTEBOOK)
    kinds = [c.cell_type for c in nb.cells]
    assert kinds.count("markdown") >= 5 and kinds.count("code") >= 8


@pytest.mark.slow  # a minute; `make test-slow` runs it
def test_walkthrough_runs_in_smoke_setting(tmp_path):
    env = dict(os.environ, MVPOSE_SMOKE="1", MPLBACKEND="Agg", MVPOSE_OUT=str(tmp_path / "out"))
    env.update(_models(tmp_path))
    out = subprocess.run(
        [sys.executable, str(NOTEBOOK)],
        capture_output=True,
        text=True,
        cwd=REPO,
        env=env,
        timeout=900,
    )
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    figures = sorted(p.name for p in (tmp_path / "out").glob("*.png"))
    assert {"00_inputs.png", "01_scores_view1.png", "02_single_view.png"} <= set(figures)
    assert "stages: ['detector', 'pictorial'" in out.stdout
    assert (tmp_path / "out" / "predictions" / "predictions3d.json").is_file()
