"""The render PNG: each channel and trajectory where the ego frame puts it, colour bars, the ego box, the chosen
and native anchors, the exit marks on the grid's edge; colours against matplotlib's own colormaps."""

from __future__ import annotations

import io

import numpy as np
import pytest
from matplotlib import colormaps
from PIL import Image

from service import render
from service.render import colormap, exit_points, render_png, to_pixels

CFG = {"x_min": 0.0, "x_max": 32.0, "y_min": -32.0, "y_max": 32.0, "grid_h": 8, "grid_w": 8}
SCALE = render.PANEL_PX // 8  # the 8-cell tiny grid is drawn at 32 pixels a cell


def image(png: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def at(img: np.ndarray, xy_m: tuple[float, float]) -> list[int]:
    """The pixel of the top-left (dynamic) panel's map at ego-frame metres."""
    u, v = to_pixels(np.array(xy_m), CFG, SCALE)
    return img[int(v) + render.MARGIN_TOP, int(u) + render.MARGIN_LEFT].tolist()


def test_pixels_put_forward_up_and_left_left():
    px = to_pixels(np.array([[0.0, 0.0], [32.0, 32.0], [32.0, -32.0]]), CFG, scale=1.0)
    assert px.tolist() == [[4.0, 8.0], [0.0, 0.0], [8.0, 0.0]]  # ego at bottom centre; far-left at top-left


@pytest.mark.parametrize("name", ["viridis", "plasma"])
def test_colormaps_follow_matplotlibs_own(name):
    values = np.linspace(0.0, 1.0, 1001)
    error = np.abs(colormap(values, name).astype(float) - np.asarray(colormaps[name](values))[:, :3] * 255)
    assert error.max() <= 16 and error.mean() <= 2  # ten stops, linear between: a few levels, at worst 6 %


def test_a_hot_cell_and_the_chosen_and_native_anchors_are_where_they_belong():
    cost = np.zeros((4, 8, 8), np.float32)
    cost[0, 7, 0] = 1.0  # dynamic channel, farthest row (x max), first column (y min: rightmost)
    lines = np.array([[[4.0, 16.0], [28.0, 16.0]], [[4.0, -16.0], [28.0, -16.0]], [[4.0, 0.0], [28.0, 0.0]]])
    img = image(render_png(cost, lines, np.array([0.0, 1.0, 0.5]), best=1, cfg=CFG, native=2))
    assert at(img, (30.0, -30.0)) == colormap(np.array(1.0), "viridis").tolist()  # top-right cell, hot
    assert at(img, (30.0, 30.0)) == colormap(np.array(0.0), "viridis").tolist()  # top-left cell, cold
    assert at(img, (16.0, -16.0)) == list(render.CHOSEN)  # the chosen anchor is white at x = 16 m, y = -16 m
    assert at(img, (16.0, 0.0)) == list(render.NATIVE)  # the native best is cyan
    assert at(img, (16.0, 16.0)) == colormap(np.array(0.0), "plasma").tolist()  # the lowest fused score


def test_the_ego_box_covers_the_origin_and_ends_at_its_length():
    img = image(render_png(np.zeros((4, 8, 8), np.float32), np.array([[[10.0, 20.0], [30.0, 20.0]]]), None, 0, CFG))
    ego = list(render.EGO)
    assert at(img, (0.5, 0.0)) == ego and at(img, (render.EGO_LENGTH_M / 2 + 0.5, 0.0)) != ego


def test_each_panel_has_a_colour_bar_from_0_at_the_bottom_to_1_at_the_top():
    img = image(render_png(np.zeros((4, 8, 8), np.float32), np.zeros((1, 2, 2)), None, 0, CFG))
    cell_w = img.shape[1] // 2
    map_px = 8 * SCALE
    for column in (0, 1):
        u = column * cell_w + render.MARGIN_LEFT + map_px + render.BAR_GAP + render.BAR_W // 2
        for row in (2, map_px // 2, map_px - 3):  # inside the outline; value 1 at row 0 down to 0 at the last row
            want = colormap(np.array(1.0 - row / (map_px - 1)), "viridis")
            assert img[render.MARGIN_TOP + row, u].tolist() == want.tolist(), row


def test_exit_points_are_the_hand_computed_crossings_of_the_grid_edge():
    lines = np.array(
        [
            [[16.0, 0.0], [48.0, 0.0]],  # straight ahead past x_max = 32: exits at (32, 0)
            [[16.0, 16.0], [24.0, 48.0]],  # to the left past y_max = 32 at t = 0.5: (20, 32)
            [[4.0, 4.0], [8.0, 8.0]],  # stays on the grid
        ]
    )
    got = exit_points(lines, CFG)
    np.testing.assert_allclose(got, [[32.0, 0.0], [20.0, 32.0]])


def test_an_anchor_leaving_the_grid_is_marked_red_on_its_edge_and_named_in_the_legend():
    lines = np.array([[[16.0, 0.0], [48.0, 0.0]], [[4.0, 8.0], [12.0, 8.0]]])
    img = image(render_png(np.zeros((4, 8, 8), np.float32), lines, np.array([0.0, 1.0]), 1, CFG))
    u, v = to_pixels(np.array([32.0, 0.0]), CFG, SCALE)
    assert img[int(v) + render.MARGIN_TOP - 3, int(u) + render.MARGIN_LEFT - 3].tolist() == list(render.EXIT)
    stays = image(render_png(np.zeros((4, 8, 8), np.float32), lines[1:], np.array([1.0]), 0, CFG))
    assert img.shape[0] == stays.shape[0] + render.LEGEND_LINE  # the legend's red line
    assert not np.all(stays == render.EXIT, axis=-1).any()  # no exit, no red anywhere


def test_labels_are_drawn_at_a_readable_size():
    box = render.font(render.FONT_PX).getbbox("offroad 20")
    assert box[3] - box[1] >= 10  # cap height in pixels; the old default bitmap font was 8
