"""The "pictorial" skeleton source end to end: detector -> 3DPS -> room-frame skeletons.

Slow (compiles a detector and the pictorial stage, renders a synthetic frame): run with
``pytest -m slow tests/experiments/test_pictorial_source.py``.
"""

import importlib

import numpy as np
import pytest

from mvpose_jax.skeleton import NUM_JOINTS


@pytest.mark.slow
def test_pictorial_source_on_a_synthetic_frame(tmp_path):
    from mvpose_jax import detector, pictorial
    from mvpose_jax.data.mvor import load_mvor
    from mvpose_jax.data.synthetic import generate_dataset
    from mvpose_jax.prior import skeleton_features
    from mvpose_jax.prior.sources import PictorialSource

    scfg = importlib.import_module("configs.synthetic").get_config("smoke")
    scfg.frames, scfg.days = 1, 1
    ann = generate_dataset(tmp_path / "ds", scfg, progress=False)
    ds = load_mvor(ann, root=tmp_path / "ds")
    dcfg = importlib.import_module("configs.detector").get_config("smoke")
    detector.export_detector(detector.create_detector(dcfg, seed=0), dcfg, tmp_path / "det")
    pictorial.save_params(pictorial.argmax_params(), tmp_path / "pic")

    src = PictorialSource(str(tmp_path / "det"), str(tmp_path / "pic"))
    frame = ds[0]
    fs = src.frame(frame)
    assert len(fs.views) == frame.num_views
    assert sum(len(vs) for vs in fs.views) > 0 and sum(vs.valid.sum() for vs in fs.views) > 0
    wfc = np.linalg.inv(np.asarray(frame.rig.cameras.cam_from_world, np.float64))
    for vs in fs.views:
        n = len(vs)
        assert vs.uv.shape == (n, NUM_JOINTS, 2) and vs.labels.shape == (n,)
        # room joints are the camera-frame joints moved by the view's pose: check by
        # projecting back into the view and comparing with the detected pixels
        cam_from_world = np.linalg.inv(wfc[vs.view])
        for i in range(n):
            ok = vs.valid[i]
            xc = vs.joints_room[i][ok] @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
            f = np.asarray(frame.rig.cameras.focal[vs.view], np.float64)
            c = np.asarray(frame.rig.cameras.principal[vs.view], np.float64)
            uv = xc[:, :2] / xc[:, 2:] * f + c
            np.testing.assert_allclose(uv, vs.uv[i][ok], atol=1.0)
        assert np.all(np.isfinite(skeleton_features(vs.joints_room, vs.valid, vs.scores)))
