"""The pipeline end to end on tiny frames: every stage runs, results are well-formed, the
evaluation CLI reads the predictions, and a resumed dataset run equals an uninterrupted one.

The models here are tiny and untrained (a one-block ResNet of width 8, neutral pictorial
parameters, a 4-tree forest on random features): these tests check the composition, not
accuracy. Accuracy of the shipped models is measured by ``make demo``.
"""

import json
import pathlib

import jax
import ml_collections
import numpy as np
import pytest

from configs.loader import load_config
from experiments.figures import make_figures
from mvpose_jax import geometry, pipeline
from mvpose_jax.data.types import MultiViewFrame, Person2D, Person3D
from mvpose_jax.skeleton import NUM_JOINTS

REPO = pathlib.Path(__file__).resolve().parents[2]
W, H = 80, 64


def tiny_rig(num_views=3):
    cams = [
        geometry.make_camera(
            (70.0, 70.0),
            (39.5, 31.5),
            geometry.look_at((3000 * np.cos(a), 3000 * np.sin(a), 2400), (0, 0, 1000)),
            width=W,
            height=H,
        )
        for a in np.linspace(0.3, 0.3 + 2 * np.pi, num_views, endpoint=False)
    ]
    return geometry.make_rig(cams)


def tiny_frames(n, num_views=3, seed=0, day=1):
    frames = []
    for i in range(n):
        r = np.random.default_rng(seed + i)
        ids = tuple(day * 10**10 + (v + 1) * 10**7 + i for v in range(num_views))
        rig = tiny_rig(num_views)
        fid = "_".join(map(str, ids))
        room = r.normal(0, 150, (NUM_JOINTS, 3)) + [0, 0, 1000]
        ref = np.asarray(geometry.world_to_ref(rig, room.astype(np.float32)), np.float64)
        gt = Person3D(frame_id=fid, person_id=0, keypoints=ref, visibility=np.full(NUM_JOINTS, 2))
        persons2d = []
        for v in range(num_views):
            uv, _ = geometry.project(rig.camera(v), room.astype(np.float32))
            uv = np.asarray(uv, np.float64)
            lo, hi = uv.min(0), uv.max(0)
            persons2d.append(
                [
                    Person2D(
                        image_id=ids[v],
                        person_id=0,
                        role="clinician",
                        keypoints=np.concatenate([uv, np.full((NUM_JOINTS, 1), 2.0)], 1),
                        bbox=[*lo, *(hi - lo)],
                    )
                ]
            )
        frames.append(
            MultiViewFrame(
                frame_id=fid,
                image_ids=ids,
                day=day,
                rig=rig,
                color=r.integers(0, 255, (num_views, H, W, 3), dtype=np.uint8),
                depth=(2500 + r.integers(0, 500, (num_views, H, W))).astype(np.uint16),
                persons2d=persons2d,
                persons3d=[gt],
            )
        )
    return frames


def tiny_detector(det_cfg, seed=0):
    """The detector of ``det_cfg`` with NumPy-drawn weights (He-normal kernels, identity
    batch norm, head bias from the config), in eval mode.

    Drawing the weights on the host avoids compiling one XLA random-number program per
    layer, which dominates a test's run time on a loaded 2-core machine.
    """
    from flax import nnx

    from mvpose_jax import detector

    abstract = nnx.eval_shape(lambda: detector.create_detector(det_cfg))
    graph, state = nnx.split(abstract)
    rng = np.random.default_rng(seed)
    bias = float(det_cfg.model.head_bias_init)

    def fill(path, leaf):
        keys = [str(getattr(k, "key", k)) for k in path]
        name = keys[-1]
        shape, dtype = leaf.shape, leaf.dtype
        if name == "kernel":
            fan_in = int(np.prod(shape[:-1]))
            return rng.normal(0.0, np.sqrt(2.0 / fan_in), shape).astype(dtype)
        if name in ("scale", "var"):
            return np.ones(shape, dtype)
        if name == "bias" and keys[0] == "head":
            return np.full(shape, bias, dtype)
        return np.zeros(shape, dtype)

    filled = jax.tree_util.tree_map_with_path(fill, nnx.to_pure_dict(state))
    nnx.replace_by_pure_dict(state, filled)
    model = nnx.merge(graph, state)
    model.eval()
    return model


def tiny_pipeline(mesh=None, **overrides):
    """The shipped pipeline config with tiny untrained models (for tests only)."""
    from mvpose_jax import pictorial
    from mvpose_jax.prior import NUM_FEATURES, AutoContextForest

    cfg = load_config(REPO / "configs" / "pipeline.py", "smoke")
    cfg.pictorial.threshold = -1e9  # decode every root state the NMS leaves
    cfg.prior.threshold = 0.0
    cfg.prior.layer = 0
    for k, v in overrides.items():
        node = cfg
        *head, last = k.split(".")
        for h in head:
            node = node[h]
        node[last] = v
    det_cfg = ml_collections.ConfigDict(
        {
            "model": {"arch": "tiny", "width": 8, "locref": False, "head_bias_init": 1.0},
            "data": {"modality": "rgbd", "scale": 1.0},
            "seed": 0,
        }
    )
    model = tiny_detector(det_cfg)
    ps = pictorial.init_params(
        pictorial.PSConfig(
            num_candidates=6, max_people=3, num_roots=6, search_size=5, median_size=3
        ),
        trained=True,
    )
    rng = np.random.default_rng(0)
    forest = AutoContextForest(
        n_layers=2, n_estimators=4, max_depth=3, seed=0, flip_augment=False, n_folds=2
    )
    forest.fit(rng.normal(size=(40, NUM_FEATURES)), rng.random(40) > 0.5)
    return pipeline.Pipeline(
        cfg, detector=(model, det_cfg), pictorial_params=ps, forest=forest, mesh=mesh
    )


@pytest.fixture(scope="module")
def tiny():
    return tiny_pipeline()


def test_frame_results_are_well_formed(tiny):
    frames = tiny_frames(2)
    res = tiny.run(frames)
    assert [r["frame_id"] for r in res] == [f.frame_id for f in frames]
    total = 0
    for f, r in zip(frames, res):
        assert r["stages"][:2] == ["detector", "pictorial"] and "fuse" in r["stages"]
        assert r["missing_views"] == [] and r["views"] == [0, 1, 2]
        dets = r["detections2d"]
        assert {d["image_id"] for d in dets} <= set(f.image_ids)
        for d in dets:
            kp = np.asarray(d["keypoints"]).reshape(NUM_JOINTS, 3)
            assert np.all((kp[:, 2] >= 0) & (kp[:, 2] <= 1))
            assert d["prior"] is not None and 0 <= d["prior"] <= 1
        kept = sum(d["kept"] for d in dets)
        # Fusion never creates support out of nothing: supports sum to the kept detections.
        assert sum(s["support"] for s in r["skeletons"]) == kept
        for s in r["skeletons"]:
            room = np.asarray(s["keypoints3D_room"]).reshape(NUM_JOINTS, 3)
            ref = np.asarray(s["keypoints3D"]).reshape(NUM_JOINTS, 3)
            valid = np.asarray(s["valid"])
            back = np.asarray(geometry.ref_to_world(f.rig, ref.astype(np.float32)))
            np.testing.assert_allclose(back[valid], room[valid], atol=0.05)
            assert s["support"] == len(s["views"]) and set(s["views"]) <= {0, 1, 2}
        total += len(r["skeletons"])
    assert total > 0, "the tiny setting is meant to produce skeletons"
    # Same frames again: same results (no state leaks between calls).
    assert tiny.run(frames) == res


def test_missing_view_runs_with_present_views(tiny):
    (f,) = tiny_frames(1, seed=5)
    color = [f.color[0], None, f.color[2]]
    fi = pipeline.check_frame(f, color=color)
    (r,) = tiny.run([fi])
    assert r["missing_views"] == [1] and r["views"] == [0, 2]
    assert all(d["view"] in (0, 2) for d in r["detections2d"])
    assert all(set(s["views"]) <= {0, 2} for s in r["skeletons"])
    assert r["image_ids"] == [f.image_ids[0], f.image_ids[2]]


def _write_dataset(root, frames):
    from mvpose_jax.data.mvor import MVORWriter

    with MVORWriter(root) as w:
        for f in frames:
            w.add(f)
    return root / "annotations" / "mvor.json"


def test_dataset_run_resumes_and_predictions_are_read_by_the_cli(tiny, tmp_path):
    frames = tiny_frames(3, seed=10)
    ann = _write_dataset(tmp_path / "ds", frames)
    ds = pipeline.open_dataset(str(ann))
    full = tmp_path / "full"
    pipeline.run_dataset(tiny, ds, full, progress=False)
    part = tmp_path / "part"
    s1 = pipeline.run_dataset(tiny, ds, part, progress=False, max_frames=1)
    assert s1.frames_run == 1
    s2 = pipeline.run_dataset(tiny, ds, part, progress=False)
    assert s2.frames_done_before == 1 and s2.frames_run == 2
    assert pipeline.collect_results(part) == pipeline.collect_results(full)
    s3 = pipeline.run_dataset(tiny, ds, part, progress=False)
    assert s3.frames_run == 0
    paths = pipeline.export_predictions(pipeline.collect_results(full), tmp_path / "export")
    pred = json.loads(pathlib.Path(paths["predictions3d"]).read_text())
    assert {p["image_ids"] for p in pred} <= {f.frame_id for f in frames}
    from mvpose_jax import evaluate

    for cmd, key in (
        ("errors3d", "predictions3d"),
        ("errors3d", "predictions3d_initial"),
        ("detect3d", "predictions3d"),
        ("pck2d", "detections2d"),
    ):
        out_json = tmp_path / f"{cmd}_{key}.json"
        args = [
            cmd,
            "--gt",
            str(ann),
            "--dt" if cmd == "pck2d" else "--pred",
            paths[key],
            "--json",
            str(out_json),
        ]
        assert evaluate.main(args) == 0  # the CLI's entry point, in this process
        res = json.loads(out_json.read_text())
        if cmd == "detect3d":
            assert res["num_predictions"] == len(pred) and res["num_gt"] == 3
        if cmd == "pck2d":
            assert res["num_persons"] == 9  # 3 frames x 3 views, one person each


def test_pipeline_config_errors(tmp_path):
    with pytest.raises(ValueError, match="unknown variant"):
        load_config(REPO / "configs" / "pipeline.py", "nope")
    with pytest.raises(FileNotFoundError, match="config file not found"):
        load_config(tmp_path / "none.py")
    with pytest.raises(ValueError, match="part_lengths must have 9"):
        tiny_pipeline(**{"refine.part_lengths": (1.0, 2.0)})
    with pytest.raises(ValueError, match=r"row_sizes must be increasing"):
        tiny_pipeline(**{"refine.row_sizes": (4, 2)})


def test_refine_rows_follow_each_frames_count():
    rows = pipeline.refine_rows({0: 1, 3: 3, 5: 8, 7: 11}, (2, 4, 8))
    assert rows == [(0, 0, 1, 2), (3, 0, 3, 4), (5, 0, 8, 8), (7, 0, 8, 8), (7, 8, 11, 4)]
    assert pipeline.refine_rows({2: 5}, (8,)) == [(2, 0, 5, 8)]


def test_refined_skeletons_do_not_depend_on_the_row_widths(tiny):
    """Narrow rows (one skeleton a program) and the default widths refine alike: each
    skeleton is its own problem, padding only fills the program."""
    frames = tiny_frames(2)
    one = tiny_pipeline(**{"refine.row_sizes": (1,)}).run(frames)
    res = tiny.run(frames)
    assert sum(len(r["skeletons"]) for r in res) > 1
    for a, b in zip(one, res):
        assert len(a["skeletons"]) == len(b["skeletons"])
        for sa, sb in zip(a["skeletons"], b["skeletons"]):
            # the cube search is discrete: equal labels, the same joints to float rounding
            np.testing.assert_allclose(sa["keypoints3D_room"], sb["keypoints3D_room"], atol=1e-3)
            assert sa["energy"] == pytest.approx(sb["energy"], rel=1e-5, abs=1e-6)


def test_prior_training_labels_and_fit(tmp_path):
    frames = tiny_frames(4, seed=30)
    ann = _write_dataset(tmp_path / "ds", frames)
    ds = pipeline.open_dataset(str(ann))
    rng = np.random.default_rng(0)
    records = []
    for f in frames:
        dets = []
        for v in range(3):
            gt = f.persons2d[v][0].keypoints
            for good in (True, False):
                uv = gt[:, :2] + (rng.normal(0, 0.5, (NUM_JOINTS, 2)) if good else 60.0)
                kp = np.concatenate([uv, np.full((NUM_JOINTS, 1), 0.9)], 1)
                dets.append(
                    {
                        "view": v,
                        "image_id": f.image_ids[v],
                        "keypoints": kp.ravel().tolist(),
                        "score": 1.0 if good else 0.2,
                        "keypoints3D_room": rng.normal(0, 500, 30).tolist(),
                        "joint_valid": [True] * NUM_JOINTS,
                    }
                )
        records.append({"frame_id": f.frame_id, "detections2d": dets})
    x, y, groups = pipeline.prior_training_set(records, ds)
    assert x.shape[0] == 24 and y.tolist() == [True, False] * 12
    assert groups.tolist() == sorted(groups.tolist()) and len(set(groups.tolist())) == 4
    cfg = load_config(REPO / "configs" / "pipeline.py", "smoke")
    forest, counts = pipeline.fit_prior(records, ds, cfg.prior.forest)
    assert forest.is_fitted and counts["positive_rate"] == 0.5 and counts["num_frames"] == 4
    p = forest.predict_proba(x[:2], layer=None)
    assert p.shape == (2,)
    for d in (r for rec in records for r in rec["detections2d"]):
        d["keypoints"] = (np.asarray(d["keypoints"]) + 500.0).tolist()
    with pytest.raises(ValueError, match="all negative"):
        pipeline.fit_prior(records, ds, cfg.prior.forest)
    with pytest.raises(ValueError, match="no single-view skeletons"):
        pipeline.prior_training_set([{"frame_id": "x", "detections2d": []}], ds)


def test_evaluate_records_report_and_figures(tiny, tmp_path):
    frames = tiny_frames(2, seed=40)
    ann = _write_dataset(tmp_path / "ds", frames)
    ds = pipeline.open_dataset(str(ann))
    pipeline.run_dataset(tiny, ds, tmp_path / "run", progress=False)
    recs = pipeline.collect_results(tmp_path / "run")
    m = pipeline.evaluate_records(ds, recs, tmp_path / "run")
    assert m["num_frames"] == 2 and m["pck2d"]["num_persons"] == 6
    est, lo, hi = m["pck2d"]["mean_interval"]
    assert lo <= est <= hi and est == pytest.approx(m["pck2d"]["mean"])
    assert "rows" not in m["pck2d"]
    assert m["detect3d"]["num_gt"] == 2
    assert m["stages"][:2] == ["detector", "pictorial"]
    text = pipeline.format_report(m, "tiny")
    assert "Single-view PCK" in text and "3D detection" in text and "95 % bootstrap" in text
    assert ("After multi-view refinement" in text) == ("refine" in m["stages"])
    paths = make_figures(ds, recs, tmp_path / "fig", m, num_frames=1)
    assert paths and all(pathlib.Path(p).stat().st_size > 0 for p in paths)


def test_resume_never_mixes_results_of_other_settings(tiny, tmp_path):
    frames = tiny_frames(2, seed=60)
    ds = pipeline.open_dataset(str(_write_dataset(tmp_path / "ds", frames)))
    out = tmp_path / "run"
    assert pipeline.run_dataset(tiny, ds, out, progress=False).frames_run == 2
    assert pipeline.run_dataset(tiny, ds, out, progress=False).frames_run == 0
    fp = tiny.fingerprint()
    old = tiny.config.fuse.threshold_mm
    try:
        tiny.config.fuse.threshold_mm = old - 50.0
        assert tiny.fingerprint() != fp
        s = pipeline.run_dataset(tiny, ds, out, progress=False)
        assert s.frames_done_before == 0 and s.frames_run == 2
        assert len(list(out.glob("results.stale-*.jsonl.old"))) == 1
    finally:
        tiny.config.fuse.threshold_mm = old
    assert tiny.fingerprint() == fp
    assert tiny.fingerprint(prior=False) != fp


def _break_images(ds, frame_id):
    """Overwrites every colour PNG of a frame with bytes no decoder reads."""
    for iid in ds.image_ids_of(frame_id):
        ds.color_path(iid).write_bytes(b"not a png")


def test_failed_frames_are_counted_and_listed_in_errors_json(tiny, tmp_path):
    frames = tiny_frames(3, seed=70)
    ds = pipeline.open_dataset(str(_write_dataset(tmp_path / "ds", frames)))
    _break_images(ds, frames[1].frame_id)
    out = tmp_path / "run"
    s = pipeline.run_dataset(tiny, ds, out, progress=False)
    assert s.frames_failed == 1 and s.first_error[0] == frames[1].frame_id
    m = pipeline.evaluate_records(ds, pipeline.collect_results(out), out)
    assert m["num_frames"] == 2 and m["num_failed_frames"] == 1
    errors = json.loads(pathlib.Path(m["errors_file"]).read_text())
    assert [e["frame_id"] for e in errors] == [frames[1].frame_id]
    assert "cannot decode colour image" in errors[0]["error"]
    text = pipeline.format_report(m)
    assert f"1 of 3 frames failed: their errors are in {m['errors_file']}" in text
    # The predictions of the frames that ran are scored.
    assert m["pck2d"]["num_persons"] == 9 and m["detect3d"]["num_gt"] == 3


def test_a_dataset_run_where_every_frame_failed_raises(tiny, tmp_path):
    frames = tiny_frames(2, seed=80)
    ds = pipeline.open_dataset(str(_write_dataset(tmp_path / "ds", frames)))
    for f in frames:
        _break_images(ds, f.frame_id)
    with pytest.raises(pipeline.FramesFailedError, match="cannot decode colour image") as info:
        pipeline.run_dataset(tiny, ds, tmp_path / "run", progress=False)
    assert "2 of 2 frames failed" in str(info.value)
    recs = pipeline.collect_results(tmp_path / "run")
    with pytest.raises(pipeline.FramesFailedError, match="all 2 frames failed"):
        pipeline.evaluate_records(ds, recs, tmp_path / "run")


def test_a_recording_without_truth_is_run_and_drawn_without_metrics(tiny, tmp_path):
    frames = tiny_frames(2, seed=90)
    for f in frames:
        f.persons2d = [[] for _ in f.image_ids]
        f.persons3d = []
    ds = pipeline.open_dataset(str(_write_dataset(tmp_path / "ds", frames)))
    assert pipeline.truth_present(ds) == {"2d": False, "3d": False}
    out = tmp_path / "run"
    pipeline.run_dataset(tiny, ds, out, progress=False)
    recs = pipeline.collect_results(out)
    m = pipeline.evaluate_records(ds, recs, out)
    assert m["truth"] == {"2d": False, "3d": False} and m["num_frames"] == 2
    for key in ("pck2d", "errors3d", "errors3d_initial", "detect3d", "detect3d_initial"):
        assert m[key] is None
    pred = json.loads(pathlib.Path(m["files"]["predictions3d"]).read_text())
    assert len(pred) == m["num_skeletons"] > 0
    text = pipeline.format_report(m)
    assert "no 2D keypoint annotations" in text and "no 3D annotations" in text
    paths = make_figures(ds, recs, out, m, num_frames=2)
    names = sorted(pathlib.Path(p).name for p in paths)
    assert len(names) == 4 and names[0].startswith("skeletons3d_")  # views + 3D per frame
    assert all(pathlib.Path(p).stat().st_size > 0 for p in paths)
    # Frames without any skeleton are still drawn.
    empty = [r | {"skeletons": []} for r in recs]
    assert len(make_figures(ds, empty, tmp_path / "empty", m, num_frames=1)) == 2
