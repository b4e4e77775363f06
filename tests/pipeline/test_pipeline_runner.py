"""The batch runner (durable JSONL, resume), frame checking, exports and dataset errors."""

import json
import pathlib

import numpy as np
import pytest

from mvpose_jax import geometry, pipeline
from mvpose_jax.data.types import MultiViewFrame
from mvpose_jax.skeleton import NUM_JOINTS


def _record(fid):
    """A deterministic per-frame result in the pipeline's format."""
    rng = np.random.default_rng(abs(hash(fid)) % (2**32))
    n = int(rng.integers(0, 3))
    skeletons = []
    for _ in range(n):
        k = rng.normal(0, 500, (NUM_JOINTS, 3)).round(3)
        skeletons.append(
            {
                "keypoints3D": k.ravel().tolist(),
                "keypoints3D_room": k.ravel().tolist(),
                "initial3D": k.ravel().tolist(),
                "initial3D_room": k.ravel().tolist(),
                "valid": [True] * NUM_JOINTS,
                "score": float(rng.random()),
                "support": int(rng.integers(1, 4)),
                "views": [0],
                "energy": 1.0,
            }
        )
    image_ids = [int(x) for x in fid.split("_")]
    dets = [
        {
            "view": 0,
            "image_id": image_ids[0],
            "keypoints": [1.0] * 30,
            "score": 0.5,
            "prior": None,
            "kept": True,
        }
    ]
    return {
        "frame_id": fid,
        "image_ids": image_ids,
        "views": [0, 1, 2],
        "missing_views": [],
        "day": 1,
        "stages": ["detector"],
        "skeletons": skeletons,
        "detections2d": dets,
    }


FRAMES = [f"{10010000000 + i}_{10020000000 + i}_{10030000000 + i}" for i in range(11)]


class Counter:
    def __init__(self, fail_at=None):
        self.calls = []
        self.fail_at = fail_at

    def __call__(self, frames):
        out = []
        for f in frames:
            if f == self.fail_at:
                raise KeyboardInterrupt("simulated kill")
            self.calls.append(f)
            out.append(_record(f))
        return out


@pytest.mark.parametrize("batch_size,fail_index", [(1, 4), (3, 7), (4, 1)])
def test_interrupted_run_resumes_without_redoing_or_losing(tmp_path, batch_size, fail_index):
    full = tmp_path / "full.jsonl"
    pipeline.run_batch(Counter(), FRAMES, lambda f: f, full, batch_size=batch_size, progress=False)
    part = tmp_path / "part.jsonl"
    first = Counter(fail_at=FRAMES[fail_index])
    with pytest.raises(KeyboardInterrupt):
        pipeline.run_batch(first, FRAMES, lambda f: f, part, batch_size=batch_size, progress=False)
    done_before = len(pipeline.read_results(part)[0])
    # Whole batches before the failing one are on disk.
    assert done_before == (fail_index // batch_size) * batch_size
    second = Counter()
    summary = pipeline.run_batch(
        second, FRAMES, lambda f: f, part, batch_size=batch_size, progress=False
    )
    assert summary.frames_done_before == done_before
    assert summary.frames_run == len(FRAMES) - done_before
    assert set(second.calls).isdisjoint(
        pipeline.read_results(part)[0][i]["frame_id"] for i in range(done_before)
    )
    assert pipeline.read_results(part)[0] == pipeline.read_results(full)[0]
    assert part.read_bytes() == full.read_bytes()


def test_torn_last_line_is_cut_and_redone(tmp_path):
    path = tmp_path / "r.jsonl"
    pipeline.run_batch(Counter(), FRAMES[:3], lambda f: f, path, progress=False)
    good = path.read_bytes()
    torn = json.dumps(_record(FRAMES[3]))[:-10].encode()
    path.write_bytes(good + torn)
    recs, n = pipeline.read_results(path)
    assert len(recs) == 3 and n == len(good)
    c = Counter()
    pipeline.run_batch(c, FRAMES[:5], lambda f: f, path, progress=False)
    assert c.calls == FRAMES[3:5]
    recs, n = pipeline.read_results(path)
    assert [r["frame_id"] for r in recs] == FRAMES[:5] and n == path.stat().st_size


def test_max_frames_and_load_errors(tmp_path):
    path = tmp_path / "r.jsonl"
    s = pipeline.run_batch(Counter(), FRAMES, lambda f: f, path, max_frames=2, progress=False)
    assert s.frames_run == 2

    def load(fid):
        if fid == FRAMES[4]:
            raise FileNotFoundError("no such image")
        return fid

    s = pipeline.run_batch(
        Counter(), FRAMES, load, path, progress=False, batch_size=2, on_error="record"
    )
    recs = pipeline.read_results(path)[0]
    assert len(recs) == len(FRAMES)
    bad = [r for r in recs if "error" in r]
    assert [r["frame_id"] for r in bad] == [FRAMES[4]] and "no such image" in bad[0]["error"]
    assert s.errors and s.errors[0][0] == FRAMES[4]
    with pytest.raises(FileNotFoundError):
        pipeline.run_batch(Counter(), FRAMES, load, tmp_path / "x.jsonl", progress=False)
    with pytest.raises(ValueError, match="not unique"):
        pipeline.run_batch(Counter(), FRAMES[:2] * 2, load, tmp_path / "y.jsonl")
    with pytest.raises(ValueError, match="batch_size"):
        pipeline.run_batch(Counter(), FRAMES, load, tmp_path / "y.jsonl", batch_size=0)


def _failing_load(bad):
    def load(fid):
        if fid in bad:
            raise ValueError(f"cannot decode colour image of {fid}")
        return fid

    return load


def test_a_run_where_every_frame_failed_raises_the_first_error(tmp_path):
    path = tmp_path / "r.jsonl"
    with pytest.raises(pipeline.FramesFailedError) as info:
        pipeline.run_batch(
            Counter(), FRAMES, _failing_load(set(FRAMES)), path, progress=False, on_error="record"
        )
    msg = str(info.value)
    assert f"{len(FRAMES)} of {len(FRAMES)} frames failed" in msg
    assert f"cannot decode colour image of {FRAMES[0]}" in msg and str(path) in msg
    s = info.value.summary
    assert s.frames_failed == len(FRAMES) and s.first_error[0] == FRAMES[0]
    # Every error is on disk; a run of the first frames only says the others did not run.
    assert len(pipeline.read_results(path)[0]) == len(FRAMES)
    with pytest.raises(pipeline.FramesFailedError, match="2 of 11 frames failed and 9 were not"):
        pipeline.run_batch(
            Counter(),
            FRAMES,
            _failing_load(set(FRAMES)),
            tmp_path / "b.jsonl",
            progress=False,
            on_error="record",
            max_frames=2,
        )


def test_a_run_where_some_frames_failed_counts_them(tmp_path):
    path = tmp_path / "r.jsonl"
    bad = {FRAMES[3], FRAMES[7]}
    s = pipeline.run_batch(
        Counter(), FRAMES, _failing_load(bad), path, progress=False, on_error="record"
    )
    assert s.frames_failed == 2 and s.first_error[0] == FRAMES[3]
    note = s.failure_note()
    assert note.startswith(f"2 of {len(FRAMES)} frames failed") and str(path) in note
    assert f"cannot decode colour image of {FRAMES[3]}" in note
    ok = pipeline.run_batch(
        Counter(), FRAMES[:2], lambda f: f, tmp_path / "ok.jsonl", progress=False
    )
    assert ok.frames_failed == 0 and ok.failure_note() == ""


def test_failed_frames_are_retried_on_resume_and_their_results_replace_the_errors(tmp_path):
    path = tmp_path / pipeline.RESULTS_NAME
    bad = {FRAMES[2]}
    pipeline.run_batch(
        Counter(), FRAMES[:4], _failing_load(bad), path, progress=False, on_error="record"
    )
    again = Counter()
    s = pipeline.run_batch(again, FRAMES[:4], lambda f: f, path, progress=False)
    assert again.calls == [FRAMES[2]] and s.frames_done_before == 3 and s.frames_failed == 0
    raw = pipeline.read_results(path)[0]
    assert [r["frame_id"] for r in raw].count(FRAMES[2]) == 2  # the error line stays
    recs = pipeline.collect_results(tmp_path)
    assert [r["frame_id"] for r in recs] == FRAMES[:4] and not any("error" in r for r in recs)
    # Read back in any order, a frame's result wins over its error line.
    err = {"frame_id": FRAMES[0], "error": "x"}
    assert pipeline.latest_records([_record(FRAMES[0]), err]) == [_record(FRAMES[0])]
    assert pipeline.latest_records([err, err | {"error": "y"}]) == [err | {"error": "y"}]


def test_export_predictions_formats(tmp_path):
    recs = [_record(f) for f in FRAMES[:6]] + [{"frame_id": "1_2_3", "error": "x"}]
    paths = pipeline.export_predictions(recs, tmp_path)
    pred = json.loads(pathlib.Path(paths["predictions3d"]).read_text())
    n = sum(len(r.get("skeletons", [])) for r in recs)
    assert len(pred) == n
    for p in pred:
        assert set(p) >= {"image_ids", "keypoints3D", "score", "support"}
        assert len(p["keypoints3D"]) == 3 * NUM_JOINTS
    dets = json.loads(pathlib.Path(paths["detections2d"]).read_text())
    assert len(dets) == 6 and all(len(d["keypoints"]) == 30 for d in dets)
    room = json.loads(pathlib.Path(paths["skeletons_room"]).read_text())
    assert [r["frame_id"] for r in room] == sorted(FRAMES[:6])


def _rig(nv=3, w=32, h=24):
    cams = [
        geometry.make_camera(
            (30.0, 30.0),
            (15.5, 11.5),
            geometry.look_at((2000.0 * np.cos(v), 2000.0 * np.sin(v), 2000), (0, 0, 1000)),
            width=w,
            height=h,
        )
        for v in range(nv)
    ]
    return geometry.make_rig(cams)


def _frame(nv=3, w=32, h=24):
    rng = np.random.default_rng(0)
    color = rng.integers(0, 255, (nv, h, w, 3), dtype=np.uint8)
    depth = rng.integers(0, 5000, (nv, h, w)).astype(np.uint16)
    return MultiViewFrame(
        frame_id="1_2_3"[: 2 * nv - 1],
        image_ids=tuple(range(1, nv + 1)),
        day=1,
        rig=_rig(nv, w, h),
        color=color,
        depth=depth,
    )


def test_check_frame_drops_missing_views_and_rejects_bad_sizes():
    f = _frame()
    fi = pipeline.check_frame(f)
    assert fi.views == (0, 1, 2) and fi.missing_views == () and fi.color.shape == (3, 24, 32, 3)
    colors = [f.color[0], None, f.color[2]]
    fi = pipeline.check_frame(f, color=colors)
    assert fi.views == (0, 2) and fi.missing_views == (1,) and fi.image_ids == (1, 3)
    assert fi.rig.num_views == 2
    np.testing.assert_array_equal(
        np.asarray(fi.rig.cameras.cam_from_world[1]), np.asarray(f.rig.cameras.cam_from_world[2])
    )
    with pytest.raises(ValueError, match="no view has both"):
        pipeline.check_frame(f, color=[None, None, None])
    small = [f.color[0], f.color[1][:20, :30], f.color[2]]
    smalld = [f.depth[0], f.depth[1][:20, :30], f.depth[2]]
    with pytest.raises(ValueError, match="different image sizes.*view 1: 20x30"):
        pipeline.check_frame(f, color=small, depth=smalld)
    with pytest.raises(ValueError, match="color .* and depth .* sizes differ"):
        pipeline.check_frame(f, color=small)
    with pytest.raises(ValueError, match="uint16"):
        pipeline.check_frame(f, depth=f.depth.astype(np.float32))
    with pytest.raises(ValueError, match="color has 2 views, the rig 3"):
        pipeline.check_frame(f, color=f.color[:2])
    with pytest.raises(ValueError, match="but the rig's cameras are 24x32"):
        pipeline.check_frame(
            f, color=np.zeros((3, 12, 16, 3), np.uint8), depth=np.zeros((3, 12, 16), np.uint16)
        )


def test_sub_rig_and_errors():
    rig = _rig()
    sub = pipeline.sub_rig(rig, [2])
    assert sub.num_views == 1
    with pytest.raises(ValueError, match="outside the rig"):
        pipeline.sub_rig(rig, [3])
    with pytest.raises(ValueError, match="no views"):
        pipeline.sub_rig(rig, [])


def test_open_dataset_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="annotation file not found"):
        pipeline.open_dataset(str(tmp_path / "nope.json"))
    with pytest.raises(ValueError, match="no annotation file"):
        pipeline.open_dataset("")
    from mvpose_jax.data.mvor import MVORWriter

    with MVORWriter(tmp_path / "empty") as w:
        pass
    ann = tmp_path / "empty" / "annotations" / "mvor.json"
    assert ann.exists() and len(w) == 0
    with pytest.raises(ValueError, match="no frames"):
        pipeline.open_dataset(str(ann))
    with pytest.raises(FileNotFoundError, match="image root not found"):
        pipeline.open_dataset(str(ann), root=str(tmp_path / "missing_root"))


def test_load_frame_drops_a_view_whose_png_is_missing(tmp_path):
    from mvpose_jax.data.mvor import MVORWriter, image_id_of

    f = _frame()
    ids = tuple(image_id_of(1, v + 1, 5) for v in range(3))
    frame = MultiViewFrame(
        frame_id="_".join(map(str, ids)),
        image_ids=ids,
        day=1,
        rig=f.rig,
        color=f.color,
        depth=f.depth,
        persons2d=[[], [], []],
        persons3d=[],
    )
    with MVORWriter(tmp_path / "ds") as w:
        w.add(frame)
    ds = pipeline.open_dataset(str(tmp_path / "ds" / "annotations" / "mvor.json"))
    fi = pipeline.load_frame(ds, frame.frame_id)
    assert fi.views == (0, 1, 2)
    np.testing.assert_array_equal(fi.depth, f.depth)
    ds.color_path(ids[1]).unlink()
    fi = pipeline.load_frame(ds, frame.frame_id)
    assert fi.views == (0, 2) and fi.missing_views == (1,)
    for v in (0, 2):
        ds.depth_path(ids[v]).unlink()
    with pytest.raises(ValueError, match="no view has both"):
        pipeline.load_frame(ds, frame.frame_id)


def test_bench_driver_reports_failures_without_stopping(tmp_path, monkeypatch, capsys):
    from benchmarks import run_all

    pkg = tmp_path / "fakebench"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "bench_a.py").write_text(
        "import json\ndef main(out_dir):\n    (out_dir / 'a.json').write_text(json.dumps(1))\n"
    )
    (pkg / "bench_b.py").write_text("def main(out_dir):\n    raise RuntimeError('boom')\n")
    (pkg / "bench_c.py").write_text("x = 1\n")
    (pkg / "bench_d.py").write_text(
        "import json\ndef main(out_dir):\n    (out_dir / 'd.json').write_text('{}')\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    out = tmp_path / "out"
    recs = run_all.run_all(out, package="fakebench", bench_dir=pkg)
    status = {r["name"]: r["status"] for r in recs}
    assert status == {"a": "ok", "b": "failed", "c": "failed", "d": "ok"}
    errors = {r["name"]: r.get("error", "") for r in recs}
    assert "RuntimeError: boom" in errors["b"] and "no callable main" in errors["c"]
    assert recs[0]["json"].endswith("a.json") and (out / "d.json").exists()
    run_all.print_summary(recs)
    text = capsys.readouterr().out
    assert "2/4 benchmarks ran; failed: b, c" in text
    with pytest.raises(ValueError, match="unknown benchmark"):
        run_all.run_all(out, only=["zzz"], package="fakebench", bench_dir=pkg)
    assert [
        r["name"] for r in run_all.run_all(out, only=["a"], package="fakebench", bench_dir=pkg)
    ] == ["a"]
    assert set(run_all.discover()) >= {"bench_pipeline"}


def test_pictorial_overrides_reach_the_single_view_config():
    from configs.pipeline import get_config
    from mvpose_jax.pipeline import Pipeline

    assert Pipeline(get_config()).pictorial_config.decoding == "exclusive"  # the shipped one
    cfg = get_config()
    cfg.pictorial.decoding = "nms"
    assert Pipeline(cfg).pictorial_config.decoding == "nms"
    cfg.pictorial.decoding = "greedy"
    with pytest.raises(ValueError, match="decoding"):
        Pipeline(cfg)
