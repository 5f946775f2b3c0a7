"""Tiny preset configs shared by the world, data, train and evaluate tests."""

from __future__ import annotations

from model.config import ResWorldConfig, WoteConfig

TINY_WOTE = dict(grid_h=16, grid_w=16, bev_channels=8, semantic_h=32, semantic_w=32, film_hidden=8, decoder_hidden=8)
TINY_RESWORLD = dict(
    grid_h=20,
    grid_w=20,
    prior_grid=10,
    bev_channels=16,
    style_dim=8,
    query_dim=16,
    ffn_hidden=16,
    deform_heads=4,
    prior_heads=2,
    film_hidden=8,
    decoder_hidden=8,
    history_len=4,
    refine_layers=1,
)


def tiny_wote(**kw) -> WoteConfig:
    return WoteConfig(**{**TINY_WOTE, **kw})


def tiny_resworld(**kw) -> ResWorldConfig:
    return ResWorldConfig(**{**TINY_RESWORLD, **kw})
