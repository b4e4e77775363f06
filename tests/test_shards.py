"""View shards and corpus manifests: round trip and refusal of damaged or foreign files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mvpose_jax.data import shards


def _arrays(n=3, h=6, w=8, p=2, rig=0, seed=0):
    rng = np.random.default_rng(seed)
    return {
        "color": rng.integers(0, 255, (n, h, w, 3), dtype=np.uint8),
        "depth": rng.integers(0, 6000, (n, h, w), dtype=np.uint16),
        "keypoints": rng.uniform(0, 5, (n, p, 10, 3)).astype(np.float32),
        "image_ids": np.arange(n, dtype=np.int64) + 10**10,
        "rigs": np.full(n, rig, np.int32),
    }


def test_round_trip(tmp_path):
    a = _arrays()
    size = shards.write_shard(tmp_path / "s.npz", a, scale=0.5, split="train", rig=0)
    sh = shards.read_shard(tmp_path / "s.npz", expected_bytes=size)
    assert sh.scale == 0.5 and len(sh) == 3
    for k, v in a.items():
        np.testing.assert_array_equal(getattr(sh, k), v)


def test_truncated_and_resized_shards_are_refused(tmp_path):
    path = tmp_path / "s.npz"
    size = shards.write_shard(path, _arrays(), scale=0.5, split="train", rig=0)
    with pytest.raises(ValueError, match="manifest lists"):
        shards.read_shard(path, expected_bytes=size + 1)
    path.write_bytes(path.read_bytes()[: size // 2])
    with pytest.raises(ValueError, match=r"s\.npz: damaged or truncated"):
        shards.read_shard(path)
    with pytest.raises(ValueError, match="no such file"):
        shards.read_shard(tmp_path / "missing.npz")


def test_other_format_or_version_is_refused(tmp_path, monkeypatch):
    np.savez(tmp_path / "plain.npz", color=np.zeros(3))
    with pytest.raises(ValueError, match="no 'meta' member"):
        shards.read_shard(tmp_path / "plain.npz")
    monkeypatch.setattr(shards, "SHARD_VERSION", 99)
    shards.write_shard(tmp_path / "v99.npz", _arrays(), scale=0.5, split="train", rig=0)
    monkeypatch.setattr(shards, "SHARD_VERSION", 1)
    with pytest.raises(ValueError, match="format version 99"):
        shards.read_shard(tmp_path / "v99.npz")


def test_bad_arrays_are_refused(tmp_path):
    a = _arrays()
    a["depth"] = a["depth"].astype(np.float32)
    with pytest.raises(ValueError, match="depth must be 3-D uint16"):
        shards.write_shard(tmp_path / "s.npz", a, scale=0.5, split="train", rig=0)
    a = _arrays()
    a["keypoints"] = a["keypoints"][:, :, :9]
    with pytest.raises(ValueError, match="keypoints must be"):
        shards.write_shard(tmp_path / "s.npz", a, scale=0.5, split="train", rig=0)


def test_manifest_and_split_loading(tmp_path):
    entries = []
    for r in range(2):
        size = shards.write_shard(
            tmp_path / f"train/r{r}.npz", _arrays(rig=r, seed=r), scale=0.5, split="train", rig=r
        )
        entries.append(
            {"file": f"train/r{r}.npz", "split": "train", "rig": r, "views": 3, "bytes": size}
        )
    shards.write_manifest(tmp_path / "corpus.json", {"splits": {}, "shards": entries})
    m = shards.read_manifest(tmp_path)
    data = shards.load_split_shards(m, "train")
    assert len(data) == 6 and list(data.rigs) == [0, 0, 0, 1, 1, 1]
    with pytest.raises(ValueError, match="no shards of split 'val'"):
        shards.load_split_shards(m, "val")


def test_manifest_errors(tmp_path):
    with pytest.raises(ValueError, match="no such file"):
        shards.read_manifest(tmp_path / "corpus.json")
    (tmp_path / "corpus.json").write_text("{")
    with pytest.raises(ValueError, match="not valid JSON"):
        shards.read_manifest(tmp_path / "corpus.json")
    (tmp_path / "corpus.json").write_text(json.dumps({"format": "x"}))
    with pytest.raises(ValueError, match="format 'x'"):
        shards.read_manifest(tmp_path / "corpus.json")
    (tmp_path / "corpus.json").write_text(
        json.dumps({"format": shards.MANIFEST_FORMAT, "version": 7})
    )
    with pytest.raises(ValueError, match="version 7"):
        shards.read_manifest(tmp_path / "corpus.json")
    shards.write_manifest(tmp_path / "corpus.json", {"shards": []})
    with pytest.raises(ValueError, match="missing 'splits'"):
        shards.read_manifest(tmp_path / "corpus.json")


def test_concatenate_checks_shapes():
    a = shards.ViewShard(**_arrays(), scale=0.5)
    b = shards.ViewShard(**_arrays(h=7), scale=0.5)
    with pytest.raises(ValueError, match="differ"):
        shards.concatenate([a, b])
