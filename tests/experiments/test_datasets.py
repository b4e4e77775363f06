"""``experiments.datasets.load_dataset``: the image root is checked for experiments that read
images (naming the guessed root when none was given) and skipped for those that read the
ground truth only."""

import pathlib
import shutil
import sys

import ml_collections
import pytest

from experiments import datasets

REPO = pathlib.Path(__file__).resolve().parents[2]


def _data_cfg(ann, root=""):
    return ml_collections.ConfigDict({"annotations": str(ann), "root": str(root), "days": ()})


def test_load_dataset_checks_the_image_root_only_when_images_are_read(tmp_path):
    sys.path.insert(0, str(REPO / "tests" / "pipeline"))
    try:
        from test_pipeline_e2e import _write_dataset, tiny_frames
    finally:
        sys.path.pop(0)
    frames = tiny_frames(2, seed=5)
    ann = _write_dataset(tmp_path / "ds", frames)
    assert len(datasets.load_dataset(_data_cfg(ann))) == 2
    shutil.rmtree(tmp_path / "ds" / "day1")  # annotations without their images
    with pytest.raises(ValueError, match="data.root is not set.*set data.root"):
        datasets.load_dataset(_data_cfg(ann))
    with pytest.raises(ValueError, match="day1") as info:
        datasets.load_dataset(_data_cfg(ann, tmp_path / "ds"))
    assert "data.root is not set" not in str(info.value)
    ds = datasets.load_dataset(_data_cfg(ann), images=False)
    assert ds.frame_ids == [f.frame_id for f in frames]
    assert [len(ds.persons3d(f.frame_id)) for f in frames] == [1, 1]
