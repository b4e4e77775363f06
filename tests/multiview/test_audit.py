"""The energy audit: stage by stage equals the whole schedule, terms add up, summaries."""

import numpy as np
import pytest

from mvpose_jax.multiview import audit as A
from mvpose_jax.multiview import refine as R
from mvpose_jax.multiview import refine_toy as toy
from mvpose_jax.skeleton import HEAD, LWRI, NECK, NUM_JOINTS

SCHED = ((3, 150.0), (3, 50.0))


@pytest.fixture(scope="module")
def scene():
    sc = toy.make_toy_scene(2, seed=3, width=320, height=240, stride=8)
    maps = R.prepare_maps(sc.scores, sc.depth, R.EnergyConfig())
    return sc, maps, R.mean_part_lengths(sc.people)


def test_audit_matches_the_schedule_and_its_energies(scene):
    sc, maps, mu = scene
    rng = np.random.default_rng(0)
    truth = np.stack(sc.people).astype(np.float32)
    init = truth + rng.normal(0, 80, truth.shape).astype(np.float32)
    init[:, [HEAD, NECK]] = truth[:, [HEAD, NECK]]
    valid = np.ones(init.shape[:2], bool)
    tv = valid.copy()
    tv[0, 8] = False  # a missing truth joint takes the initial one
    a = A.audit_frame(
        init,
        valid,
        truth,
        tv,
        maps,
        sc.rig,
        part_lengths=mu,
        schedule=SCHED,
        support=np.array([1, 2]),
    )
    full = R.refine_batch(init, valid, maps, sc.rig, part_lengths=mu, schedule=SCHED)
    np.testing.assert_allclose(a.stage_joints[-1], np.asarray(full.joints), atol=1e-3)
    np.testing.assert_allclose(a.energy_solution, np.asarray(full.energy), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(
        a.energy_initial, np.asarray(full.initial_energy), rtol=1e-5, atol=1e-5
    )
    assert a.stage_joints.shape == (3, 2, NUM_JOINTS, 3) and a.displacement_mm.shape == (2, 2)
    t_full = np.where(tv[..., None], truth, init)
    e = [float(R.energy(t_full[i], maps, sc.rig, R.PAPER_LAMBDAS, mu)) for i in range(2)]
    np.testing.assert_allclose(a.energy_truth, e, rtol=1e-5, atol=1e-5)
    err0 = np.linalg.norm(init - truth, axis=-1)[:, 2:]
    np.testing.assert_allclose(a.error_mm[0, 1], err0[1].mean(), rtol=1e-5)
    s = A.summarize_audits([a, a])
    assert s["all"]["skeletons"] == 4 and s["1"]["skeletons"] == 2
    assert 0.0 <= s["all"]["truth_below_initial"] <= 1.0
    assert len(s["all"]["stage_error_mm"]) == 3
    assert s["all"]["energy"]["solution"] <= s["all"]["energy"]["initial"] + 1e-6
    with pytest.raises(ValueError, match="no audits"):
        A.summarize_audits([])


def test_audit_with_the_association_counts_gross_joints_and_jump_labels(scene):
    sc, maps, mu = scene
    rng = np.random.default_rng(1)
    truth = np.stack(sc.people).astype(np.float32)
    init = truth + rng.normal(0, 60, truth.shape).astype(np.float32)
    init[:, [HEAD, NECK]] = truth[:, [HEAD, NECK]]
    init[0, LWRI] += np.float32(650.0)  # a gross joint
    valid = np.ones(init.shape[:2], bool)
    settings = R.RefineSettings(
        part_lengths=mu, schedule=SCHED, association=R.AssociationSettings(min_score=0.2)
    )
    a = A.audit_frame(init, valid, truth, valid, maps, sc.rig, settings=settings)
    full = R.refine_batch(init, valid, maps, sc.rig, R.PAPER_LAMBDAS, settings)
    np.testing.assert_allclose(a.stage_joints[-1], np.asarray(full.joints), atol=1e-3)
    np.testing.assert_array_equal(a.associated, np.asarray(full.associated))
    assert a.associated[0, LWRI]
    # The gross wrist alone moved to its truth lowers the energy on this scene.
    assert a.gross_truth_below[0, LWRI] == 1.0
    assert np.isnan(a.gross_truth_below[1]).all()
    j = A.summarize_audits([a])["all"]["joints"]
    assert j["gross_initial"] == 1 and j["gross_truth_below_initial"] == 1.0
    assert j["gross_final_within_near"] == 1.0 and j["association_labels"] >= 1
    assert 0.0 <= j["association_right"] <= 1.0
