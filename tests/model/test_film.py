"""Dual AdaFiLM: the fixed channel split and identity at initialisation."""

import torch

from model.film import DualAdaFiLM


def _randomised(c: int = 8) -> DualAdaFiLM:
    torch.manual_seed(0)
    film = DualAdaFiLM(channels=c, style_dim=2, ego_dim=3, hidden=16)
    for p in film.parameters():  # leave the identity start so both MLPs actually respond
        torch.nn.init.normal_(p, std=0.5)
    return film


def test_identity_at_initialisation():
    film = DualAdaFiLM(channels=8, style_dim=2, ego_dim=3, hidden=16)
    bev = torch.randn(3, 8, 5, 4)
    assert torch.equal(film(bev, torch.rand(3, 2), torch.randn(3, 3)), bev)


def test_style_changes_only_first_half_and_ego_only_second_half():
    film = _randomised()
    bev, s, e = torch.randn(2, 8, 5, 4), torch.rand(2, 2), torch.randn(2, 3)
    base = film(bev, s, e)
    by_style = film(bev, s + 0.7, e) - base
    by_ego = film(bev, s, e + 0.7) - base
    assert by_style[:, :4].abs().amax() > 1e-3 and torch.equal(by_style[:, 4:], torch.zeros_like(by_style[:, 4:]))
    assert by_ego[:, 4:].abs().amax() > 1e-3 and torch.equal(by_ego[:, :4], torch.zeros_like(by_ego[:, :4]))


def test_modulation_is_affine_per_channel_broadcast_over_space():
    """F~_c = gamma_c F_c + beta_c with one (gamma, beta) per channel and sample, the same at every cell."""
    film = _randomised()
    bev, s, e = torch.randn(2, 8, 5, 4), torch.rand(2, 2), torch.randn(2, 3)
    zero, one = film(torch.zeros_like(bev), s, e), film(torch.ones_like(bev), s, e)
    beta, gamma = zero, one - zero
    assert torch.allclose(gamma, gamma[..., :1, :1].expand_as(gamma))  # constant over H, W
    assert torch.allclose(film(bev, s, e), gamma * bev + beta, atol=1e-6)
