"""End-to-end run of the Table-1 experiment on a tiny synthetic dataset (slow: minutes)."""

import dataclasses
import json

import numpy as np
import pytest

from configs import detector as detector_configs
from configs import single_view
from experiments.single_view import (
    modality_pictorial,
    parse_setting,
    setting_decoding,
    setting_limbs,
    setting_name,
    setting_options,
)
from experiments.table1_report import format_table, pck_row
from mvpose_jax import evaluate


def test_setting_names_and_rows():
    assert parse_setting("3dps:rgb") == ("3dps", "rgb")
    assert setting_name("2dps:depth") == "Deep2DPS (Depth)"
    with pytest.raises(ValueError, match="mode"):
        parse_setting("4dps:rgb")
    with pytest.raises(ValueError, match="modality"):
        parse_setting("3dps:ir")
    with pytest.raises(ValueError, match="<mode>:<modality>"):
        parse_setting("3dps")
    assert parse_setting("3dps:rgbd:nms") == ("3dps", "rgbd")
    assert setting_decoding("3dps:rgbd:nms") == "nms" and setting_decoding("3dps:rgbd") is None
    assert setting_name("3dps:rgbd:exclusive") == "Deep3DPS (RGB-D, exclusive)"
    for bad in (
        "3dps:rgbd:greedy",
        "3dps:rgbd:nms:exclusive",
        "3dps:rgbd:nolimb:nolimb",
        "3dps:rgbd:nolimb:truthlimb",
    ):
        with pytest.raises(ValueError, match="options after the modality"):
            parse_setting(bad)
    assert setting_options("3dps:rgbd:nolimb") == (None, False)
    assert setting_options("3dps:rgbd:nolimb:nms") == ("nms", False)
    assert setting_options("3dps:rgbd") == (None, True)
    assert setting_name("3dps:rgbd:nolimb") == "Deep3DPS (RGB-D, no limb term)"
    assert setting_options("3dps:rgbd:truthlimb:nms") == ("nms", True)
    assert setting_limbs("3dps:rgbd") == "detector" and setting_limbs("3dps:rgbd:nolimb") is None
    assert setting_limbs("3dps:rgbd:truthlimb") == "truth"
    assert setting_name("3dps:rgbd:truthlimb") == "Deep3DPS (RGB-D, truth limb fields)"
    row = pck_row({"Head": 90.0, "Shou": 80.0, "Elbo": 70.0, "Wris": 60.0, "Hip": 50.0})
    assert row["Avg"] == pytest.approx(70.0) and row["Shld"] == 80.0
    assert "Deep3DPS" in format_table({"Deep3DPS (RGB)": row}, "t")
    with pytest.raises(ValueError, match="no group Hip"):
        pck_row({"Head": 1.0, "Shou": 1.0, "Elbo": 1.0, "Wris": 1.0})


def test_pictorial_config_per_modality():
    cfg = single_view.get_config("corpus")
    base = modality_pictorial(cfg, "rgb")
    assert base.num_candidates == cfg.pictorial.num_candidates == 12
    assert modality_pictorial(cfg, "depth") == base
    rgbd = modality_pictorial(cfg, "rgbd")
    assert rgbd.num_candidates == 8
    assert rgbd == dataclasses.replace(base, num_candidates=8)
    cfg.pictorial_by_modality = {"ir": {"num_candidates": 4}}
    with pytest.raises(ValueError, match=r"unknown modalities \['ir'\]"):
        modality_pictorial(cfg, "rgb")
    cfg.pictorial_by_modality = {"rgb": {"num_candidate": 4}}
    with pytest.raises(ValueError, match=r"pictorial_by_modality.rgb: .*num_candidate"):
        modality_pictorial(cfg, "rgb")
    with pytest.raises(ValueError, match=r"pictorial_by_modality.rgb: "):
        modality_pictorial(cfg, "depth")  # every override is checked
    cfg.pictorial_by_modality = {"rgbd": {"num_candidates": 0}}
    with pytest.raises(ValueError, match=r"pictorial_by_modality.rgbd: .*num_candidates"):
        modality_pictorial(cfg, "rgb")
    cfg.pictorial_by_modality = {}
    assert modality_pictorial(cfg, "rgbd") == base


@pytest.mark.slow
def test_table1_smoke_end_to_end(tmp_path):
    from experiments.single_view import run_table1
    from mvpose_jax import detector
    from mvpose_jax.pictorial import load_params

    dcfg = detector_configs.get_config("smoke")
    dcfg.model.limb_fields = True  # the limb term on, and off in the ":nolimb" setting
    model = detector.create_detector(dcfg)
    model.eval()
    detector.export_detector(model, dcfg, tmp_path / "det")
    cfg = single_view.get_config("smoke")
    cfg.data.synthetic.frames = 4
    cfg.detectors.rgbd = str(tmp_path / "det")
    # ":truthlimb" after the shipped setting: it must not overwrite what was shipped
    cfg.settings = (
        "3dps:rgbd",
        "argmax:rgbd",
        "3dps:rgbd:nms",
        "3dps:rgbd:nolimb",
        "3dps:rgbd:truthlimb",
    )
    cfg.eval.compare = (("3dps:rgbd", "3dps:rgbd:nolimb"),)
    cfg.train.steps = 3
    cfg.ship_dir = str(tmp_path / "ship")
    metrics = run_table1(cfg, tmp_path / "work")
    assert set(metrics["table1"]) == {
        "Deep3DPS (RGB-D)",
        "Argmax (RGB-D)",
        "Deep3DPS (RGB-D, nms)",
        "Deep3DPS (RGB-D, no limb term)",
        "Deep3DPS (RGB-D, truth limb fields)",
    }
    assert "Deep3DPS (RGB-D) - Deep3DPS (RGB-D, no limb term)" in metrics["differences"]
    limb_w = metrics["settings"]
    assert np.any(np.asarray(limb_w["Deep3DPS (RGB-D)"]["weights"]["limb"]) != 0)
    assert not np.any(np.asarray(limb_w["Deep3DPS (RGB-D, no limb term)"]["weights"]["limb"]))
    assert 0.0 <= metrics["settings"]["Deep3DPS (RGB-D)"]["val_pck"]["Avg"] <= 100.0
    fail = metrics["settings"]["Deep3DPS (RGB-D)"]["failures"]
    assert sum(fail["outcomes"].values()) == pytest.approx(1.0)
    assert "loses its points" in (tmp_path / "work" / "table.txt").read_text()
    sweep = metrics["candidate_sweep_val"]["rgbd"]
    assert list(sweep) == ["K=12, min_score=0.05"]
    assert 0.0 <= sweep["K=12, min_score=0.05"]["Avg"] <= 100.0
    ceilings = metrics["ceilings"]["table"]
    assert len(ceilings) == 2 and all(0.0 <= r["Avg"] <= 100.0 for r in ceilings.values())
    truth_fail = metrics["ceilings"]["truth_failures"]
    assert set(truth_fail) == set(evaluate.TRUTH_ORDERS)
    for f in truth_fail.values():  # the truth is always its own skeleton
        assert f["neighbour_causes"]["no own skeleton"] == 0.0
    assert "truth's own skeletons lose" in (tmp_path / "work" / "table.txt").read_text()
    assert "PCK by person size" in (tmp_path / "work" / "table.txt").read_text()
    by_size = metrics["by_size"]
    assert set(by_size) == set(metrics["table1"]) | set(ceilings)
    persons = metrics["data"]["test_persons"]
    assert all(sum(b["persons"] for b in bins) == persons for bins in by_size.values())
    for row in metrics["table1"].values():
        assert all(0.0 <= row[g] <= 100.0 for g in ("Head", "Shld", "Elbow", "Wrist", "Hip"))
    saved = json.loads((tmp_path / "work" / "metrics.json").read_text())
    assert saved["data"]["test_frames"] == 2 and saved["data"]["test_persons"] > 0
    for iv in saved["intervals"].values():
        for est, lo, hi in iv.values():
            assert lo <= est <= hi
    assert (tmp_path / "work" / "table.txt").exists()
    assert (tmp_path / "work" / "precision_recall.png").exists()
    assert (tmp_path / "work" / "worst_views.png").exists()
    params, meta = load_params(tmp_path / "ship" / "pictorial_rgbd")
    assert params.trained and meta["setting"] == "3dps:rgbd" and params.limb_on
    op = meta["operating_point"]
    assert params.config.threshold == pytest.approx(op["threshold"])
    assert params.config.max_people == op["max_per_image"]
    assert np.all(np.isfinite(np.asarray(params.w)))
