"""The optional limb head: part affinity field targets, the masked loss, shapes, warm start."""

import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest
from flax import nnx

from configs.detector import get_config
from mvpose_jax.detector import (
    NUM_LIMBS,
    create_detector,
    load_detector,
    predict_outputs,
    predict_scores,
    shipped_detector_path,
    warm_start_detector,
)
from mvpose_jax.detector.state import init_train_state, param_labels
from mvpose_jax.detector.targets import (
    LIMB_FLIP_PERM,
    batch_limb_targets,
    detector_loss,
    flip_limb_fields,
    limb_loss,
    make_limb_targets,
)
from mvpose_jax.detector.train import make_mesh, make_train_step
from mvpose_jax.skeleton import FLIP_PERM, LELB, LSHO, LWRI, NUM_JOINTS, TREE_EDGES


def _cfg(limbs: bool):
    c = get_config("smoke")
    c.model.arch = "tiny"
    c.model.width = 8
    c.model.limb_fields = limbs
    c.data.scale = 1.0
    c.train.batch_size = 2
    return c


def _person(points: dict) -> np.ndarray:
    kp = np.zeros((1, NUM_JOINTS, 3), np.float32)
    for j, uv in points.items():
        kp[0, j] = (*uv, 2)
    return kp


def test_limb_targets_direction_width_and_zero_off_limb():
    # A horizontal upper arm from the shoulder (11.5, 19.5) to the elbow (51.5, 19.5):
    # cell centres lie at 8c + 3.5, so the limb covers the cells of row 2 (on the line) and
    # rows 1 and 3 (8 px away, inside a width of 8) for columns 1..6.
    kp = _person({LSHO: (11.5, 19.5), LELB: (51.5, 19.5)})
    fields, mask = make_limb_targets(jnp.asarray(kp), (6, 9), width=8.0)
    fields, mask = np.asarray(fields), np.asarray(mask)
    e = TREE_EDGES.index((LSHO, LELB))
    expected = np.zeros((6, 9))
    expected[1:4, 1:7] = 1.0
    np.testing.assert_array_equal(fields[..., e, 0], expected)
    np.testing.assert_array_equal(fields[..., e, 1], 0.0)
    others = [i for i in range(NUM_LIMBS) if i != e]
    assert np.all(fields[..., others, :] == 0)
    # A narrower limb keeps the line only.
    narrow = np.asarray(make_limb_targets(jnp.asarray(kp), (6, 9), width=4.0)[0])
    assert narrow[..., e, 0].sum() == 6 and narrow[2, 1:7, e, 0].sum() == 6
    # Every other edge has a person with joints but not both of the edge's: masked in the
    # person's padded box, known elsewhere; the annotated edge is known everywhere.
    assert np.all(mask[..., e] == 1)
    assert mask[2, 3, others[0]] == 0 and mask[5, 8, others[0]] == 1


def test_limb_targets_unit_vectors_and_overlap_mean():
    kp = np.concatenate(
        [
            _person({LELB: (20.0, 20.0), LWRI: (50.0, 50.0)}),
            _person({LELB: (20.0, 50.0), LWRI: (50.0, 20.0)}),
        ]
    )
    fields = np.asarray(make_limb_targets(jnp.asarray(kp), (8, 8), width=6.0)[0])
    e = TREE_EDGES.index((LELB, LWRI))
    norm = np.linalg.norm(fields[..., e, :], axis=-1)
    on = norm > 0
    s = np.sqrt(0.5)
    only_a = np.isclose(fields[..., e, 0], s) & np.isclose(fields[..., e, 1], s)
    only_b = np.isclose(fields[..., e, 0], s) & np.isclose(fields[..., e, 1], -s)
    both = np.isclose(fields[..., e, 0], s) & np.isclose(fields[..., e, 1], 0.0, atol=1e-6)
    assert only_a.any() and only_b.any() and both.any()
    np.testing.assert_array_equal(on, only_a | only_b | both)


def test_invisible_joints_and_padded_persons_give_no_field():
    kp = np.zeros((3, NUM_JOINTS, 3), np.float32)
    kp[0, :, :2] = np.linspace(5, 40, NUM_JOINTS)[:, None]
    kp[0, :, 2] = 0  # coordinates without visibility
    fields, mask = make_limb_targets(jnp.asarray(kp), (6, 6))
    assert float(jnp.abs(fields).sum()) == 0 and float(mask.min()) == 1


def test_flipped_keypoints_give_flipped_fields():
    rng = np.random.default_rng(0)
    h, w = 7, 10  # an image of 8 w = 80 px: cell centres mirror onto cell centres
    kp = np.zeros((2, NUM_JOINTS, 3), np.float32)
    kp[..., 0] = rng.uniform(2, 78, (2, NUM_JOINTS))
    kp[..., 1] = rng.uniform(2, 54, (2, NUM_JOINTS))
    kp[..., 2] = rng.integers(0, 3, (2, NUM_JOINTS))
    mirrored = kp.copy()
    mirrored[..., 0] = 8 * w - 1 - kp[..., 0]  # as the augmentation's affine map
    mirrored = mirrored[:, FLIP_PERM]
    f, m = make_limb_targets(jnp.asarray(kp), (h, w))
    f2, m2 = make_limb_targets(jnp.asarray(mirrored), (h, w))
    np.testing.assert_allclose(np.asarray(f2), np.asarray(flip_limb_fields(f)), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(m2), np.asarray(m)[:, ::-1][:, :, LIMB_FLIP_PERM])
    assert np.abs(np.asarray(f)).sum() > 0
    np.testing.assert_array_equal(LIMB_FLIP_PERM[LIMB_FLIP_PERM], np.arange(NUM_LIMBS))


def test_limb_loss_is_masked():
    rng = np.random.default_rng(1)
    pred = rng.normal(size=(2, 3, 4, NUM_LIMBS, 2)).astype(np.float32)
    target = rng.normal(size=pred.shape).astype(np.float32)
    mask = (rng.uniform(size=pred.shape[:-1]) < 0.6).astype(np.float32)
    loss = float(limb_loss(jnp.asarray(pred), jnp.asarray(target), jnp.asarray(mask)))
    expected = np.sum(((pred - target) ** 2).sum(-1) * mask) / mask.sum()
    np.testing.assert_allclose(loss, expected, rtol=1e-5)
    moved = np.where(mask[..., None] > 0, pred, pred + 100.0)  # only masked cells change
    assert float(limb_loss(jnp.asarray(moved), jnp.asarray(target), jnp.asarray(mask))) == loss
    with pytest.raises(ValueError, match="limb_loss"):
        limb_loss(jnp.asarray(pred), jnp.asarray(target), jnp.asarray(mask[..., 0]))


def test_detector_loss_adds_the_weighted_limb_term():
    rng = np.random.default_rng(2)
    logits = jnp.asarray(rng.normal(size=(1, 3, 4, NUM_JOINTS)), jnp.float32)
    t = jnp.asarray(rng.uniform(size=logits.shape) < 0.3, jnp.float32)
    wts = jnp.ones_like(t)
    limb = jnp.asarray(rng.normal(size=(1, 3, 4, NUM_LIMBS, 2)), jnp.float32)
    lt = (jnp.zeros_like(limb), jnp.ones(limb.shape[:-1]))
    base, m0 = detector_loss({"logits": logits}, t, None, wts)
    both, m1 = detector_loss({"logits": logits, "limb": limb}, t, None, wts, 0.05, lt, 0.5)
    assert "limb" not in m0
    np.testing.assert_allclose(float(both), float(base) + 0.5 * float(m1["limb"]), rtol=1e-6)


def test_model_shapes_with_and_without_the_limb_head():
    x = jnp.zeros((2, 40, 56, 4))
    out = nnx.eval_shape(lambda: create_detector(_cfg(True))(x))
    assert out["logits"].shape == (2, 5, 7, NUM_JOINTS)
    assert out["limb"].shape == (2, 5, 7, NUM_LIMBS, 2)
    assert "limb" not in nnx.eval_shape(lambda: create_detector(_cfg(False))(x))
    model = create_detector(_cfg(True))
    model.eval()
    images = np.random.default_rng(0).normal(size=(2, 40, 56, 4)).astype(np.float32)
    res = predict_outputs(model, images)
    assert res["limb_fields"].shape == (2, NUM_LIMBS, 2, 5, 7)
    np.testing.assert_allclose(res["scores"], predict_scores(model, images), atol=1e-6)
    plain = create_detector(_cfg(False))
    plain.eval()
    assert set(predict_outputs(plain, images)) == {"scores"}


def test_the_head_leaves_the_other_weights_unchanged():
    with_head, without = create_detector(_cfg(True)), create_detector(_cfg(False))
    a = dict(nnx.to_flat_state(nnx.state(with_head)))
    b = dict(nnx.to_flat_state(nnx.state(without)))
    assert {p for p in a if p not in b} == {p for p in a if p[0] == "limb_head"}
    for path, var in b.items():
        np.testing.assert_array_equal(np.asarray(a[path].get_value()), np.asarray(var.get_value()))
    assert float(jnp.abs(with_head.limb_head.kernel.get_value()).max()) > 0


def test_train_step_with_the_limb_head_runs():
    # On the strided backbone (the shipped RGB-D detector's kind; the dilated one's step is
    # run by tests/detector/test_detector_train.py), so the decoder's training is checked too.
    c = _cfg(True)
    c.model.backbone_stride, c.model.decoder_width = 32, 8
    graphdef, state = init_train_state(c)
    step = make_train_step(graphdef, c, make_mesh())
    rng = np.random.default_rng(0)
    images = rng.normal(size=(2, 32, 32, 4)).astype(np.float32)
    kp = np.zeros((2, 1, NUM_JOINTS, 3), np.float32)
    kp[..., :2] = rng.uniform(4, 28, (2, 1, NUM_JOINTS, 2))
    kp[..., 2] = 2
    kernel = lambda p: np.array(p["decoder"]["smooth_conv"]["kernel"].get_value())
    before = kernel(state["params"])  # a copy: the step donates its input
    for _ in range(2):  # the warm-up's first step has a learning rate of 0
        state, metrics = step(state, images, kp)
    assert np.isfinite(float(metrics["limb"])) and float(metrics["limb"]) > 0
    fields, mask = batch_limb_targets(jnp.asarray(kp), (4, 4), 8.0)
    assert fields.shape == (2, 4, 4, NUM_LIMBS, 2) and mask.shape == (2, 4, 4, NUM_LIMBS)
    # the decoder trains, with the heads' learning rate
    assert not np.array_equal(before, kernel(state["params"]))
    assert param_labels(state["params"])["decoder"]["smooth_conv"]["kernel"] == "adapted"


def test_warm_start_from_an_export_without_the_head():
    path = shipped_detector_path("rgb")  # shipped without the limb head
    shipped, stored = load_detector(path)
    assert shipped.limb_head is None
    cfg = ml_collections.ConfigDict(stored.to_dict())
    cfg.model.limb_fields = True
    model, new = warm_start_detector(cfg, path)
    assert new == ["limb_head"]
    assert model.calibration == shipped.calibration
    images = np.random.default_rng(0).normal(size=(1, 48, 64, 3)).astype(np.float32)
    res = predict_outputs(model, images)
    np.testing.assert_array_equal(res["scores"], predict_scores(shipped, images))
    # The new head starts from its initialisation: zero bias, small kernel.
    assert float(jnp.abs(model.limb_head.bias.get_value()).max()) == 0
    same, none_new = warm_start_detector(stored, path)
    assert none_new == [] and same.limb_head is None
    other = ml_collections.ConfigDict(cfg.to_dict())
    other.model.width = 32
    with pytest.raises(ValueError, match="another architecture"):
        warm_start_detector(other, path)
