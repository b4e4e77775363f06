"""Tests of the figure helpers: projections against a NumPy pinhole, pixels actually drawn."""

import numpy as np
import pytest

from mvpose_jax import geometry, viz
from mvpose_jax.skeleton import DRAW_EDGES, NUM_JOINTS


def _rig(num_views=3, width=160, height=120):
    cams = []
    for v in range(num_views):
        ang = 2 * np.pi * v / num_views
        eye = (2500 * np.cos(ang), 2500 * np.sin(ang), 2200)
        cams.append(
            geometry.make_camera(
                (140.0, 141.0),
                (79.5, 59.5),
                geometry.look_at(eye, (0, 0, 1000)),
                width=width,
                height=height,
            )
        )
    return geometry.make_rig(cams)


def _person(rng, center=(0.0, 0.0, 1000.0)):
    base = np.array(
        [
            [0, 0, 650],
            [0, 0, 450],
            [-180, 0, 420],
            [180, 0, 420],
            [-130, 0, -50],
            [130, 0, -50],
            [-250, 0, 150],
            [250, 0, 150],
            [-280, 0, -80],
            [280, 0, -80],
        ],
        np.float64,
    )
    return base + np.asarray(center) + rng.normal(0, 20, base.shape)


def _project_np(cam_from_world, focal, principal, pts):
    x = pts @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    return x[..., :2] / x[..., 2:3] * focal + principal, x[..., 2]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_project_skeletons_matches_numpy_pinhole(seed):
    rng = np.random.default_rng(seed)
    rig = _rig()
    joints = np.stack(
        [_person(rng, (rng.uniform(-400, 400), rng.uniform(-400, 400), 0.0)) for _ in range(3)]
    )
    valid = rng.random((3, NUM_JOINTS)) > 0.2
    uv, vis = viz.project_skeletons(rig, joints, valid)
    assert uv.shape == (3, 3, NUM_JOINTS, 2) and vis.shape == (3, 3, NUM_JOINTS)
    for v in range(3):
        T = np.asarray(rig.cameras.cam_from_world[v], np.float64)
        ref, z = _project_np(
            T, np.asarray(rig.cameras.focal[v]), np.asarray(rig.cameras.principal[v]), joints
        )
        np.testing.assert_allclose(uv[v][valid], ref[valid], atol=0.05)
        inside = (
            (ref[..., 0] >= 0)
            & (ref[..., 0] <= 159)
            & (ref[..., 1] >= 0)
            & (ref[..., 1] <= 119)
            & (z > 0)
        )
        np.testing.assert_array_equal(vis[v], inside & valid)


def test_overlay_draws_skeleton_pixels_where_projected():
    rng = np.random.default_rng(3)
    rig = _rig(num_views=2)
    joints = _person(rng)
    uv, vis = viz.project_skeletons(rig, joints)
    assert vis.all()
    images = np.zeros((2, 120, 160, 3), np.uint8)
    fig = viz.overlay_views(images, uv, valid=vis, colors=[(1.0, 0.0, 0.0)])
    arr = viz.figure_to_array(fig)
    red = (arr[..., 0] > 200) & (arr[..., 1] < 80) & (arr[..., 2] < 80)
    assert red.sum() > 50
    # Without skeletons nothing is red.
    arr0 = viz.figure_to_array(viz.overlay_views(images))
    red0 = (arr0[..., 0] > 200) & (arr0[..., 1] < 80) & (arr0[..., 2] < 80)
    assert red0.sum() == 0


def test_draw_skeleton_skips_invalid_limbs():
    from matplotlib.figure import Figure

    uv = np.tile(np.array([[10.0, 10.0]]), (NUM_JOINTS, 1)) + np.arange(NUM_JOINTS)[:, None] * 5
    valid = np.ones(NUM_JOINTS, bool)
    valid[3] = False
    fig = Figure()
    ax = fig.add_subplot()
    viz.draw_skeleton_2d(ax, uv, valid)
    limbs = [ln for ln in ax.lines if ln.get_linestyle() == "-"]
    expected = sum(1 for i, j in DRAW_EDGES if valid[i] and valid[j])
    assert len(limbs) == expected


def test_3d_plot_pr_curves_heatmap_and_save(tmp_path):
    rng = np.random.default_rng(4)
    rig = _rig()
    sk = np.stack([_person(rng), _person(rng, (600, 0, 0))])
    fig = viz.plot_skeletons_3d(sk, labels=["a", "b"], styles=["-", "--"], rig=rig)
    p = viz.save_figure(fig, tmp_path / "sub" / "s3d.png")
    assert (tmp_path / "sub" / "s3d.png").stat().st_size > 1000 and p.endswith("s3d.png")
    fig = viz.plot_pr_curves({"x": {"recall": [0, 0.5, 1], "precision": [1, 0.8, 0.5], "ap": 0.7}})
    assert "AP 70.0" in fig.axes[0].get_legend().get_texts()[0].get_text()
    fig = viz.plot_heatmap(
        np.arange(6.0).reshape(2, 3), row_labels=[1, 2], col_labels=["a", "b", "c"], mark_min=True
    )
    viz.save_figure(fig, tmp_path / "h.png")
    fig = viz.plot_curves([1, 2, 3], {"t": [1, 4, 9]}, xlabel="n", ylabel="s", logy=True)
    viz.save_figure(fig, tmp_path / "c.png")
    fig = viz.plot_score_maps(rng.random((NUM_JOINTS, 6, 8)), image=np.zeros((48, 64, 3), np.uint8))
    viz.save_figure(fig, tmp_path / "m.png")
    assert len(list(tmp_path.glob("*.png"))) == 3


def test_depth_to_rgb_marks_missing_black():
    d = np.array([[0, 1000], [2000, 3000]], np.uint16)
    rgb = viz.depth_to_rgb(d)
    assert rgb.shape == (2, 2, 3) and rgb.dtype == np.uint8
    assert (rgb[0, 0] == 0).all() and rgb[1, 1].sum() > 0
    assert not np.array_equal(rgb[0, 1], rgb[1, 1])


def test_bad_input_raises():
    rig = _rig()
    with pytest.raises(ValueError, match="expected joints of shape"):
        viz.project_skeletons(rig, np.zeros((2, 9, 3)))
    with pytest.raises(ValueError, match="valid has shape"):
        viz.project_skeletons(rig, np.zeros((2, NUM_JOINTS, 3)), np.ones((3, NUM_JOINTS)))
    with pytest.raises(ValueError, match="2 images but skeletons for 3 views"):
        viz.overlay_views(np.zeros((2, 4, 4, 3)), [None, None, None])
    with pytest.raises(ValueError, match="no curves"):
        viz.plot_pr_curves({})
    with pytest.raises(ValueError, match="has no 'precision'"):
        viz.plot_pr_curves({"a": {"recall": [0, 1]}})
    with pytest.raises(ValueError, match="3 values for 2 x values"):
        viz.plot_curves([1, 2], {"a": [1, 2, 3]}, xlabel="x", ylabel="y")
    with pytest.raises(ValueError, match="non-empty"):
        viz.plot_heatmap(np.zeros((0, 3)))
    with pytest.raises(ValueError, match="expected \\(H, W\\)"):
        viz.depth_to_rgb(np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="2 skeletons but 1 colors"):
        viz.plot_skeletons_3d(np.zeros((2, NUM_JOINTS, 3)), colors=["r"])
