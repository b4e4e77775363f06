"""Tests of the experiment inputs: perturbed ground truth, blob score maps, supporting views
from visibility, and the real chain (shipped detector → pictorial → fusion) on one frame."""

from __future__ import annotations

import json

import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from experiments import refine_inputs
from experiments.multiview import ChainSource, run_table2
from mvpose_jax import geometry
from mvpose_jax.multiview import refine_toy as toy
from mvpose_jax.skeleton import HEAD, NECK, NUM_JOINTS


def _cfg(**kw):
    c = ml_collections.ConfigDict(
        dict(
            support_share=(0.3, 0.43, 0.27),
            init_sigma_mm=(180.0, 150.0, 110.0),
            head_neck_sigma_mm=(40.0, 30.0, 25.0),
            blob_peak=0.95,
            blob_sigma_cells=1.0,
            blob_jitter_cells=0.0,
            blob_miss=0.0,
            clutter_blobs=0,
            init="perturbed_gt",
            scores="gt_blobs",
            max_people=4,
            support_from="drawn",
        )
    )
    c.update(kw)
    return c


def test_perturbed_init_noise_follows_support():
    rng = np.random.default_rng(0)
    gt = np.zeros((6000, NUM_JOINTS, 3))
    valid = np.ones((6000, NUM_JOINTS), bool)
    x, v, s = refine_inputs.perturbed_init(gt, valid, rng, _cfg())
    share = np.bincount(s, minlength=4)[1:] / len(s)
    np.testing.assert_allclose(share, [0.3, 0.43, 0.27], atol=0.02)
    for k, (sig, sig_hn) in enumerate(zip((180, 150, 110), (40, 30, 25)), start=1):
        free = np.delete(x[s == k], [HEAD, NECK], axis=1)
        np.testing.assert_allclose(free.std(), sig, rtol=0.03)
        np.testing.assert_allclose(x[s == k][:, [HEAD, NECK]].std(), sig_hn, rtol=0.05)
    np.testing.assert_array_equal(v, valid)


def test_blob_scores_peak_at_projections():
    sc = toy.make_toy_scene(1, seed=2, width=320, height=240)
    valid = np.ones((1, NUM_JOINTS), bool)
    valid[0, 5] = False
    s = refine_inputs.blob_scores(sc.rig, sc.people, valid, np.random.default_rng(0), _cfg())
    other = np.arange(NUM_JOINTS) != 5
    np.testing.assert_allclose(
        s[:, other], 0.95 * toy.render_scores(sc.rig, sc.people)[:, other], atol=1e-5
    )
    assert np.all(s[:, 5] == 0)


def test_pad_and_unknown_sources():
    assert refine_inputs.pad(np.ones((2, 3)), 4, 0.0).shape == (4, 3)
    with pytest.raises(ValueError, match="exceed max_people"):
        refine_inputs.pad(np.ones((5, 3)), 4, 0.0)

    class Frame:
        persons3d = []

    assert refine_inputs.frame_inputs(Frame(), np.random.default_rng(0), _cfg()) is None


def test_views_seeing_counts_views_with_head_and_neck():
    sc = toy.make_toy_scene(3, seed=1, width=320, height=240)
    gt = np.asarray(sc.people, np.float64)
    valid = np.ones(gt.shape[:2], bool)
    seen = refine_inputs.views_seeing(sc.rig, gt, valid)
    H, W = sc.rig.image_size
    want = np.zeros(len(gt), int)
    for v in range(sc.rig.num_views):
        for p in range(len(gt)):
            uv, z = geometry.project(sc.rig.camera(v), jnp.asarray(gt[p], jnp.float32))
            uv, z = np.asarray(uv)[[HEAD, NECK]], np.asarray(z)[[HEAD, NECK]]
            want[p] += bool(
                np.all(
                    (uv[:, 0] >= 0)
                    & (uv[:, 0] <= W - 1)
                    & (uv[:, 1] >= 0)
                    & (uv[:, 1] <= H - 1)
                    & (z > 100)
                )
            )
    np.testing.assert_array_equal(seen, want)
    assert seen.max() == sc.rig.num_views
    far = gt.copy()
    far[0] += 1e5  # far outside every image
    assert refine_inputs.views_seeing(sc.rig, far, valid)[0] == 0
    no_neck = valid.copy()
    no_neck[1, NECK] = False
    assert refine_inputs.views_seeing(sc.rig, gt, no_neck)[1] == 0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_perturbed_init_visible_support(seed):
    rng = np.random.default_rng(seed)
    gt = rng.normal(size=(50, NUM_JOINTS, 3)) * 300
    valid = np.ones((50, NUM_JOINTS), bool)
    seen = rng.integers(1, 4, size=50)
    x, v, s = refine_inputs.perturbed_init(gt, valid, rng, _cfg(support_from="visible"), seen)
    np.testing.assert_array_equal(s, seen)
    assert x.shape == gt.shape and np.all(np.isfinite(x))
    with pytest.raises(ValueError, match="seen"):
        refine_inputs.perturbed_init(
            gt, valid, rng, _cfg(support_from="visible"), np.zeros(50, int)
        )
    with pytest.raises(ValueError, match="seen"):
        refine_inputs.perturbed_init(gt, valid, rng, _cfg(support_from="visible"))
    with pytest.raises(ValueError, match="support_from"):
        refine_inputs.perturbed_init(gt, valid, rng, _cfg(support_from="paper"), seen)
    # more than three views that see a person still count as the largest support group
    np.testing.assert_array_equal(
        refine_inputs.perturbed_init(gt, valid, rng, _cfg(support_from="visible"), seen + 2)[2],
        np.minimum(seen + 2, 3),
    )


def test_source_pairings():
    refine_inputs.check_sources(_cfg())
    refine_inputs.check_sources(_cfg(init="pipeline", scores="detector"))
    for init, scores in (("pipeline", "gt_blobs"), ("perturbed_gt", "detector"), ("x", "y")):
        with pytest.raises(ValueError, match="source pairing"):
            refine_inputs.check_sources(_cfg(init=init, scores=scores))


def test_multiview_config_variants():
    from configs.multiview import get_config

    c = get_config("chain")
    assert (c.init, c.scores) == ("pipeline", "detector")
    s = get_config("chain_smoke")
    assert (s.init, s.scores, s.max_frames) == ("pipeline", "detector", 1)
    assert get_config("smoke").init == "perturbed_gt"
    assert get_config("").data.truth == "centres"
    assert get_config("chain_surface").data.truth == "surface"
    with pytest.raises(ValueError, match="unknown variant"):
        get_config("chian")
    from configs.sweep_lambdas import get_config as sweep_config

    assert sweep_config("surface_smoke").data.truth == "surface"
    assert sweep_config("smoke").max_frames == 2
    with pytest.raises(ValueError, match="unknown variant"):
        sweep_config("surfaces")


@pytest.fixture(scope="module")
def one_frame_dataset(tmp_path_factory):
    from configs.synthetic import get_config as synth_config
    from mvpose_jax.data.mvor import load_mvor
    from mvpose_jax.data.synthetic import generate_dataset

    cfg = synth_config("smoke")
    cfg.frames, cfg.days, cfg.seed = 1, 1, 0
    out = tmp_path_factory.mktemp("chain")
    ann = generate_dataset(out, cfg, progress=False)
    return load_mvor(ann, root=out)


def test_chain_smoke(one_frame_dataset):
    """The real chain on one tiny frame: wiring, shapes, and the table's bookkeeping."""
    from configs.multiview import get_config
    from mvpose_jax import pipeline
    from mvpose_jax.multiview import refine as R

    ds = one_frame_dataset
    cfg = get_config("chain_smoke")
    cfg.schedule = ((2, 100.0),)
    cfg.polish_steps = 0
    cfg.num_figures = 1
    cfg.chain.pictorial_threshold = -1e9  # decode every root state: people in a tiny frame
    chain = ChainSource(cfg)
    assert not chain.uses_prior
    frame = ds.frame(ds.frame_ids[0])
    inp = chain.frame_inputs(frame)
    rec = chain.pipeline.run([pipeline.check_frame(frame)])[0]
    assert inp is not None and rec["skeletons"]
    V = frame.rig.num_views
    H, W = frame.rig.image_size
    n = len(rec["skeletons"])
    assert inp.init.shape == (n, NUM_JOINTS, 3) and inp.support.shape == (n,)
    np.testing.assert_allclose(
        inp.init,
        np.array([np.reshape(s["initial3D_room"], (NUM_JOINTS, 3)) for s in rec["skeletons"]]),
    )
    assert set(inp.support) <= {1, 2, 3}
    assert inp.scores.shape[:2] == (V, NUM_JOINTS)
    assert np.all((inp.scores >= 0) & (inp.scores <= 1))
    ec = inp.energy_config
    assert ec.stride == pytest.approx(8.0 / chain.pipeline.scale)
    mu = R.DEFAULT_PART_LENGTHS_MM
    metrics, preds, examples, _, intervals, analysis = run_table2(
        ds, mu, cfg, progress=None, chain=chain
    )
    by_sides, spread, ablation = analysis["sides"], analysis["spread"], analysis["ablation"]
    assert set(by_sides) == set(intervals) == set(spread) == set(ablation)
    for g in ablation.values():
        est, lo, hi = g["parts"]["avg"]["opt_no_depth - after_opt"]
        assert np.isnan(est) or lo <= est <= hi
        est, lo, hi = g["median_difference"]
        assert np.isfinite(est) and lo <= hi
    for cell in spread.values():
        assert 0.0 <= cell["after_opt"]["gross_share"] <= 1.0
        assert cell["after_opt"]["median"] <= cell["after_opt"]["p90"]
    for group in [*intervals.values(), *by_sides.values()]:
        for cell in group["parts"].values():
            est, lo, hi = cell["after_opt - initial"]
            assert np.isnan(est) or lo <= est <= hi
    assert set(metrics) == {"initial", "after_opt", "after_assoc", "opt_no_depth", "paper"}
    # The association against today's refinement, paired, and the joint shares.
    for s, g in analysis["association"].items():
        est, lo, hi = g["parts"]["avg"]["after_assoc - after_opt"]
        assert np.isnan(est) or lo <= est <= hi
        share = analysis["measures"][s]["parts"]["avg"]
        for c in ("initial", "after_opt", "after_assoc"):
            for k in ("within", "gross"):
                est, lo, hi = share[c][k]
                assert 0.0 <= est <= 1.0 and lo <= est + 1e-12 and est <= hi + 1e-12
        assert "within" in share["after_assoc - after_opt"]
    first = [e for e in examples if "tag" not in e]
    worst = [e for e in examples if e.get("tag") == "worst"]
    assert len(preds["initial"]) == n and len(first) == 1
    assert len(worst) <= cfg.num_figures  # the chain's worst matched frames, run again
    for w in worst:
        np.testing.assert_allclose(w["out"]["initial"], w["inp"].init)
    m0 = metrics["initial"]
    assert m0["num_predictions"] == n
    assert m0["num_gt"] == len(ds.persons3d(ds.frame_ids[0]))
    assert m0["chain"]["prior"] is False
    # refined skeletons stay finite and move only the free joints
    out = examples[0]["out"]
    assert np.all(np.isfinite(out["after_opt"]))
    iv = inp.init_valid
    np.testing.assert_allclose(
        out["after_opt"][:, [HEAD, NECK]][iv[:, [HEAD, NECK]]],
        inp.init[:, [HEAD, NECK]][iv[:, [HEAD, NECK]]],
        atol=1e-3,
    )


def test_run_multiview_smoke_writes_every_table(tmp_path):
    """The script's whole path on the synthetic smoke variant: Table 2, its intervals, the
    side-agnostic rows, the error spread and the Φdepth ablation reach table2.txt."""
    from configs.multiview import get_config
    from experiments.multiview import run_multiview

    cfg = get_config("smoke")
    # A dataset of its own: 8 small frames over 4 days (day 4 is the test split), rendered
    # into tmp_path, not the 160-frame one the variant shares with the scripts.
    cfg.data.synthetic.out = str(tmp_path / "data")
    cfg.data.synthetic.variant = "smoke"
    cfg.data.synthetic.frames = 8
    cfg.polish_steps = 0  # the three columns every run has: fewer programs to compile
    cfg.diagnostic = {}
    out = run_multiview(cfg, tmp_path / "work")
    text = (tmp_path / "work" / "table2.txt").read_text()
    headings = ("avg† error", "side-agnostic", "90th percentile", "Φdepth ablation")
    for heading in headings + ("within 10 cm", "after_assoc - after_opt (paired)"):
        assert heading in text
    assert set(out["ablation_depth"]) == set(out["intervals"]) == set(out["spread"])
    assert set(out["association"]) == set(out["measures"]) == set(out["intervals"])
    metrics = json.loads((tmp_path / "work" / "metrics.json").read_text())
    want = ["initial", "after_opt", "after_assoc", "opt_no_depth"]
    assert metrics["columns"] == out["columns"] == want


def test_association_off_drops_its_column():
    from configs.multiview import get_config
    from experiments.multiview import table2_columns

    cfg = get_config("smoke")
    assert "after_assoc" in table2_columns(cfg)
    cfg.association.enabled = False
    cols = table2_columns(cfg)
    assert "after_assoc" not in cols and all(c is None or c[4] is None for c in cols.values())


def test_worst_frames_ranks_frames_by_their_mean_refined_error():
    from experiments.multiview import worst_frames

    def rec(fid, err):
        e = np.full(NUM_JOINTS, float(err))
        e[[HEAD, NECK]] = 1e6  # head and neck are not refined: never counted
        return {"frame_id": fid, "support": 1, "errors": {"after_opt": e}}

    nan = rec("c", 0.0)
    nan["errors"]["after_opt"][:] = np.nan
    records = [rec("a", 100.0), rec("b", 250.0), rec("a", 500.0), nan]
    assert worst_frames(records, 2) == ["a", "b"]  # a's two skeletons: mean 300
    assert worst_frames(records, 5) == ["a", "b"]  # c has no finite error
