"""Kinematic style score by hand, the GRU encoder's shape, style dropout's frequency."""

import math

import pytest
import torch

from model.config import ResWorldConfig, WoteConfig
from model.style import GRUStyleEncoder, build_style_encoder, kinematic_style_score, style_dropout


def _history(v, a, psi) -> torch.Tensor:
    v, a, psi = (torch.as_tensor(x, dtype=torch.float32) for x in (v, a, psi))
    zeros = torch.zeros_like(v)
    return torch.stack([zeros, zeros, psi, v, a], dim=-1).unsqueeze(0)  # (1, L, 5)


def test_constant_speed_straight_is_conservative():
    assert torch.equal(kinematic_style_score(_history([8.0] * 6, [0.0] * 6, [0.0] * 6)), torch.zeros(1, 2))


def test_known_acceleration_profile_gives_rms_over_two():
    a = [1.0, -1.0, 1.0, -1.0]  # rms 1 -> s_lon 0.5
    got = kinematic_style_score(_history([5.0] * 4, a, [0.0] * 4))
    assert got[0, 0].item() == pytest.approx(0.5) and got[0, 1].item() == 0.0


def test_lateral_from_yaw_rate_and_speed():
    # psi grows 0.1 rad per 0.5 s at 5 m/s: lat = 5 * 0.2 = 1 m/s^2 at every step -> s_lat 0.5
    psi = [0.0, 0.1, 0.2, 0.3]
    got = kinematic_style_score(_history([5.0] * 4, [0.0] * 4, psi), dt=0.5)
    assert got[0, 1].item() == pytest.approx(0.5, rel=1e-5)


def test_heading_wraps_across_pi():
    psi = [math.pi - 0.05, -math.pi + 0.05]  # a 0.1 rad turn across the branch cut, not 2 pi - 0.1
    got = kinematic_style_score(_history([5.0, 5.0], [0.0, 0.0], psi), dt=0.5)
    assert got[0, 1].item() == pytest.approx(5.0 * 0.1 / 0.5 / 2.0, rel=1e-4)


def test_clipped_to_one():
    got = kinematic_style_score(_history([20.0] * 3, [6.0, -6.0, 6.0], [0.0, 1.0, 2.0]))
    assert torch.equal(got, torch.ones(1, 2))


def test_batched_matches_per_sample():
    h = torch.randn(4, 7, 5)
    rows = torch.cat([kinematic_style_score(h[i : i + 1]) for i in range(4)])
    assert torch.allclose(kinematic_style_score(h), rows)


def test_gru_encoder_shape_and_preset_choice():
    cfg = ResWorldConfig()
    enc = build_style_encoder(cfg)
    assert isinstance(enc, GRUStyleEncoder)
    assert enc(torch.randn(3, 8, 5)).shape == (3, 64)
    assert build_style_encoder(WoteConfig())(torch.randn(2, 4, 5)).shape == (2, 2)


def test_neutral_codes():
    assert torch.equal(WoteConfig().neutral_style, torch.tensor([0.5, 0.5]))
    assert torch.equal(ResWorldConfig().neutral_style, torch.zeros(64))


def test_style_dropout_frequency_near_p_and_never_at_eval():
    torch.manual_seed(0)
    n, p = 20000, 0.1
    style = torch.ones(n, 2)
    neutral = torch.tensor([0.5, 0.5])
    out = style_dropout(style, neutral, p, training=True)
    dropped = (out == neutral).all(dim=1).float().mean().item()
    assert abs(dropped - p) < 4 * math.sqrt(p * (1 - p) / n)  # within 4 standard errors
    kept = out[(out != neutral).any(dim=1)]
    assert torch.equal(kept, torch.ones_like(kept))
    assert torch.equal(style_dropout(style, neutral, p, training=False), style)
