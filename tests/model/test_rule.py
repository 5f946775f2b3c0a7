"""Rule cost on hand-drawn semantic rasters: the configuration-space dilation against a brute-force overlap test,
the lane corridor and the road's erosion against hand counts, and the exported graph against torch."""

import dataclasses

import numpy as np
import onnxruntime as ort
import pytest
import torch

from export.onnx_export import export_graph, preset_metadata
from model.config import WoteConfig
from model.presets import PlanS
from model.rule import RULE_CLIP, class_masks, configuration_space, gaussian_blur, reach_cells, rule_cost_logits
from model.rule import rule_cost_map as rule_map

BG, ROAD, WALK, CENTER, STATIC, VEHICLE, PED, EGO = range(8)

# 16 x 16 cells of 0.5 m over x in [0, 8), y in [-4, 4); the rule's fine grid is the cost grid itself (factor 1)
UNIT = WoteConfig(
    grid_h=16,
    grid_w=16,
    x_min=0.0,
    x_max=8.0,
    y_min=-4.0,
    y_max=4.0,
    rule_cell_m=0.5,
    rule_sigma=0.0,
    rule_half_length=1.0,
    rule_half_width=0.6,
    rule_margin_dynamic=0.3,
    rule_margin_offroad=0.0,
    rule_margin_static=0.8,
    rule_lane_half_width=1.0,
)


def _scene(h: int = 16, w: int = 16) -> torch.Tensor:
    """Road in columns 4..11 with a centreline at column 8, walkways outside, a vehicle, a pedestrian, a static
    obstacle and the ego at the origin."""
    s = torch.full((h, w), WALK, dtype=torch.uint8)
    s[:, 4:12] = ROAD
    s[:, 8] = CENTER
    s[2:4, 5:7] = VEHICLE
    s[7, 10] = PED
    s[12:14, 9:11] = STATIC
    s[0:2, 7:9] = EGO
    return s.unsqueeze(0)


def _centres(cfg: WoteConfig, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    xs = cfg.x_min + (np.arange(h) + 0.5) * (cfg.x_max - cfg.x_min) / h
    ys = cfg.y_min + (np.arange(w) + 0.5) * (cfg.y_max - cfg.y_min) / w
    return np.meshgrid(xs, ys, indexing="ij")


def box_overlaps(mask: np.ndarray, cfg: WoteConfig, half_x: float, half_y: float) -> np.ndarray:
    """Brute force: 1 where a box of half extents (half_x, half_y) m centred on the cell centre shares an area with
    some cell of `mask` (h, w), each cell a rectangle of the grid's cell size."""
    h, w = mask.shape
    x, y = _centres(cfg, h, w)
    cx, cy = (cfg.x_max - cfg.x_min) / h, (cfg.y_max - cfg.y_min) / w
    qx, qy = x[mask > 0], y[mask > 0]  # the mask's cells
    near_x = np.abs(x[..., None] - qx) < half_x + cx / 2
    near_y = np.abs(y[..., None] - qy) < half_y + cy / 2
    return (near_x & near_y).any(axis=-1).astype(np.float32)


def reference_map(semantic: np.ndarray, cfg: WoteConfig) -> np.ndarray:
    """The rule's four channels on the raster's own grid, from box_overlaps of the contract's class masks."""
    dyn, sta, route = (np.isin(semantic, ids) for ids in ((VEHICLE, PED), (STATIC,), (CENTER,)))
    off = ~np.isin(semantic, (ROAD, CENTER))  # CONTRACT.md: offroad = not {1, 3}
    hl, hw = cfg.rule_half_length, cfg.rule_half_width
    return np.stack(
        [
            box_overlaps(dyn, cfg, hl, hw + cfg.rule_margin_dynamic),
            box_overlaps(off, cfg, hl, hw + cfg.rule_margin_offroad),
            box_overlaps(sta, cfg, hl, hw + cfg.rule_margin_static),
            box_overlaps(route, cfg, 0.0, cfg.rule_lane_half_width),  # lateral only: the same row
        ]
    )


def test_class_masks_follow_the_class_map():
    dyn, off, sta, route = class_masks(_scene())[0]  # (H, W) each
    assert dyn[2, 5] == 1 and dyn[7, 10] == 1 and dyn[12, 9] == 0 and dyn[0, 0] == 0
    assert off[5, 0] == 1 and off[5, 6] == 0 and off[5, 8] == 0  # walkway is off the road; road, centreline on it
    assert off[2, 5] == 1 and off[12, 9] == 1 and off[0, 7] == 1  # CONTRACT.md: not {road, centreline}, objects too
    assert sta[12, 9] == 1 and sta[2, 5] == 0
    assert route[:, 8].sum() == 14 and route[:, 7].sum() == 0  # the ego hides two cells of the stripe


@pytest.mark.parametrize(
    "reach,cell,expected",
    [(2.3, 0.25, 9), (0.95, 0.25, 4), (1.0, 0.5, 2), (0.375, 0.25, 1), (0.0, 0.25, 0), (0.1, 1.0, 0)],
)
def test_reach_cells_counts_the_cells_a_segment_overlaps(reach, cell, expected):
    # by hand: cell k (centre k * cell away, square of side cell) is entered when k * cell < reach + cell / 2;
    # 0.375 m at 0.25 m reaches exactly the edge of cell 2, which only touches
    assert reach_cells(reach, cell) == expected


def test_configuration_space_matches_a_brute_force_box_overlap_test():
    semantic = _scene()
    ref = reference_map(semantic[0].numpy(), UNIT)
    assert 0 < ref.mean() < 1 and all(0 < ref[k].sum() < ref[k].size for k in range(4))  # something to compare
    np.testing.assert_array_equal(rule_map(semantic, UNIT)[0].numpy(), ref)


def test_each_cost_cell_is_the_share_of_its_fine_cells_in_configuration_space():
    coarse = dataclasses.replace(UNIT, grid_h=8, grid_w=8)  # 1 m cells over the same extent: 2 x 2 fine cells
    assert coarse.rule_factor == (2, 2)
    semantic = _scene()  # at the fine grid's resolution
    ref = reference_map(semantic[0].numpy(), UNIT).reshape(4, 8, 2, 8, 2).mean(axis=(2, 4))
    np.testing.assert_allclose(rule_map(semantic, coarse)[0].numpy(), ref, atol=1e-6)


@pytest.mark.parametrize("lane_half,width", [(1.75, 15), (1.6, 13), (0.1, 1)])
def test_the_corridor_is_the_centreline_widened_by_the_lane_half_width(lane_half, width):
    cfg = WoteConfig(rule_lane_half_width=lane_half)  # fine cells of 0.25 m
    masks = torch.zeros(1, 4, 20, 256)
    masks[0, 3, 4:16, 100] = 1.0  # a one-cell centreline over rows 4..15
    corridor = configuration_space(masks, cfg)[0, 3]
    # by hand: a cell k columns away is in the corridor when k * 0.25 < lane_half + 0.125, both sides and itself
    assert corridor[4:16].sum(dim=1).tolist() == [width] * 12
    assert corridor[4:16, 100 - width // 2 : 101 + width // 2].min() == 1
    assert corridor[:4].sum() == 0 and corridor[16:].sum() == 0  # widened across the lane, not along it


def test_offroad_erodes_the_road_by_the_box_and_objects_count_as_off_road():
    s = torch.full((1, 16, 16), WALK, dtype=torch.uint8)
    s[0, 0:12, 3:13] = ROAD  # rows 0..11, columns 3..12
    road = 1.0 - rule_map(s, UNIT)[0, 1]
    # by hand: the box reaches 2 rows (1.0 m + 0.25 m) and 1 column (0.6 m + 0.25 m) either way; beyond the grid
    # is unknown, not off-road, so the road keeps its rows near x_min
    expected = torch.zeros(16, 16)
    expected[0:10, 4:12] = 1.0
    torch.testing.assert_close(road, expected)
    # CONTRACT.md's offroad is not {road, centreline}: a vehicle (rows 5-6, columns 6-7) and the ego (rows 0-1,
    # columns 7-8) standing on the road take their boxes, grown by the same reach, out of it
    s[0, 5:7, 6:8], s[0, 0:2, 7:9] = VEHICLE, EGO
    expected[3:9, 5:9] = 0.0
    expected[0:4, 6:10] = 0.0
    torch.testing.assert_close(1.0 - rule_map(s, UNIT)[0, 1], expected)


def test_rule_logits_are_the_clipped_logit_of_the_map():
    cfg = dataclasses.replace(UNIT, rule_sigma=0.8)
    m, logits = rule_map(_scene(), cfg), rule_cost_logits(_scene(), cfg)
    bound = float(np.log((1 - RULE_CLIP) / RULE_CLIP))
    assert logits.abs().max() <= bound + 1e-5 and torch.isclose(logits.max(), torch.tensor(bound), atol=1e-5)
    inside = (m > RULE_CLIP) & (m < 1 - RULE_CLIP)
    assert inside.any()
    torch.testing.assert_close(torch.sigmoid(logits[inside]), m[inside])


def test_a_raster_at_twice_the_fine_resolution_gives_the_same_map():
    fine = _scene().repeat_interleave(2, dim=1).repeat_interleave(2, dim=2)  # (1, 32, 32), same extent
    np.testing.assert_allclose(rule_map(fine, UNIT).numpy(), rule_map(_scene(), UNIT).numpy(), atol=1e-6)


def test_gaussian_blur_impulse_response_is_the_sampled_gaussian():
    sigma = 1.2
    x = torch.zeros(1, 1, 21, 21)
    x[0, 0, 10, 10] = 1.0
    got = gaussian_blur(x, sigma)[0, 0].numpy()
    r = int(np.ceil(3 * sigma))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    ref = np.zeros((21, 21))
    ref[10 - r : 11 + r, 10 - r : 11 + r] = np.outer(k, k)
    np.testing.assert_allclose(got, ref, atol=1e-7)
    assert torch.equal(gaussian_blur(x, 0.0), x)


@pytest.mark.parametrize("field", ["rule_margin_static", "rule_half_width", "rule_sigma", "rule_cell_m"])
def test_a_negative_rule_length_is_refused_naming_the_field(field):
    with pytest.raises(ValueError, match=field):
        WoteConfig(**{field: -0.5})


def test_onnxruntime_runs_the_exported_rule_graph_like_torch(tmp_path):
    cfg = WoteConfig(grid_h=16, grid_w=16, bev_channels=8, film_hidden=16, decoder_hidden=8, semantic_h=32)
    model = PlanS(cfg).eval()
    path = export_graph(model, "rule", tmp_path / "rule.onnx", preset_metadata(model))
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    t = torch.arange(1, cfg.horizon + 1, dtype=torch.float32) * cfg.dt
    speeds, lateral = torch.linspace(0.0, 12.0, 6), torch.linspace(-0.3, 0.3, 5)
    anchors = torch.stack(  # (1, 30, T, 2): straight and gently curving, at several speeds
        [torch.stack([v * t, c * t**2], dim=-1) for v in speeds for c in lateral]
    ).unsqueeze(0)
    for size in ((32, 48), (64, 128)):  # the raster's size is dynamic
        semantic = torch.nn.functional.interpolate(_scene()[None].float(), size=size, mode="nearest")[0]
        inputs = {
            "semantic": semantic.to(torch.uint8),
            "anchors": anchors,
            "scores": torch.zeros(1, anchors.shape[1]),
            "lam": torch.ones(1),
        }
        with torch.no_grad():
            want = model.graphs["rule"](**inputs)
        got = dict(zip(want._fields, session.run(None, {k: v.numpy() for k, v in inputs.items()}), strict=True))
        assert want.cost_map.std() > 0.1  # a map with structure, not a constant
        for name in ("cost_logits", "anchor_cost", "fused_scores"):
            np.testing.assert_allclose(got[name], getattr(want, name).numpy(), atol=1e-4, err_msg=name)
        assert got["best_anchor"].tolist() == want.best_anchor.tolist()
