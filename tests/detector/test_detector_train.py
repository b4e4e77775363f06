"""Training: overfitting, per-layer learning rates, augmentation, exact resume, checkpoints,
corrupt/partial checkpoints and other architectures."""

import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from configs.detector import get_config
from mvpose_jax.detector import export_detector, load_detector, predict_scores
from mvpose_jax.detector.checkpoint import TrainCheckpoints
from mvpose_jax.detector.data import BatchIterator, DetectorData, augment_sample
from mvpose_jax.detector.evaluation import peak_pck
from mvpose_jax.detector.state import (
    abstract_train_state,
    init_train_state,
    make_optimizer,
    param_labels,
)
from mvpose_jax.detector.train import (
    make_mesh,
    make_train_step,
    read_metrics,
    replicate,
    train,
)
from mvpose_jax.skeleton import FLIP_PERM, NUM_JOINTS


def tiny_config(**train):
    """One config for the whole file, so the train step compiles once."""
    c = get_config("smoke")
    c.data.scale = 1.0
    c.optim.lr = 3e-3
    c.train.steps = 40
    c.train.batch_size = 2
    c.train.log_every = 1
    c.train.ckpt_every = 3
    c.train.eval_every = 1000
    for k, v in train.items():
        c.train[k] = v
    return c


def tiny_data(n=6, seed=0, size=64):
    rng = np.random.default_rng(seed)
    kp = np.zeros((n, 2, NUM_JOINTS, 3), np.float32)
    kp[:, 0, :, :2] = rng.uniform(6, size - 6, (n, NUM_JOINTS, 2))
    kp[:, 0, :, 2] = 2
    color = rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8)
    depth = rng.integers(500, 4000, (n, size, size), dtype=np.uint16)
    return DetectorData(color, depth, kp, 1.0, np.arange(n))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """6 steps of a 40-step schedule without a break, and 3 + 3 with a restart from the
    step-3 checkpoint in between (what a run killed after that checkpoint resumes from)."""
    base = tmp_path_factory.mktemp("detector_runs")
    c, data = tiny_config(), tiny_data()
    train(c, base / "full", data, stop_at_step=6, progress=False)
    train(c, base / "split", data, stop_at_step=3, progress=False)
    first_half = read_metrics(base / "split")
    train(c, base / "split", data, stop_at_step=6, progress=False)
    return base, c, data, first_half


def _losses(records):
    return {r["step"]: r["loss"] for r in records if r["kind"] == "train"}


def test_exact_resume(runs):
    base, _, _, first_half = runs
    full = _losses(read_metrics(base / "full"))
    split = _losses(read_metrics(base / "split"))
    assert max(_losses(first_half)) == 3
    assert sorted(full) == sorted(split) == list(range(1, 7))
    for step in range(1, 7):
        assert full[step] == split[step], (step, full[step], split[step])  # bitwise
    ck = TrainCheckpoints(base / "split" / "checkpoints")
    assert ck.all_steps() == [3, 6]
    ck.close()


def test_checkpoint_roundtrip_eval_outputs_identical(runs, tmp_path):
    base, c, data, _ = runs
    ck = TrainCheckpoints(base / "full" / "checkpoints")
    state = ck.restore(6, abstract_train_state(c), c)
    ck.close()
    graphdef, _ = init_train_state(c)
    model = nnx.merge(graphdef, state["params"], state["batch_stats"])
    model.eval()
    x = np.stack([augment_sample(data, i, None, None, "rgbd")[0] for i in range(2)])
    ref = np.asarray(predict_scores(model, x))
    export_detector(model, c, tmp_path / "export")
    for path in (tmp_path / "export", base / "full", base / "split" / "checkpoints"):
        loaded, cfg = load_detector(path)
        assert cfg.model.arch == "tiny" and cfg.data.modality == "rgbd"
        np.testing.assert_array_equal(np.asarray(predict_scores(loaded, x)), ref)
    assert int(state["step"]) == 6
    assert {k: int(v) for k, v in state["data"].items()} == {"epoch": 2, "position": 0}


def test_corrupt_and_partial_checkpoints(runs, tmp_path):
    base, c, _, _ = runs
    ckdir = tmp_path / "checkpoints"
    shutil.copytree(base / "full" / "checkpoints", ckdir)
    # a crash during a save leaves only orbax's temporary directory: it is not a step
    partial = ckdir / "9.orbax-checkpoint-tmp-1234"
    (partial / "state").mkdir(parents=True)
    (partial / "state" / "garbage").write_bytes(b"\x00" * 10)
    ck = TrainCheckpoints(ckdir)
    assert ck.all_steps() == [3, 6]
    # damage the finalised step 6: its array data disappears
    for f in (ckdir / "6" / "state").rglob("*"):
        if f.is_file() and "metadata" not in f.name:
            f.write_bytes(b"corrupt")
    with pytest.raises(ValueError, match="step 6 .* corrupt or incomplete"):
        ck.restore(6, abstract_train_state(c), c)
    step, state = ck.restore_latest(abstract_train_state(c), c)
    assert step == 3 and int(state["step"]) == 3
    with pytest.raises(ValueError, match="no checkpoint step 5"):
        ck.restore(5, abstract_train_state(c), c)
    ck.close()
    with pytest.raises(ValueError, match="does not exist"):
        load_detector(tmp_path / "nowhere")


def test_other_architecture_is_refused(runs):
    base, c, _, _ = runs
    other = tiny_config()
    other.model.width = 16
    ck = TrainCheckpoints(base / "full" / "checkpoints")
    with pytest.raises(ValueError, match=r"another architecture: model.width=8 .* vs 16"):
        ck.restore(6, abstract_train_state(other), other)
    with pytest.raises(ValueError, match="another architecture"):
        ck.restore_latest(abstract_train_state(other), other)
    ck.close()
    rgb = tiny_config()
    rgb.data.modality = "rgb"
    with pytest.raises(ValueError, match="data.modality='rgbd'"):
        load_detector(base / "full", config=rgb)


def test_loss_decreases_on_tiny_overfit_batch():
    c = tiny_config()
    data = tiny_data(2, seed=5)
    mesh = make_mesh(jax.devices()[:1])
    graphdef, state = init_train_state(c)
    state = replicate(state, mesh)
    step = make_train_step(graphdef, c, mesh)
    x = np.stack([augment_sample(data, i, None, None, "rgbd")[0] for i in range(2)])
    losses = []
    for _ in range(40):
        state, m = step(state, x, data.keypoints)
        losses.append(float(m["loss"]))
    assert np.all(np.isfinite(losses))
    assert np.mean(losses[-5:]) < 0.5 * np.mean(losses[:3]), losses
    with pytest.raises(ValueError, match="one B"):
        step(state, x, data.keypoints[:1])


def test_per_layer_learning_rates():
    c = tiny_config()
    c.optim.name, c.optim.schedule, c.optim.lr = "sgd", "constant", 5e-5
    c.optim.backbone_lr_mult, c.optim.momentum, c.optim.weight_decay = 0.1, 0.0, 0.0
    c.optim.grad_clip = 0.0
    params = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), abstract_train_state(c)["params"])
    labels = param_labels(params)
    flat = {"/".join(map(str, k)): v for k, v in nnx.to_flat_state(labels)}
    assert flat["stem_conv/kernel"] == "adapted" and flat["stem_bn/scale"] == "adapted"
    assert flat["head/kernel"] == "adapted" and flat["head/bias"] == "adapted"
    assert flat["stages/0/0/conv1/kernel"] == "backbone"
    tx = make_optimizer(c)
    grads = jax.tree.map(jnp.ones_like, params)
    updates, _ = jax.jit(lambda g, p: tx.update(g, tx.init(p), p))(grads, params)
    up = {"/".join(map(str, k)): v for k, v in nnx.to_flat_state(updates)}
    np.testing.assert_allclose(np.asarray(up["stem_conv/kernel"]), -5e-5, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(up["head/bias"]), -5e-5, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(up["stages/3/0/conv2/kernel"]), -5e-6, rtol=1e-6)
    bad = tiny_config()
    bad.optim.name = "lion"
    with pytest.raises(ValueError, match="optim.name"):
        make_optimizer(bad)


def test_flip_augmentation_swaps_joints():
    data = tiny_data(1, seed=2, size=32)
    aug = get_config().aug
    aug.flip, aug.scale_jitter, aug.shift, aug.color_jitter = 1.0, 0.0, 0.0, 0.0
    aug.depth_scale_jitter, aug.depth_noise_mm, aug.depth_dropout = 0.0, 0.0, 0.0
    x, kp = augment_sample(data, 0, np.random.default_rng(0), aug, "rgbd")
    x0, kp0 = augment_sample(data, 0, None, None, "rgbd")
    np.testing.assert_allclose(x, x0[:, ::-1], atol=1e-6)
    vis = kp0[0, :, 2] > 0
    assert vis.all()
    np.testing.assert_allclose(kp[0, :, 0], 31 - kp0[0, FLIP_PERM, 0], atol=1e-4)
    np.testing.assert_allclose(kp[0, :, 1], kp0[0, FLIP_PERM, 1], atol=1e-4)


def test_batch_iterator_resumes_exactly():
    data, aug = tiny_data(5, seed=1, size=16), get_config().aug
    a = BatchIterator(data, 3, 7, aug, "rgbd")
    batches = [a.next() for _ in range(4)]
    assert a.state() == {"epoch": 2, "position": 2}
    b = BatchIterator(data, 3, 7, aug, "rgbd")
    b.next()
    c = BatchIterator(data, 3, 7, aug, "rgbd", **b.state())
    for want in batches[1:]:
        got = c.next()
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])
    # one epoch visits every sample once
    d = BatchIterator(data, 1, 7, None, "depth")
    ids = {d.next()[0].tobytes() for _ in range(5)}
    assert len(ids) == 5


def test_peak_pck_hand_made():
    gt = np.zeros((2, 2, NUM_JOINTS, 3))
    gt[0, 0, :, :2] = np.linspace(0, 90, NUM_JOINTS)[:, None]  # box side 90 -> thr 18.2
    gt[0, 0, :, 2] = 2
    gt[1, 1, :2] = [[50, 50, 2], [60, 50, 2]]  # box side 10 -> thr 2.2
    peaks = gt[:, :, :, :2].sum(1).copy()
    peaks[0, 0] += [18.0, 0]  # hit (18 <= 18.2)
    peaks[0, 1] += [18.5, 0]  # miss
    peaks[1, 0] += [2.0, 0]  # hit
    peaks[1, 1] += [0, 2.3]  # miss
    out = peak_pck(peaks, gt)
    assert out["head"] == 1.0 and out["neck"] == 0.0
    assert out["left_wrist"] == 1.0
    assert out["count"] == 12
    assert out["mean"] == pytest.approx(10 / 12)
    assert out["Head"] == pytest.approx(0.5)
