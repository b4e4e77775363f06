"""The corpus over many rigs: rig sampler, per-rig rooms, splits, shards, resumability."""

from __future__ import annotations

import numpy as np
import pytest

from configs.corpus import get_config
from mvpose_jax.data import shards
from mvpose_jax.data.mvor import load_mvor
from mvpose_jax.data.synthetic import corpus as C


def _cfg():
    cfg = get_config("smoke")
    cfg.image.width, cfg.image.height = 64, 48
    cfg.corpus.frames.update(dict(train=1, fit=1, val=1, test=1))
    cfg.corpus.views.train = (2, 3)
    return cfg


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    out = tmp_path_factory.mktemp("corpus")
    return out, C.render_corpus(out, _cfg(), progress=False)


def test_rig_sampler_respects_ranges():
    cfg = get_config()
    cam = cfg.corpus.camera
    cam.floor_z = cfg.room.floor_z
    for seed in range(20):
        rng = np.random.default_rng(seed)
        nv = 2 + seed % 3
        rig = C.sample_ceiling_rig(rng, cam, nv, (640, 480))
        assert rig.num_views == nv
        centres = np.asarray(rig.cameras.center, np.float64)
        height = centres[:, 2] - cfg.room.floor_z
        assert np.all(height >= cam.height[0] - 1e-3) and np.all(height <= cam.height[1] + 1e-3)
        az = np.arctan2(centres[:, 1], centres[:, 0])
        # every camera looks down, towards the table region
        R = np.asarray(rig.cameras.cam_from_world, np.float64)[:, :3, :3]
        forward = R[:, 2]
        assert np.all(forward[:, 2] < 0)
        to_origin = -centres / np.linalg.norm(centres, axis=1, keepdims=True)
        assert np.all(np.sum(forward * to_origin, 1) > 0.5)
        assert len(az) == nv


def test_rig_sampler_separation_error():
    cfg = get_config()
    cam = cfg.corpus.camera
    cam.min_separation_deg = 170.0
    with pytest.raises(ValueError, match="cannot be 170"):
        C.sample_ceiling_rig(np.random.default_rng(0), cam, 3, (640, 480))


def test_rigs_differ_between_splits_and_are_deterministic():
    cfg = _cfg()
    seen = []
    for split in C.SPLITS:
        rig, rcfg, room = C.draw_rig(cfg, split, 0)
        again, _, room2 = C.draw_rig(cfg, split, 0)
        np.testing.assert_array_equal(
            np.asarray(rig.cameras.cam_from_world), np.asarray(again.cameras.cam_from_world)
        )
        np.testing.assert_array_equal(room.lo, room2.lo)
        seen.append(np.asarray(rig.cameras.center))
        # the room encloses the cameras
        c = np.asarray(rig.cameras.center)
        assert np.all(c > room.lo) and np.all(c < room.hi)
        assert rcfg.room.size_x[0] == rcfg.room.size_x[1]
    for i in range(len(seen)):
        for j in range(i + 1, len(seen)):
            assert seen[i].shape != seen[j].shape or not np.allclose(seen[i], seen[j])


def test_corpus_layout_and_shards(corpus):
    out, path = corpus
    m = shards.read_manifest(path)
    assert len(m["shards"]) == 2 and {s["split"] for s in m["shards"]} == {"train"}
    data = shards.load_split_shards(m, "train")
    assert data.scale == 0.5
    assert data.color.shape[1:] == (24, 32, 3) and data.depth.shape[1:] == (24, 32)
    assert data.keypoints.shape[1:] == (8, 10, 3)
    assert len(data) == sum(s["views"] for s in m["shards"])
    assert set(np.unique(data.rigs)) == {0, 1}
    kp = data.keypoints
    inside = kp[..., 2] > 0
    assert np.all(kp[inside][:, 0] <= 32) and np.all(kp[inside][:, 1] <= 24)
    for split in ("fit", "val", "test"):
        ann, root = shards.dataset_paths(m, split)
        ds = load_mvor(ann, root=root)
        assert len(ds) == 1
        frame = ds[0]
        assert frame.color.shape[1:] == (48, 64, 3) and frame.num_views == 3


def test_corpus_is_resumable(corpus):
    out, path = corpus
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    C.render_corpus(out, _cfg(), progress=False)
    after = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    changed = [p.name for p in before if after[p] != before[p]]
    assert changed == ["corpus.json"]


def test_damaged_shard_is_rerendered(corpus, tmp_path):
    out, path = corpus
    shard = out / "train" / "rig_0001.npz"
    good = shard.read_bytes()
    shard.write_bytes(good[: len(good) // 2])
    try:
        C.render_corpus(out, _cfg(), progress=False)
        assert shard.read_bytes() == good
    finally:
        shard.write_bytes(good)


def test_corpus_config_errors(tmp_path):
    cfg = _cfg()
    cfg.corpus.rigs.test = 0
    with pytest.raises(ValueError, match="held-out"):
        C.render_corpus(tmp_path, cfg, progress=False)
    cfg = _cfg()
    cfg.corpus.rigs.val = 10
    with pytest.raises(ValueError, match="at most 9"):
        C.render_corpus(tmp_path, cfg, progress=False)
