"""A PNG of the four cost channels with the trajectories drawn on them (Pillow only: the serving image has no
matplotlib). Each panel has metre axes in the ego frame (x forward up, y left to the left), its own colour bar
and the ego box; the chosen anchor is white, the native best cyan, the others coloured by fused score; a red
mark on the grid's edge shows where a trajectory leaves the grid.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from functools import cache
from typing import Any

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from service.metrics import CHANNELS

PANEL_PX = 256  # each channel's map is drawn at least this big
FONT_PX, TITLE_PX = 14, 18
MARGIN_LEFT, MARGIN_TOP, MARGIN_BOTTOM = 56, 30, 44  # tick labels, title, y ticks and axis title
BAR_GAP, BAR_W, BAR_LABELS = 10, 14, 40
LEGEND_LINE = 22
EGO_LENGTH_M, EGO_WIDTH_M = 4.5, 1.9  # a passenger car centred on the ego origin (the contract's frame)
BACKGROUND, TEXT = (24, 24, 24), (235, 235, 235)
CHOSEN, NATIVE, EXIT, OUTLINE, EGO = (255, 255, 255), (0, 230, 255), (255, 40, 40), (0, 0, 0), (250, 250, 250)
TICK_STEPS_M = (1, 2, 5, 10, 20, 25, 50, 100)
MAX_TICKS = 6
# Ten evenly spaced colours of each colormap (its published hex stops), interpolated to 256 entries.
STOPS = {
    "viridis": ("440154", "482878", "3e4989", "31688e", "26828e", "1f9e89", "35b779", "6ece58", "b5de2b", "fde725"),
    "plasma": ("0d0887", "46039f", "7201a8", "9c179e", "bd3786", "d8576b", "ed7953", "fb9f3a", "fdca26", "f0f921"),
}


@cache
def _table(name: str) -> np.ndarray:
    stops = np.array([[int(h[i : i + 2], 16) for i in (0, 2, 4)] for h in STOPS[name]], np.float64)
    at = np.linspace(0.0, 1.0, len(stops))
    grid = np.linspace(0.0, 1.0, 256)
    return np.stack([np.interp(grid, at, stops[:, c]) for c in range(3)], -1).round().astype(np.uint8)


def colormap(values: np.ndarray, name: str) -> np.ndarray:
    """Values in [0, 1] (clipped) -> (..., 3) uint8 RGB of the `viridis` or `plasma` colormap."""
    index = np.rint(np.clip(np.nan_to_num(np.asarray(values, np.float64)), 0.0, 1.0) * 255).astype(np.intp)
    return _table(name)[index]


@cache
def font(size: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    return ImageFont.load_default(size=size)  # Pillow's bundled TrueType face (a bitmap one without FreeType)


def to_pixels(xy: np.ndarray, cfg: dict[str, Any], scale: float) -> np.ndarray:
    """Ego-frame metres (..., 2) -> map pixels (u, v): x forward is up, y left is left."""
    u = (cfg["y_max"] - xy[..., 1]) / (cfg["y_max"] - cfg["y_min"]) * cfg["grid_w"] * scale
    v = (cfg["x_max"] - xy[..., 0]) / (cfg["x_max"] - cfg["x_min"]) * cfg["grid_h"] * scale
    return np.stack([u, v], axis=-1)


def panel(channel: np.ndarray, scale: int) -> Image.Image:
    """One (H, W) cost channel as an image oriented like `to_pixels` (row i along x, column j along y)."""
    rgb = colormap(channel[::-1, ::-1], "viridis")  # x up, y to the left
    return Image.fromarray(rgb).resize((rgb.shape[1] * scale, rgb.shape[0] * scale), Image.Resampling.NEAREST)


def ticks(low: float, high: float) -> np.ndarray:
    """Multiples of the smallest round step giving at most MAX_TICKS ticks in [low, high]."""
    step = next((s for s in TICK_STEPS_M if (high - low) / s <= MAX_TICKS), TICK_STEPS_M[-1])
    return np.arange(np.ceil(low / step), np.floor(high / step) + 1) * step


def exit_points(trajectories: np.ndarray, cfg: dict[str, Any]) -> list[np.ndarray]:
    """Where each trajectory (N, T, 2) first leaves the grid's extent: the crossing point on its edge."""
    low, high = np.array([cfg["x_min"], cfg["y_min"]]), np.array([cfg["x_max"], cfg["y_max"]])
    points = []
    for line in trajectories:
        inside = np.all((line >= low) & (line <= high), axis=-1)
        out = np.flatnonzero(~inside)
        if len(out) == 0 or out[0] == 0:  # stays on the grid, or starts off it (nothing to cross)
            continue
        p0, p1 = line[out[0] - 1], line[out[0]]
        d = p1 - p0
        with np.errstate(divide="ignore", invalid="ignore"):  # axis-parallel segments: inf, never the minimum
            t = np.where(p1 > high, (high - p0) / d, np.where(p1 < low, (low - p0) / d, np.inf))
        points.append(p0 + float(np.min(t)) * d)
    return points


@dataclass(frozen=True)
class Scene:
    """What every panel shows: trajectories in metres, their colours, the highlighted ones, the exits."""

    trajectories: np.ndarray  # (N, T, 2): those drawn
    colours: list[tuple[int, int, int]]
    best: int  # positions in `trajectories`
    native: int | None
    exits: list[np.ndarray]
    cfg: dict[str, Any]
    scale: int
    ids: np.ndarray  # (N,): each drawn trajectory's index in the request
    total: int  # trajectories in the request: more than N when the cap left some out


def draw_map(img: Image.Image, scene: Scene) -> None:
    """The ego box, then the trajectories (the chosen and the native best last and wide, outlined) on one map."""
    draw, cfg, s = ImageDraw.Draw(img), scene.cfg, scene.scale
    corners = to_pixels(np.array([[EGO_LENGTH_M / 2, EGO_WIDTH_M / 2], [-EGO_LENGTH_M / 2, -EGO_WIDTH_M / 2]]), cfg, s)
    draw.rectangle([tuple(corners.min(0)), tuple(corners.max(0))], fill=EGO, outline=OUTLINE, width=2)  # lines go over
    pixels = to_pixels(scene.trajectories, cfg, s)
    highlighted = [n for n in (scene.native, scene.best) if n is not None]
    for n, line in enumerate(pixels):
        if n not in highlighted:
            draw.line(line.ravel().tolist(), fill=scene.colours[n], width=2)  # flat x, y, ...: no tuple per point
    for marked, colour in ((scene.native, NATIVE), (scene.best, CHOSEN)):
        if marked is not None:
            draw.line(pixels[marked].ravel().tolist(), fill=OUTLINE, width=5)
            draw.line(pixels[marked].ravel().tolist(), fill=colour, width=3)


def draw_axes(
    draw: ImageDraw.ImageDraw, origin: tuple[int, int], size: tuple[int, int], cfg: dict[str, Any], scale: int
) -> None:
    """Metre ticks: x (forward) on the left edge, y (left) under the bottom edge; then the axis titles."""
    ox, oy = origin
    small = font(FONT_PX)
    for x in ticks(cfg["x_min"], cfg["x_max"]):
        v = oy + to_pixels(np.array([x, 0.0]), cfg, scale)[1]
        draw.line([(ox - 5, v), (ox, v)], fill=TEXT)
        draw.text((ox - 8, v), f"{x:g}", fill=TEXT, font=small, anchor="rm")
    for y in ticks(cfg["y_min"], cfg["y_max"]):
        u = ox + to_pixels(np.array([0.0, y]), cfg, scale)[0]
        draw.line([(u, oy + size[1]), (u, oy + size[1] + 5)], fill=TEXT)
        draw.text((u, oy + size[1] + 7), f"{y:g}", fill=TEXT, font=small, anchor="mt")
    draw.text((ox - 8, oy - 10), "x m", fill=TEXT, font=small, anchor="rb")  # above the top tick's label
    draw.text((ox + size[0] // 2, oy + size[1] + MARGIN_BOTTOM - 2), "y (left) m", fill=TEXT, font=small, anchor="mb")


def draw_bar(draw: ImageDraw.ImageDraw, left: int, top: int, height: int) -> None:
    """A vertical viridis colour bar for the cost in [0, 1], 1 at the top, with three labels."""
    rows = colormap(np.linspace(1.0, 0.0, height), "viridis")
    for i, colour in enumerate(rows):
        draw.line([(left, top + i), (left + BAR_W - 1, top + i)], fill=tuple(int(c) for c in colour))
    draw.rectangle([(left, top), (left + BAR_W - 1, top + height - 1)], outline=TEXT)
    for value in (0.0, 0.5, 1.0):
        v = top + (1.0 - value) * (height - 1)
        draw.text((left + BAR_W + 4, v), f"{value:g}", fill=TEXT, font=font(FONT_PX), anchor="lm")


def channel_cell(channel: np.ndarray, name: str, scene: Scene) -> Image.Image:
    """One channel: title, map with trajectories, axes, colour bar and the exit marks on the grid's edge."""
    img = panel(channel, scene.scale)
    draw_map(img, scene)
    w, h = img.size
    size = (MARGIN_LEFT + w + BAR_GAP + BAR_W + BAR_LABELS, MARGIN_TOP + h + MARGIN_BOTTOM)
    cell = Image.new("RGB", size, BACKGROUND)
    cell.paste(img, (MARGIN_LEFT, MARGIN_TOP))
    draw = ImageDraw.Draw(cell)
    draw.text(
        (MARGIN_LEFT + w // 2, MARGIN_TOP // 2),
        f"{name}  (mean {float(channel.mean()):.2f})",
        fill=TEXT,
        font=font(TITLE_PX),
        anchor="mm",
    )
    draw_axes(draw, (MARGIN_LEFT, MARGIN_TOP), (w, h), scene.cfg, scene.scale)
    draw_bar(draw, MARGIN_LEFT + w + BAR_GAP, MARGIN_TOP, h)
    for point in scene.exits:
        u, v = to_pixels(point, scene.cfg, scene.scale) + (MARGIN_LEFT, MARGIN_TOP)
        draw.line([(u - 5, v - 5), (u + 5, v + 5)], fill=EXIT, width=3)
        draw.line([(u - 5, v + 5), (u + 5, v - 5)], fill=EXIT, width=3)
    return cell


def legend(width: int, scene: Scene, scores: np.ndarray | None) -> Image.Image:
    """The lines under the panels: what the white, cyan, coloured lines and the red marks are."""
    lines = []
    if scores is None:
        lines.append(("white: the predicted waypoints", CHOSEN))
    else:
        best = int(scene.ids[scene.best])
        same = " (also the native best)" if scene.native == scene.best else ""
        chosen = f"white: chosen anchor #{best}, highest fused score {scores[best]:.3g}{same}"
        lines.append((chosen, CHOSEN))
        if scene.native is not None and scene.native != scene.best:
            lines.append((f"cyan: native best anchor #{scene.ids[scene.native]}, highest input score", NATIVE))
        lines.append((f"others by fused score, {scores.min():.3g} (dark) to {scores.max():.3g} (yellow)", TEXT))
        if scene.total > len(scene.ids):
            drawn = (
                f"{len(scene.ids)} of {scene.total} anchors drawn: the highest fused scores (PLANS_RENDER_MAX_ANCHORS)"
            )
            lines.append((drawn, TEXT))
    if scene.exits:
        lines.append(
            (
                f"red x on the grid's edge: {len(scene.exits)} of {len(scene.trajectories)} trajectories "
                "leave the grid there (drawn up to the edge)",
                EXIT,
            )
        )
    img = Image.new("RGB", (width, LEGEND_LINE * len(lines) + 10), BACKGROUND)
    draw = ImageDraw.Draw(img)
    for i, (text, colour) in enumerate(lines):
        draw.text((MARGIN_LEFT, 4 + i * LEGEND_LINE), text, fill=colour, font=font(FONT_PX + 1))
    return img


def drawn(count: int, scores: np.ndarray | None, best: int, native: int | None, cap: int | None) -> np.ndarray:
    """The indices of the trajectories to draw, in order: all of them up to `cap`; past it the chosen, the native
    best and the highest fused scores, `cap` in all (what a reader looks at: the alternatives nearest the choice)."""
    if cap is None or count <= cap:
        return np.arange(count)
    must = [n for n in dict.fromkeys((best, native)) if n is not None]
    rank = np.argsort(-scores, kind="stable") if scores is not None else np.arange(count)
    rest = rank[~np.isin(rank, must)][: max(0, cap - len(must))]
    return np.sort(np.concatenate([np.array(must, np.intp), rest]))


def render_png(
    cost_map: np.ndarray,
    trajectories: np.ndarray,
    scores: np.ndarray | None,
    best: int,
    cfg: dict[str, Any],
    native: int | None = None,
    max_drawn: int | None = None,
) -> bytes:
    """cost_map (4, H, W), trajectories (N, T, 2) metres, fused scores (N,) or None, the chosen index and the
    native best (or None) -> PNG bytes: 2x2 channel panels and a legend. At most `max_drawn` trajectories are
    drawn (the drawing holds the GIL, about 0.15 ms per trajectory and panel): the chosen, the native best and
    those of highest fused score; the legend says how many of how many."""
    h, w = cost_map.shape[1:]
    scale = max(1, int(np.ceil(PANEL_PX / max(h, w))))
    ids = drawn(len(trajectories), scores, best, native, max_drawn)
    if scores is not None:
        span = float(scores.max() - scores.min()) or 1.0
        colours = [(int(r), int(g), int(b)) for r, g, b in colormap((scores[ids] - scores.min()) / span, "plasma")]
    else:
        colours = [CHOSEN] * len(ids)
    shown, at = trajectories[ids], {int(i): k for k, i in enumerate(ids)}
    scene = Scene(
        shown,
        colours,
        at[best],
        at.get(native) if native is not None else None,
        exit_points(shown, cfg),
        cfg,
        scale,
        ids,
        len(trajectories),
    )
    cells = [channel_cell(cost_map[k], name, scene) for k, name in enumerate(CHANNELS)]
    cw, ch = cells[0].size
    notes = legend(2 * cw, scene, scores)
    canvas = Image.new("RGB", (2 * cw, 2 * ch + notes.height), BACKGROUND)
    for k, cell in enumerate(cells):
        canvas.paste(cell, ((k % 2) * cw, (k // 2) * ch))
    canvas.paste(notes, (0, 2 * ch))
    out = io.BytesIO()
    canvas.save(out, format="PNG")
    return out.getvalue()
