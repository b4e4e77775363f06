"""Training on a corpus: person-centred windows, prefetching, depth normalisation, score
calibration, warm starts, and the errors of a corpus without held-out rigs."""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from configs.corpus import get_config as corpus_config
from configs.detector import get_config
from mvpose_jax.data import shards
from mvpose_jax.data.synthetic.corpus import render_corpus
from mvpose_jax.detector import create_detector, load_detector
from mvpose_jax.detector.calibration import (
    apply_calibration,
    expected_calibration_error,
    fit_calibration,
    peak_events,
    reliability,
)
from mvpose_jax.detector.checkpoint import ArchitectureMismatch
from mvpose_jax.detector.data import BatchIterator, DetectorData, Prefetcher, crop_sample
from mvpose_jax.detector.inputs import inputs_for, normalize_depth, reference_depth
from mvpose_jax.detector.model import forward_logits
from mvpose_jax.detector.train import train_and_evaluate
from mvpose_jax.skeleton import FLIP_PERM, NUM_JOINTS


def _aug(**kw):
    a = get_config().aug
    a.update(
        dict(
            flip=0.0,
            scale_jitter=0.0,
            color_jitter=0.0,
            depth_scale_jitter=0.0,
            depth_noise_mm=0.0,
            depth_dropout=0.0,
            person_crop=1.0,
            centre_jitter=0.0,
        )
    )
    a.update(kw)
    return a


def _dot_data(size=(60, 80)):
    """One view whose colour marks each joint of one person with its own grey level."""
    h, w = size
    kp = np.zeros((1, 2, NUM_JOINTS, 3), np.float32)
    rng = np.random.default_rng(3)
    kp[0, 0, :, :2] = rng.uniform([10, 10], [w - 10, h - 10], (NUM_JOINTS, 2)).round()
    kp[0, 0, :, 2] = 2
    color = np.zeros((1, h, w, 3), np.uint8)
    for j, (u, v) in enumerate(kp[0, 0, :, :2].astype(int)):
        color[0, v - 1 : v + 2, u - 1 : u + 2] = 20 * (j + 1)
    depth = np.full((1, h, w), 3000, np.uint16)
    depth[0, :5] = 0
    return DetectorData(color, depth, kp, 0.5, np.arange(1))


@pytest.mark.parametrize("flip", [False, True])
def test_crop_keeps_keypoints_on_their_pixels(flip):
    data = _dot_data()
    rng = np.random.default_rng(0)
    x, kp = crop_sample(data, 0, rng, _aug(flip=float(flip)), "rgb", (48, 64), 0.5)
    assert x.shape == (48, 64, 3)
    raw = (x * np.array([0.229, 0.224, 0.225]) + np.array([0.485, 0.456, 0.406])) * 255
    for j in range(NUM_JOINTS):
        if kp[0, j, 2] == 0:
            continue
        u, v = np.round(kp[0, j, :2]).astype(int)
        src = FLIP_PERM[j] if flip else j
        assert abs(raw[v, u, 0] - 20 * (src + 1)) < 3, (j, raw[v, u, 0])


def test_crop_centres_on_the_person_and_zoom_divides_depth():
    data = _dot_data()
    aug = _aug(scale_jitter=0.3)
    for seed in range(5):
        rng = np.random.default_rng(seed)
        x, kp = crop_sample(data, 0, rng, aug, "depth", (40, 40), 1.0)
        jitter = np.random.default_rng(seed).uniform(0.7, 1.3)
        got = x[..., 0][x[..., 0] > 0]
        np.testing.assert_allclose(got, 3.0 / jitter, rtol=1e-3)
        vis = kp[0, :, 2] > 0
        centre = kp[0, vis, :2].mean(0)
        # the window is centred on the mean of the joints it could keep
        if vis.all():
            np.testing.assert_allclose(centre, [19.5, 19.5], atol=0.5)


def test_crop_batches_deterministic_resumable_and_prefetched_equal():
    rng = np.random.default_rng(1)
    n = 5
    kp = np.zeros((n, 2, NUM_JOINTS, 3), np.float32)
    kp[:, 0, :, :2] = rng.uniform(5, 40, (n, NUM_JOINTS, 2))
    kp[:, 0, :, 2] = 2
    data = DetectorData(
        rng.integers(0, 255, (n, 48, 48, 3), dtype=np.uint8),
        rng.integers(500, 4000, (n, 48, 48), dtype=np.uint16),
        kp,
        0.5,
        np.arange(n),
    )
    aug = get_config().aug
    kw = dict(crop=(32, 32), scale=0.4, depth_norm="centred")
    a = BatchIterator(data, 3, 7, aug, "rgbd", **kw)
    first = [a.next() for _ in range(3)]
    b = BatchIterator(data, 3, 7, aug, "rgbd", **kw)
    b.next()
    c = BatchIterator(data, 3, 7, aug, "rgbd", **b.state(), **kw)
    for got, want in zip([c.next(), c.next()], first[1:]):
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])
    with Prefetcher(BatchIterator(data, 3, 7, aug, "rgbd", **kw), depth=2) as p:
        for want in first:
            got = p.next()
            np.testing.assert_array_equal(got[0], want[0])
            np.testing.assert_array_equal(got[1], want[1])
        assert p.state() == {"epoch": 1, "position": 4}
    with pytest.raises(ValueError, match="need an augmentation config"):
        BatchIterator(data, 3, 7, None, "rgbd", crop=(8, 8))


def test_prefetcher_raises_the_producers_error():
    class Broken:
        def state(self):
            return {"epoch": 0, "position": 0}

        def next(self):
            raise RuntimeError("bad sample 3")

    with Prefetcher(Broken()) as p, pytest.raises(RuntimeError, match="bad sample 3"):
        p.next()


def test_centred_depth():
    d = np.array([[0, 1000, 2000], [3000, 0, 4000]], np.uint16)
    assert reference_depth(d) == 2500.0
    x = normalize_depth(d, "centred")[..., 0]
    np.testing.assert_allclose(x, [[0, -1.5, -0.5], [0.5, 0, 1.5]], atol=1e-6)
    np.testing.assert_allclose(normalize_depth(d)[..., 0], d / 1000.0, atol=1e-6)
    assert reference_depth(np.zeros((3, 3))) == 0.0
    with pytest.raises(ValueError, match="norm must be one of"):
        normalize_depth(d, "inches")
    cfg = get_config()
    cfg.data.scale, cfg.data.depth_norm, cfg.data.modality = 1.0, "centred", "depth"
    np.testing.assert_allclose(inputs_for(cfg, None, d[None])[0, ..., 0], x, atol=1e-6)


def test_fit_calibration_recovers_a_logistic_map():
    rng = np.random.default_rng(0)
    logits = rng.normal(0, 3, 20000)
    labels = rng.uniform(size=logits.size) < 1 / (1 + np.exp(-(0.5 * logits - 1.5)))
    slope, offset = fit_calibration(logits, labels)
    # the MLE's standard error here is ~0.01 on the slope and ~0.03 on the offset
    assert abs(slope - 0.5) < 0.05 and abs(offset + 1.5) < 0.15
    raw = expected_calibration_error(apply_calibration(logits, (1.0, 0.0)), labels)
    cal = expected_calibration_error(apply_calibration(logits, (slope, offset)), labels)
    assert cal < 0.02 < 0.1 < raw
    r = reliability(apply_calibration(logits, (slope, offset)), labels)
    assert r["count"].sum() == logits.size
    with pytest.raises(ValueError, match="both positive and negative"):
        fit_calibration(logits, np.ones_like(logits))
    with pytest.raises(ValueError, match="not positive"):
        fit_calibration(logits, ~labels)


def test_peak_events():
    logits = np.full((1, 4, 5, NUM_JOINTS), -5.0)
    logits[0, 2, 3, 0] = 3.0  # joint 0 peaks at cell (r 2, c 3) -> pixel (27.5, 19.5) at scale 1
    kp = np.zeros((1, 1, NUM_JOINTS, 3))
    kp[0, 0, 0] = [27.5 + 3, 19.5, 2]
    kp[0, 0, 1] = [100, 100, 2]
    peak, hit = peak_events(logits, kp, 1.0, radius_px=5.0)
    assert peak[0, 0] == 3.0 and hit[0, 0] and not hit[0, 1] and not hit[0, 2]


def test_model_calibration():
    cfg = {"model": {"arch": "tiny", "width": 8, "calibration": (0.5, -2.0)}, "modality": "rgb"}
    model = create_detector(cfg)
    plain = create_detector({"model": {"arch": "tiny", "width": 8}, "modality": "rgb"})
    model.eval()
    plain.eval()
    x = jnp.asarray(np.random.default_rng(0).normal(size=(1, 32, 32, 3)), jnp.float32)
    g, *st = nnx.split(model, nnx.Param, nnx.BatchStat)
    gp, *sp = nnx.split(plain, nnx.Param, nnx.BatchStat)
    np.testing.assert_allclose(
        np.asarray(forward_logits(g, st, x)),
        0.5 * np.asarray(forward_logits(gp, sp, x)) - 2.0,
        rtol=1e-6,
        atol=1e-6,
    )
    with pytest.raises(ValueError, match="calibration must be"):
        create_detector(
            {"model": {"arch": "tiny", "width": 8, "calibration": (-1.0, 0.0)}, "modality": "rgb"}
        )


@pytest.fixture(scope="module")
def small_corpus(tmp_path_factory):
    out = tmp_path_factory.mktemp("corpus")
    cfg = corpus_config("smoke")
    cfg.image.width, cfg.image.height = 96, 72
    cfg.corpus.frames.update(dict(train=2, fit=1, val=2, test=1))
    return render_corpus(out, cfg, progress=False)


def _det_config(corpus, **kw):
    c = get_config("smoke")
    c.data.corpus = str(corpus)
    c.data.scale = 0.5
    c.data.crop = (24, 24)
    c.data.max_frames = -1
    c.train.steps = 4
    c.train.prefetch = 2
    for k, v in kw.items():
        sec, key = k.split("__")
        c[sec][key] = v
    return c


def test_train_on_corpus_and_warm_start(small_corpus, tmp_path):
    cfg = _det_config(small_corpus)
    out = train_and_evaluate(cfg, tmp_path / "a", progress=False)
    assert out["num_val_images"] == 6 and "training rigs" in out["data"]
    assert out["step"] == 4 and "calibration" in out
    rec = [json.loads(x) for x in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    assert any(r["kind"] == "val" for r in rec)
    assert all(r["data_wait_s"] >= 0 for r in rec if r["kind"] == "train")
    model, stored = load_detector(tmp_path / "a" / "export")
    # warm start: the first step of a new run starts from these weights
    warm = _det_config(small_corpus, model__init_from=str(tmp_path / "a" / "export"))
    warm.train.steps = 1
    train_and_evaluate(warm, tmp_path / "b", progress=False)
    other = _det_config(small_corpus, model__init_from=str(tmp_path / "a" / "export"))
    other.model.width = 16
    with pytest.raises(ArchitectureMismatch, match="width"):
        train_and_evaluate(other, tmp_path / "c", progress=False)


def test_corpus_without_validation_rigs_is_refused(small_corpus, tmp_path):
    m = json.loads(small_corpus.read_text())
    m["datasets"] = [d for d in m["datasets"] if d["split"] != "val"]
    for k in ("format", "version"):
        m.pop(k)
    bad = small_corpus.parent / "no_val.json"
    shards.write_manifest(bad, m)
    with pytest.raises(ValueError, match="no held-out 'val' rigs"):
        train_and_evaluate(_det_config(bad), tmp_path / "d", progress=False)
    m2 = json.loads(small_corpus.read_text())
    m2["version"] = 99
    bad.write_text(json.dumps(m2))
    with pytest.raises(ValueError, match="version 99"):
        train_and_evaluate(_det_config(bad), tmp_path / "e", progress=False)
