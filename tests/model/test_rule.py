"""Rule cost on a hand-drawn semantic raster."""

import numpy as np
import torch

from model.config import WoteConfig
from model.rule import RULE_CLIP, class_masks, gaussian_blur, rule_cost_logits

BG, ROAD, WALK, CENTER, STATIC, VEHICLE, PED, EGO = range(8)


def _scene(h: int = 16, w: int = 16) -> torch.Tensor:
    """Road in columns 4..11 with a centerline at column 8, walkways outside, a parked car and a vehicle."""
    s = torch.full((h, w), WALK, dtype=torch.uint8)
    s[:, 4:12] = ROAD
    s[:, 8] = CENTER
    s[2:4, 5:7] = VEHICLE
    s[12:14, 9:11] = STATIC
    return s.unsqueeze(0)


def test_class_masks_follow_the_contract_class_map():
    m = class_masks(_scene())[0]  # (4, H, W)
    dyn, off, sta, drv = m
    assert dyn[2, 5] == 1 and dyn[0, 0] == 0
    assert off[0, 0] == 1 and off[0, 6] == 0 and off[0, 8] == 0  # walkway off-road; road, centerline on
    assert off[2, 5] == 1 and off[12, 9] == 1  # vehicles and obstacles are not road surface either
    assert sta[12, 9] == 1 and sta[2, 5] == 0
    assert drv[:, 8].sum() == 16 and drv[:, 7].sum() == 0


def test_rule_logits_are_high_in_the_right_channel_and_cells():
    cfg = WoteConfig(grid_h=16, grid_w=16)
    p = torch.sigmoid(rule_cost_logits(_scene(), cfg, sigma=0.7))[0]  # (4, H, W)
    dyn, off, sta, drv = p
    assert dyn[2:4, 5:7].min() > 0.4 and dyn[10, 2] < 0.02
    assert off[:, 0].min() > 0.95 and off[6, 6] < 0.05
    assert sta[12:14, 9:11].min() > 0.4 and sta[3, 5] < 0.02
    assert drv[6, 8] > 0.4 and drv[6, 4] < 0.02


def test_rule_logits_are_clipped():
    cfg = WoteConfig(grid_h=16, grid_w=16)
    logits = rule_cost_logits(_scene(), cfg)
    bound = float(np.log((1 - RULE_CLIP) / RULE_CLIP))
    assert logits.abs().max() <= bound + 1e-5 and torch.isclose(logits.max(), torch.tensor(bound), atol=1e-5)


def test_semantic_at_twice_the_resolution_resamples_to_the_cost_grid():
    cfg = WoteConfig(grid_h=16, grid_w=16)
    fine = _scene().repeat_interleave(2, dim=1).repeat_interleave(2, dim=2)  # (1, 32, 32), same extent
    np.testing.assert_allclose(rule_cost_logits(fine, cfg).numpy(), rule_cost_logits(_scene(), cfg).numpy(), atol=1e-5)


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
