"""The evaluation's shared figure pieces (matplotlib, imported only when a figure is drawn): a map in the ego
frame and the four channels under each style. Each preset draws its own planning figure (model.presets)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from model.config import PlanSConfig
from model.contract import CHANNELS


def most_crowded(kept: dict) -> int:
    """Index of the kept scene with the most agents: the one the figures show."""
    return int(np.argmax([len(s.scene.boxes) for s in kept["samples"]]))


def show_map(ax, image: np.ndarray, cfg: PlanSConfig, title: str, cmap: str = "magma") -> None:
    """A (H, W) map in the ego frame: x up, y to the left."""
    extent = (cfg.y_min, cfg.y_max, cfg.x_min, cfg.x_max)
    ax.imshow(image, origin="lower", extent=extent, cmap=cmap, vmin=0.0, vmax=1.0, aspect="equal")
    ax.set_xlim(cfg.y_max, cfg.y_min)
    ax.set_title(title, fontsize=8)
    ax.tick_params(labelsize=6)


def figure_styles(rows: dict[str, np.ndarray], cfg: PlanSConfig, title: str, path: Path) -> None:
    """One row of the four channels per named (4, H, W) map: the ground truth and the three styles."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(rows), 4, figsize=(10, 2.6 * len(rows)))
    for r, (name, maps) in enumerate(rows.items()):
        for k, channel in enumerate(CHANNELS):
            show_map(axes[r, k], maps[k], cfg, f"{name}: {channel}")
    fig.suptitle(title, fontsize=9)
    save_figure(fig, path)


def save_figure(fig, path: Path) -> None:
    """Lay out, write and close a figure."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
