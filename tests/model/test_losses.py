"""Losses against hand-written float64 formulas."""

import numpy as np
import torch

from model.losses import anchor_loss, cost_loss, nearest_anchor, waypoint_loss


def test_cost_loss_is_sum_over_channels_of_mean_bce():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 4, 5, 3, generator=g) * 3
    gt = torch.rand(2, 4, 5, 3, generator=g)
    x, y = logits.double().numpy(), gt.double().numpy()
    bce = np.logaddexp(0, x) - x * y  # -[y log s(x) + (1-y) log(1 - s(x))]
    ref = sum(bce[:, k].mean() for k in range(4))
    assert abs(cost_loss(logits, gt).item() - ref) < 1e-5


def test_nearest_anchor_and_anchor_ce():
    anchors = torch.tensor(
        [[[[0.0, 0.0], [1.0, 0.0]], [[0.0, 1.0], [1.0, 1.0]], [[0.0, 3.0], [0.0, 3.0]]]]
    )  # (1, 3, 2, 2)
    expert = torch.tensor([[[0.1, 0.9], [1.0, 1.2]]])
    assert nearest_anchor(anchors, expert).tolist() == [1]
    scores = torch.tensor([[0.0, 2.0, -1.0]])
    ref = -(2.0 - np.log(np.exp(0.0) + np.exp(2.0) + np.exp(-1.0)))
    assert abs(anchor_loss(scores, torch.tensor([1])).item() - ref) < 1e-6


def test_waypoint_loss_is_mean_euclidean_distance():
    pred = torch.tensor([[[0.0, 0.0], [3.0, 4.0]]])
    expert = torch.tensor([[[0.0, 0.0, 9.0], [0.0, 0.0, 9.0]]])  # heading column ignored
    assert waypoint_loss(pred, expert).item() == 2.5
