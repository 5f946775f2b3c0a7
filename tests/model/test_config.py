"""Grid helpers against hand-computed cell centres and grid_sample conventions."""

import pytest
import torch

from model.config import PRESETS, ResWorldConfig, WoteConfig, cell_centers, config_from_dict, metric_to_grid, sample_map


def test_wote_cell_centres_by_hand():
    xs, ys = cell_centers(WoteConfig())
    # 32 m over 64 rows: 0.5 m cells, first centre 0.25 m; 64 m over 64 columns: 1 m cells from -32.
    assert xs[0].item() == 0.25 and xs[-1].item() == 31.75
    assert ys[0].item() == -31.5 and ys[-1].item() == 31.5


def test_resworld_cell_centres_by_hand():
    xs, ys = cell_centers(ResWorldConfig())
    # 60 m over 200 rows: 0.3 m; 30 m over 200 columns: 0.15 m.
    assert xs[0].item() == pytest.approx(-29.85, abs=1e-5) and xs[100].item() == pytest.approx(0.15, abs=1e-5)
    assert ys[0].item() == pytest.approx(-14.925, abs=1e-5) and ys[-1].item() == pytest.approx(14.925, abs=1e-5)


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_cell_centre_samples_its_own_cell(preset):
    """Sampling a map at a cell's metric centre returns exactly that cell: rows <- x, columns <- y."""
    cfg = PRESETS[preset](grid_h=20, grid_w=10) if preset == "wote" else PRESETS[preset](grid_h=50, grid_w=50)
    xs, ys = cell_centers(cfg)
    grid = torch.randn(1, 1, cfg.grid_h, cfg.grid_w)
    i, j = 7, 3
    pt = torch.tensor([[[[xs[i], ys[j]]]]])
    assert sample_map(grid, pt, cfg).item() == pytest.approx(grid[0, 0, i, j].item(), abs=1e-5)


def test_metric_to_grid_corners():
    cfg = WoteConfig()
    g = metric_to_grid(torch.tensor([[0.0, -32.0], [32.0, 32.0], [16.0, 0.0]]), cfg)
    assert torch.equal(g, torch.tensor([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0]]))  # (width<-y, height<-x)


def test_config_roundtrip_through_dict():
    for cls in PRESETS.values():
        cfg = cls()
        assert config_from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown preset"):
        config_from_dict({"preset": "nope"})
