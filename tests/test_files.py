"""Atomic JSON writes: the file holds the new data, no temporary file is left, a value that
cannot be serialised leaves the previous file as it was."""

import json
import os

import numpy as np
import pytest

from mvpose_jax.files import write_json_atomic


def test_write_json_atomic_replaces_and_cleans_up(tmp_path):
    path = tmp_path / "sub" / "metrics.json"
    assert write_json_atomic(path, {"a": 1}) == path
    write_json_atomic(path, {"a": np.float32(2.5)}, indent=1, default=float)
    assert json.loads(path.read_text()) == {"a": 2.5}
    assert [p.name for p in path.parent.iterdir()] == ["metrics.json"]


def test_unserialisable_data_keeps_the_old_file(tmp_path):
    path = tmp_path / "m.json"
    write_json_atomic(path, [1, 2])
    with pytest.raises(TypeError):
        write_json_atomic(path, {"x": object()})
    assert json.loads(path.read_text()) == [1, 2]
    assert [p.name for p in tmp_path.iterdir()] == ["m.json"]


def test_fsync_flushes_the_new_file_before_the_rename(tmp_path, monkeypatch):
    path = tmp_path / "m.json"
    synced = []
    real_fsync = os.fsync

    def fsync(fd):
        synced.append(os.path.basename(os.readlink(f"/proc/self/fd/{fd}")))
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    write_json_atomic(path, {"a": 1})
    assert synced == []
    write_json_atomic(path, {"a": 2}, fsync=True)
    assert len(synced) == 1 and synced[0] != "m.json"
    assert json.loads(path.read_text()) == {"a": 2}


def test_write_json_converts_numpy_values(tmp_path):
    from mvpose_jax.files import write_json

    path = write_json(tmp_path / "m.json", {"a": np.float32(0.5), "b": np.arange(3)}, indent=2)
    assert json.loads(path.read_text()) == {"a": 0.5, "b": [0, 1, 2]}
    assert path.read_text().startswith('{\n  "a"')  # the indent asked for
