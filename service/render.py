"""A PNG of the four cost channels with the trajectories drawn on them, coloured by fused score (Pillow)."""
from __future__ import annotations

import io
from typing import Any

import numpy as np
from PIL import Image, ImageDraw

from service.metrics import CHANNELS

PANEL_PX = 256  # each channel panel is drawn at least this big
BEST_COLOUR = (255, 255, 255)
LABEL_COLOUR = (255, 255, 255)


def colormap(values: np.ndarray, name: str) -> np.ndarray:
    """Values in [0, 1] -> (..., 3) uint8 RGB through a matplotlib colormap (imported only here)."""
    from matplotlib import colormaps

    return (np.asarray(colormaps[name](np.clip(values, 0.0, 1.0)))[..., :3] * 255).astype(np.uint8)


def to_pixels(xy: np.ndarray, cfg: dict[str, Any], scale: float) -> np.ndarray:
    """Ego-frame metres (..., 2) -> panel pixels (u, v): x forward is up, y left is left."""
    u = (cfg["y_max"] - xy[..., 1]) / (cfg["y_max"] - cfg["y_min"]) * cfg["grid_w"] * scale
    v = (cfg["x_max"] - xy[..., 0]) / (cfg["x_max"] - cfg["x_min"]) * cfg["grid_h"] * scale
    return np.stack([u, v], axis=-1)


def panel(channel: np.ndarray, scale: int) -> Image.Image:
    """One (H, W) cost channel as an image oriented like `to_pixels` (row i along x, column j along y)."""
    rgb = colormap(channel[::-1, ::-1], "viridis")  # x up, y to the left
    return Image.fromarray(rgb).resize((rgb.shape[1] * scale, rgb.shape[0] * scale), Image.NEAREST)


def render_png(cost_map: np.ndarray, trajectories: np.ndarray, scores: np.ndarray | None, best: int, cfg: dict[str, Any]) -> bytes:
    """cost_map (4, H, W), trajectories (N, T, 2) metres, scores (N,) or None -> PNG bytes, 2x2 panels."""
    h, w = cost_map.shape[1:]
    scale = max(1, int(np.ceil(PANEL_PX / max(h, w))))
    order = np.argsort(scores) if scores is not None else np.arange(len(trajectories))  # best drawn last
    if scores is not None:
        span = float(scores.max() - scores.min()) or 1.0
        colours = colormap((scores - scores.min()) / span, "plasma")
    else:
        colours = np.tile(np.array(BEST_COLOUR, np.uint8), (len(trajectories), 1))
    pixels = to_pixels(trajectories, cfg, scale)  # (N, T, 2)
    canvas = Image.new("RGB", (2 * w * scale, 2 * h * scale))
    for k, name in enumerate(CHANNELS):
        img = panel(cost_map[k], scale)
        draw = ImageDraw.Draw(img)
        for n in order:
            line = [tuple(p) for p in pixels[n]]
            wide = n == best
            draw.line(line, fill=BEST_COLOUR if wide else tuple(int(c) for c in colours[n]), width=3 if wide else 1)
        draw.text((4, 4), name, fill=LABEL_COLOUR)
        canvas.paste(img, ((k % 2) * w * scale, (k // 2) * h * scale))
    out = io.BytesIO()
    canvas.save(out, format="PNG")
    return out.getvalue()
