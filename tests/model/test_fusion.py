"""anchor_cost and fuse_rewards against the float64 NumPy reference (its own bilinear interpolation)."""

import numpy as np
import torch

from model.config import WoteConfig
from model.fusion import anchor_cost, fuse_rewards
from tests.model.reference import anchor_cost_np, fuse_np


def _cfg() -> WoteConfig:
    return WoteConfig(grid_h=12, grid_w=10, x_min=0.0, x_max=24.0, y_min=-10.0, y_max=10.0)


def test_anchor_cost_matches_float64_reference_inside_and_outside_the_grid():
    cfg = _cfg()
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 4, cfg.grid_h, cfg.grid_w, generator=g)
    # points spread beyond the extent on every side, so some corners and whole points fall outside
    x = torch.empty(2, 5, 6).uniform_(-3.0, 27.0, generator=g)
    y = torch.empty(2, 5, 6).uniform_(-13.0, 13.0, generator=g)
    psi = torch.randn(2, 5, 6, generator=g)  # heading column: must be ignored
    anchors = torch.stack([x, y, psi], dim=-1)
    got = anchor_cost(logits, anchors, cfg)
    ref = anchor_cost_np(
        logits.double().numpy(), anchors.double().numpy(), (cfg.x_min, cfg.x_max, cfg.y_min, cfg.y_max)
    )
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-5, atol=1e-5)
    assert torch.equal(got, anchor_cost(logits, anchors[..., :2], cfg))


def test_point_far_outside_adds_no_cost():
    cfg = _cfg()
    logits = torch.full((1, 4, cfg.grid_h, cfg.grid_w), 5.0)
    anchors = torch.tensor([[[[100.0, 0.0], [-50.0, 40.0]]]])
    assert anchor_cost(logits, anchors, cfg).item() == 0.0


def test_channel_weights_sign_drivability_negative():
    cfg = _cfg()
    logits = torch.zeros(1, 4, cfg.grid_h, cfg.grid_w)
    logits[:, 3] = 2.0  # only drivability set
    anchors = torch.tensor([[[[12.0, 0.0]]]])
    assert anchor_cost(logits, anchors, cfg).item() == -2.0


def test_fuse_rewards_matches_reference_with_per_sample_lambda():
    g = torch.Generator().manual_seed(1)
    scores = torch.randn(3, 7, generator=g)
    cost = torch.randn(3, 7, generator=g) * 8
    lam = torch.tensor([0.0, 1.0, 2.5])
    got = fuse_rewards(scores, cost, lam)
    np.testing.assert_allclose(
        got.numpy(), fuse_np(scores.double().numpy(), cost.double().numpy(), lam.numpy()), rtol=1e-6, atol=1e-6
    )
    assert torch.equal(got[0], scores[0])  # lambda 0 leaves the native score untouched
    np.testing.assert_allclose(
        fuse_rewards(scores, cost, 2.5).numpy(), fuse_np(scores.numpy(), cost.numpy(), [2.5]), rtol=1e-6, atol=1e-6
    )


def test_fuse_rewards_clamps_at_log_eps_for_large_cost():
    scores = torch.zeros(1, 3)
    cost = torch.tensor([[20.0, 1e4, float(np.log(1e6 - 1))]])
    got = fuse_rewards(scores, cost, 1.0)
    assert torch.all(torch.isfinite(got))
    np.testing.assert_allclose(got[0, :2].numpy(), np.log(1e-6), rtol=1e-6)
    # just below the clamp: log(1 - sigmoid(c)) = -log(1 + e^c) = -log(1e6), which equals log(eps) itself
    np.testing.assert_allclose(got[0, 2].item(), np.log(1e-6), rtol=1e-5)


def test_fuse_rewards_penalty_is_non_positive_and_monotone():
    cost = torch.linspace(-10, 10, 101).view(1, -1)
    pen = fuse_rewards(torch.zeros_like(cost), cost, 1.0)[0]
    assert torch.all(pen <= 0) and torch.all(pen[1:] <= pen[:-1])
