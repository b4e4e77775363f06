"""``python -m experiments.run_pipeline`` on a recording of one's own cameras (what
``mvpose_jax.data.importer`` writes: calibration and images, no annotations) without
training days: it runs with the shipped prior, writes predictions, figures and metrics where
truth exists, counts an unreadable frame, and a run in which every frame is unreadable exits
with status 1 and its first error.

The detector and pictorial parameters are tiny untrained ones written to disk (the runs
check the command's plumbing, not accuracy); the prior is the shipped forest.
"""

import json
import os
import pathlib
import subprocess
import sys

import cv2
import ml_collections
import numpy as np
import pytest

from mvpose_jax import detector, geometry, pictorial
from mvpose_jax.data.importer import import_recording
from mvpose_jax.data.mvor import load_mvor

REPO = pathlib.Path(__file__).resolve().parents[2]
W, H = 80, 64
NAMES = ("north", "east", "south")


def _tiny_models(folder: pathlib.Path) -> dict:
    sys.path.insert(0, str(REPO / "tests" / "pipeline"))
    try:
        from test_pipeline_e2e import tiny_detector
    finally:
        sys.path.pop(0)
    det_cfg = ml_collections.ConfigDict(
        {
            "model": {"arch": "tiny", "width": 8, "locref": False, "head_bias_init": 1.0},
            "data": {"modality": "rgbd", "scale": 1.0},
            "seed": 0,
        }
    )
    detector.export_detector(tiny_detector(det_cfg), det_cfg, folder / "det")
    ps = pictorial.init_params(
        pictorial.PSConfig(
            num_candidates=6, max_people=3, num_roots=6, search_size=5, median_size=3
        ),
        trained=True,
    )
    pictorial.save_params(ps, folder / "ps")
    return {"detector": folder / "det", "pictorial": folder / "ps"}


def _own_recording(folder: pathlib.Path, num_frames: int) -> pathlib.Path:
    """Colour + depth PNGs of three ceiling cameras and their OpenCV camera file, imported
    into the MVOR layout; returns the annotation file (no persons in it)."""
    rng = np.random.default_rng(0)
    cams = []
    for v, a in enumerate(np.linspace(0.3, 0.3 + 2 * np.pi, 3, endpoint=False)):
        T = geometry.look_at((3000 * np.cos(a), 3000 * np.sin(a), 2400), (0, 0, 1000))
        cams.append(
            {
                "name": NAMES[v],
                "K": [[70.0, 0, 39.5], [0, 70.0, 31.5], [0, 0, 1]],
                "dist": [0.0] * 5,
                "R": np.asarray(T)[:3, :3].tolist(),
                "t": np.asarray(T)[:3, 3].tolist(),
                "depth_scale": 1.0,
            }
        )
        for kind in ("color", "depth"):
            (folder / "rec" / NAMES[v] / kind).mkdir(parents=True)
        for k in range(num_frames):
            bgr = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
            depth = (2500 + rng.integers(0, 500, (H, W))).astype(np.uint16)
            cv2.imwrite(str(folder / "rec" / NAMES[v] / "color" / f"{k}.png"), bgr)
            cv2.imwrite(str(folder / "rec" / NAMES[v] / "depth" / f"{k}.png"), depth)
    (folder / "cameras.json").write_text(json.dumps({"cameras": cams}))
    res = import_recording(folder / "rec", folder / "cameras.json", folder / "myor")
    data = json.loads(res.annotations.read_text())
    assert data["annotations"] == [] and data.get("annotations3D", []) == []
    return res.annotations


def _run_pipeline(ann, models, out, *extra) -> subprocess.CompletedProcess:
    cmd = [
        sys.executable,
        "-m",
        "experiments.run_pipeline",
        "--config=configs/pipeline.py:smoke",
        f"--config.data.annotations={ann}",
        f"--config.models.detector={models['detector']}",
        f"--config.models.pictorial={models['pictorial']}",
        "--config.pictorial.threshold=-1e9",  # decode every root state the NMS leaves
        "--config.prior.threshold=0.0",  # keep every skeleton: fusion and refinement run
        "--config.runner.progress=False",
        f"--workdir={out}",
        *extra,
    ]
    env = dict(os.environ, MPLBACKEND="Agg")
    return subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, env=env, timeout=900)


def _break_colour(ann: pathlib.Path, frame: int) -> None:
    """Overwrites every camera's colour PNG of one frame with bytes no decoder reads."""
    for path in sorted(ann.parent.parent.glob(f"day1/cam*/color/{frame:06d}.png")):
        path.write_bytes(b"not a png")


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    return _tiny_models(tmp_path_factory.mktemp("models"))


def test_a_recording_without_truth_runs_with_the_shipped_prior(models, tmp_path):
    ann = _own_recording(tmp_path, 3)
    _break_colour(ann, 1)
    out = tmp_path / "run"
    res = _run_pipeline(ann, models, out, "--config.data.max_frames=3")
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    pred = json.loads((out / "predictions3d.json").read_text())
    assert pred, "the tiny models are meant to give skeletons"
    frame_ids = load_mvor(ann, check_root=False).frame_ids
    assert {p["image_ids"] for p in pred} <= {frame_ids[0], frame_ids[2]}
    figures = sorted(p.name for p in out.glob("*.png"))
    assert any(n.startswith("views_") for n in figures), figures
    assert any(n.startswith("skeletons3d_") for n in figures), figures
    m = json.loads((out / "metrics.json").read_text())
    assert m["truth"] == {"2d": False, "3d": False}
    assert m["pck2d"] is None and m["errors3d"] is None and m["detect3d"] is None
    assert m["num_frames"] == 2 and m["num_failed_frames"] == 1
    assert m["run"]["prior"].endswith("prior_rgbd/forest.skops")
    errors = json.loads((out / "errors.json").read_text())
    assert [e["frame_id"] for e in errors] == [frame_ids[1]]
    assert "cannot decode colour image" in errors[0]["error"]
    text = res.stdout
    assert f"1 of 3 frames failed: their errors are in {out / 'errors.json'}" in text
    assert "no 2D keypoint annotations" in text and "no 3D annotations" in text
    # The shipped prior was fitted on the shipped models' skeletons, not the tiny ones'.
    assert "[pipeline] note: detector" in text and "refit it" in text


def test_a_run_where_every_frame_failed_exits_with_its_first_error(models, tmp_path):
    ann = _own_recording(tmp_path, 2)
    for k in range(2):
        _break_colour(ann, k)
    res = _run_pipeline(ann, models, tmp_path / "run")
    assert res.returncode == 1, res.stdout[-3000:] + res.stderr[-3000:]
    assert "error: no frame has a result: 2 of 2 frames failed" in res.stderr
    assert "cannot decode colour image" in res.stderr and "000000.png" in res.stderr
    assert "Traceback" not in res.stderr
    assert not (tmp_path / "run" / "metrics.json").exists()
