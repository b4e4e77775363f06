"""The limb term through the stages that run the detector: the pipeline, the single-view
views of Table 1 and the protocol (``pipeline.adapt``), and the prior's skeleton source.

A tiny untrained detector with the limb head gives real (small, non-zero) fields; the
pictorial parameters get non-zero limb weights, so the term changes the edge tables. The
checks are that each stage hands the detector's fields to 3DPS exactly when both models
have the term, and that dropping the fields is the same as weights of zero.
"""

import dataclasses

import jax
import ml_collections
import numpy as np
import pytest
import test_pipeline_e2e as T

from mvpose_jax import detector, pictorial, pipeline
from mvpose_jax.pipeline import adapt


def _det_cfg(limbs: bool):
    return ml_collections.ConfigDict(
        {
            "model": {
                "arch": "tiny",
                "width": 8,
                "locref": False,
                "limb_fields": limbs,
                "head_bias_init": 1.0,
            },
            "data": {"modality": "rgbd", "scale": 1.0},
            "seed": 0,
        }
    )


def _limb_detector():
    model = T.tiny_detector(_det_cfg(True), seed=3)
    return model, _det_cfg(True)


def _params(limb_weight: float):
    ps = pictorial.init_params(
        pictorial.PSConfig(
            num_candidates=6, max_people=3, num_roots=6, search_size=5, median_size=3
        ),
        trained=True,
    )
    return dataclasses.replace(ps, limb=np.full(ps.limb.shape, limb_weight, np.float32))


def _frame_inputs(frame):
    images = detector.prepare_inputs(frame.color, frame.depth, "rgbd", 1.0)
    return jax.device_get(detector.predict_outputs(_limb_detector()[0], images))


def test_pipeline_passes_the_limb_fields_to_3dps_when_both_models_have_the_term():
    frame = T.tiny_frames(1)[0]
    out = _frame_inputs(frame)
    assert out["limb_fields"].shape[:3] == (3, detector.NUM_LIMBS, 2)
    assert np.abs(out["limb_fields"]).max() > 0
    params = _params(5.0)
    pl = T.tiny_pipeline()
    pl = pipeline.Pipeline(
        pl.config, detector=_limb_detector(), pictorial_params=params, forest=pl.forest
    )
    assert pl.uses_limb_fields
    rec = pl.run([frame], prior=False, refine=False)[0]
    cfg = pl.pictorial_config
    with_term = pictorial.detect_views(
        params, out["scores"], frame.depth, frame.rig, config=cfg, limb_fields=out["limb_fields"]
    )
    without = pictorial.detect_views(params, out["scores"], frame.depth, frame.rig, config=cfg)
    uv = lambda sk: [np.asarray(sk.uv[v])[np.asarray(sk.valid[v])] for v in range(3)]
    got = [
        np.reshape(d["keypoints"], (-1, 3))[:, :2]
        for d in sorted(rec["detections2d"], key=lambda d: (d["view"], -d["score"]))
    ]
    want = [u for views in uv(with_term) for u in views]
    assert len(got) == len(want) > 0
    # each detection is one of the skeletons decoded with the term (order within a view may
    # differ between equal scores; the set is what matters)
    for g in got:
        assert any(np.allclose(g, w, atol=1e-3) for w in want)
    # the term changes what is decoded for these weights, so the check above can fail
    assert any(
        a.shape != b.shape or not np.allclose(a, b) for a, b in zip(uv(with_term), uv(without))
    )


def test_pipeline_leaves_the_fields_out_without_limb_weights_or_head():
    base = T.tiny_pipeline()
    off = pipeline.Pipeline(
        base.config, detector=_limb_detector(), pictorial_params=_params(0.0), forest=base.forest
    )
    assert off.detector_has_limbs and not off.uses_limb_fields
    assert off.skipped["limb term"] == "the pictorial parameters have no limb weights"
    assert not base.detector_has_limbs and not base.uses_limb_fields
    assert base.skipped["limb term"] == "the detector has no limb head"


def test_adapt_views_carry_the_fields_and_dropping_them_equals_zero_weights():
    frames = T.tiny_frames(2)

    class Dataset(list):
        pass

    model, _ = _limb_detector()
    views = adapt.collect_views(Dataset(frames), model, "rgbd", 1.0)
    assert adapt.has_limb_fields(views)
    f = views[0].train.limb_fields
    assert f.shape == (detector.NUM_LIMBS, 2) + views[0].train.scores.shape[1:]
    dropped = adapt.without_limb_fields(views)
    assert not adapt.has_limb_fields(dropped) and adapt.has_limb_fields(views)
    with pytest.raises(ValueError, match="limb fields on 1 of 2"):
        adapt.has_limb_fields([views[0], dropped[1]])
    on = _params(5.0)
    cfg = dataclasses.replace(on.config, threshold=adapt.ALL_SKELETONS)
    res_on, _ = adapt.run_views(on, views, cfg)
    res_dropped, _ = adapt.run_views(on, dropped, cfg)
    res_zero, _ = adapt.run_views(_params(0.0), views, cfg)
    key = lambda rs: sorted((r["image_id"], round(r["score"], 4)) for r in rs)
    assert key(res_dropped) == key(res_zero)
    assert key(res_on) != key(res_dropped)


def test_benchmark_times_the_pipeline_with_and_without_the_limb_term():
    from benchmarks.bench_pipeline import _limb_term_comparison

    base = T.tiny_pipeline()
    frames = T.tiny_frames(1)
    assert _limb_term_comparison(base, frames, False) is None  # no limb head: nothing to time
    on = pipeline.Pipeline(
        base.config, detector=_limb_detector(), pictorial_params=_params(5.0), forest=base.forest
    )
    on.run(frames, prior=False)
    r = _limb_term_comparison(on, frames, False, repeats=1)
    assert r["frames_per_s_on"] > 0 and r["frames_per_s_off"] > 0
    assert r["on_over_off_time"] == pytest.approx(r["frames_per_s_off"] / r["frames_per_s_on"])


def test_truth_limb_fields_are_the_training_targets_of_the_views_people():
    from mvpose_jax.pictorial import toy
    from mvpose_jax.skeleton import NUM_JOINTS

    train, uv = toy.one_person_view((30, 40), fields=False)
    view = adapt.ViewData(1, 0, 0, train)
    (got,) = adapt.with_truth_limb_fields([view], 1.0, 8.0)
    want = toy.limb_fields([uv], (30, 40), width_px=8.0)
    assert got.train.limb_fields.shape == (detector.NUM_LIMBS, 2, 30, 40)
    np.testing.assert_array_equal(got.train.limb_fields, want)
    assert np.abs(want).sum() > 0 and view.train.limb_fields is None  # input views unchanged
    # the annotations are in image pixels, the cells in network-input pixels
    (half,) = adapt.with_truth_limb_fields([view], 0.5, 4.0)
    np.testing.assert_array_equal(
        half.train.limb_fields, toy.limb_fields([uv * 0.5], (30, 40), width_px=4.0)
    )
    nobody = dataclasses.replace(train, keypoints=np.zeros((0, NUM_JOINTS, 3)))
    empty = adapt.ViewData(2, 0, 0, nobody)
    (none,) = adapt.with_truth_limb_fields([empty], 1.0, 8.0)
    assert none.train.limb_fields.shape == (detector.NUM_LIMBS, 2, 30, 40)
    assert not none.train.limb_fields.any()
    for scale, width in ((0.0, 8.0), (1.0, -1.0)):
        with pytest.raises(ValueError, match="scale and width_px"):
            adapt.with_truth_limb_fields([view], scale, width)
