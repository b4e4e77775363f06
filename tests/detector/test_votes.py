"""detector.votes: finer part maps from the location-refinement offsets."""

import numpy as np
import pytest

from mvpose_jax.detector import votes
from mvpose_jax.detector.inputs import CELL_OFFSET, OUTPUT_STRIDE
from mvpose_jax.pictorial import PSConfig
from mvpose_jax.pictorial.candidates import cell_to_pixel


def _one_cell(h=6, w=7, j=2, at=(2, 3), score=0.8, offset=(5.0, -3.0)):
    scores = np.zeros((j, h, w), np.float32)
    offsets = np.zeros((h, w, j, 2), np.float32)
    scores[1, at[0], at[1]] = score
    offsets[at[0], at[1], 1] = offset
    return scores, offsets


@pytest.mark.parametrize("up", [2, 4])
def test_a_cell_votes_where_its_offset_points(up):
    scores, offsets = _one_cell()
    fine = np.asarray(votes.vote_maps(scores, offsets, up=up, sigma=2.0))
    assert fine.shape == (2, 6 * up, 7 * up)
    assert not fine[0].any()
    r, c = np.unravel_index(np.argmax(fine[1]), fine[1].shape)
    target = np.array(
        [3 * OUTPUT_STRIDE + CELL_OFFSET + 5.0, 2 * OUTPUT_STRIDE + CELL_OFFSET - 3.0]
    )
    cfg = votes.fine_config(PSConfig(), up)
    found = np.asarray(cell_to_pixel(np.array([c, r], np.float32), cfg))
    # the fine cell holding the voted point: within half a fine cell of it
    assert np.all(np.abs(found - target) <= 0.5 * OUTPUT_STRIDE / up + 1e-4)
    # a max of bumps: never above the voter's score, which the nearest point nearly reaches
    assert fine.max() <= 0.8 + 1e-6
    d2 = np.sum((found - target) ** 2)
    np.testing.assert_allclose(fine[1, r, c], 0.8 * np.exp(-d2 / 8.0), rtol=1e-5)


def test_two_voters_one_cell_apart_give_two_maxima():
    scores = np.zeros((1, 5, 5), np.float32)
    offsets = np.zeros((5, 5, 1, 2), np.float32)
    scores[0, 2, 2], scores[0, 2, 3] = 0.9, 0.7  # on the stride-8 map: one 3x3 maximum
    fine = np.asarray(votes.vote_maps(scores, offsets, up=4, sigma=2.0))[0]
    row = fine[8]  # fine row of coarse row 2's centres
    peaks = [
        i
        for i in range(1, len(row) - 1)
        if row[i] >= row[i - 1] and row[i] >= row[i + 1] and row[i] > 0.1
    ]
    assert peaks == [8, 12]


def test_upsampled_fields_keep_the_coarse_cells_and_interpolate_between():
    rng = np.random.default_rng(0)
    f = rng.normal(size=(9, 2, 4, 5)).astype(np.float32)
    g = votes.upsample_fields(f, 2)
    assert g.shape == (9, 2, 8, 10)
    np.testing.assert_array_equal(g[..., ::2, ::2], f)
    np.testing.assert_allclose(g[..., 1, 0], 0.5 * (f[..., 0, 0] + f[..., 1, 0]), rtol=1e-6)
    np.testing.assert_array_equal(g[..., -1, -1], f[..., -1, -1])


def test_bad_inputs_are_named():
    scores, offsets = _one_cell()
    with pytest.raises(ValueError, match="offsets"):
        votes.vote_maps(scores, offsets[:, :, :1], up=2)
    with pytest.raises(ValueError, match="up must divide"):
        votes.vote_maps(scores, offsets, up=3)
    with pytest.raises(ValueError, match="fields must be"):
        votes.upsample_fields(np.zeros((9, 3, 4, 4)), 2)


def test_a_detector_without_the_head_is_refused():
    class NoHead:
        locref_head = None

    with pytest.raises(ValueError, match="no location-refinement head"):
        votes.predict_locref(NoHead(), np.zeros((1, 16, 16, 4), np.float32))


def test_predict_locref_reads_the_head_in_network_pixels():
    from configs.detector import get_config
    from mvpose_jax.detector import create_detector
    from mvpose_jax.detector.targets import LOCREF_STDEV

    c = get_config("smoke")
    c.model.arch, c.model.width, c.model.locref = "tiny", 8, True
    model = create_detector(c)
    model.eval()
    x = np.random.default_rng(0).normal(size=(2, 32, 48, model.in_channels)).astype(np.float32)
    off = votes.predict_locref(model, x)
    raw = np.asarray(model(x)["locref"])
    assert off.shape == (2, 4, 6, model.num_joints, 2)
    np.testing.assert_allclose(off, raw * LOCREF_STDEV, rtol=1e-5, atol=1e-6)
