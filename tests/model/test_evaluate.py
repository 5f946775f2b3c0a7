"""plans-eval: the metrics against hand computations and brute force, and a tiny end-to-end report."""

import json

import numpy as np
import pytest
import torch

from model.checkpoint import save_checkpoint
from model.evaluate import main
from model.metrics.driving import candidate_metrics, previous_pose
from model.metrics.measures import auroc, iou
from model.metrics.selection import candidate_tables, selection_metrics
from model.presets import PlanS, preset_for
from tests.model.world_fixtures import tiny_resworld, tiny_wote


def test_auroc_matches_hand_values_and_the_pairwise_definition():
    assert auroc(np.array([0.1, 0.4, 0.35, 0.8]), np.array([0, 0, 1, 1])) == pytest.approx(0.75)
    assert auroc(np.array([0.5, 0.5]), np.array([0, 1])) == pytest.approx(0.5)  # a tie counts one half
    rng = np.random.default_rng(0)
    s, y = rng.integers(0, 5, 300).astype(float), rng.random(300) < 0.3  # many ties
    pos, neg = s[y], s[~y]
    ref = ((pos[:, None] > neg[None]).sum() + 0.5 * (pos[:, None] == neg[None]).sum()) / (len(pos) * len(neg))
    assert auroc(s, y) == pytest.approx(ref)
    assert np.isnan(auroc(np.ones(3), np.zeros(3)))


def test_iou_by_hand():
    assert iou(np.array([0.9, 0.6, 0.2, 0.1]), np.array([1, 0, 1, 0])) == pytest.approx(1 / 3)


def test_a_selection_reads_its_anchors_row_of_the_driving_metrics():
    cfg = tiny_wote()
    b, samples = preset_for(cfg).world().batch((1, 0, 0), 3)
    tables, _ = candidate_tables(samples, b["anchors"], cfg.dt)
    idx = np.array([0, 5, 17])
    m = selection_metrics(tables, idx, samples, b["anchors"])
    for j, (s, i) in enumerate(zip(samples, idx, strict=True)):
        traj = b["anchors"][j, i].double().numpy()
        direct = candidate_metrics(s.scene, traj[None], previous_pose(s.history), cfg.dt)
        assert m["no_at_fault_collisions"][j] == direct["no_at_fault_collisions"][0]
        assert m["progress_m"][j] == direct["progress_m"][0]
        assert m["collision"][j] == float(direct["no_at_fault_collisions"][0] < 1.0)
        assert m["l2"][j] == pytest.approx(np.linalg.norm(traj - s.expert, axis=-1).mean())


@pytest.mark.parametrize("make_cfg", [tiny_wote, tiny_resworld])
def test_report_files_and_goal_entries(tmp_path, make_cfg):
    torch.manual_seed(0)
    cfg = make_cfg()
    ckpt = save_checkpoint(PlanS(cfg), tmp_path / "m.safetensors")
    args = ["--checkpoint", str(ckpt), "--out", str(tmp_path / "rep"), "--scenes", "3", "--batch-size", "3"]
    if cfg.name == "resworld":
        args += ["--variant", f"none={ckpt}"]
    main(args)
    report = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert report["world"].startswith("synthetic")
    assert set(report["maps"]["learned"]) == {"dynamic", "offroad", "static", "drivability"}
    assert {"auroc_every_channel", "style_order", "drivability_change"} <= set(report["goals"])
    figures = ["styles.png", "anchors.png" if cfg.name == "wote" else "waypoints.png"]
    assert all((tmp_path / "rep" / f).stat().st_size > 1000 for f in figures)
    if cfg.name == "wote":
        assert {"native", "learned", "rule", "residual", "learned, lambda=2"} <= set(report["planning"])
    else:
        assert {"both", "none", "host plan"} <= set(report["planning"])
        assert "l2_3s" in report["planning"]["both"]
