"""The render's anchor cap: past PLANS_RENDER_MAX_ANCHORS only the chosen, the native best and the highest fused
scores are drawn (the drawing holds the GIL). References: the pixels where each anchor's line lies, against the
colormaps; the ranking by hand."""

from __future__ import annotations

import io

import numpy as np
from fastapi.testclient import TestClient
from PIL import Image

from service import render
from service.app import create_app
from service.render import colormap, drawn, render_png, to_pixels
from tests.helpers.tiny import make_inputs, make_settings
from tests.helpers.wire import msgpack_body

CFG = {"x_min": 0.0, "x_max": 32.0, "y_min": -32.0, "y_max": 32.0, "grid_h": 8, "grid_w": 8}
SCALE = render.PANEL_PX // 8


def at(png: bytes, xy_m: tuple[float, float]) -> list[int]:
    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
    u, v = to_pixels(np.array(xy_m), CFG, SCALE)
    return img[int(v) + render.MARGIN_TOP, int(u) + render.MARGIN_LEFT].tolist()


def test_past_the_cap_the_chosen_the_native_and_the_highest_scores_are_drawn_in_order():
    scores = np.array([5.0, 1.0, 9.0, 7.0, 3.0, 8.0])
    assert drawn(6, scores, best=1, native=4, cap=4).tolist() == [1, 2, 4, 5]  # 1 and 4, then 9.0 and 8.0
    assert drawn(6, scores, best=2, native=2, cap=3).tolist() == [2, 3, 5]  # one highlighted: two more
    assert drawn(6, scores, best=1, native=None, cap=6).tolist() == list(range(6))  # within the cap: all


def test_an_anchor_past_the_cap_is_not_drawn_and_the_drawn_keep_their_colours():
    ys = np.array([-24.0, -12.0, 0.0, 12.0, 24.0])  # five straight lines ahead, one per y
    lines = np.array([[[4.0, y], [28.0, y]] for y in ys])
    scores = np.array([0.0, 4.0, 1.0, 3.0, 2.0])  # anchor 1 highest, anchor 0 lowest
    png = render_png(np.zeros((4, 8, 8), np.float32), lines, scores, best=0, cfg=CFG, max_drawn=3)
    background = colormap(np.array(0.0), "viridis").tolist()
    assert at(png, (16.0, -24.0)) == list(render.CHOSEN)  # the chosen, though its score is the lowest
    assert at(png, (16.0, -12.0)) == colormap(np.array(1.0), "plasma").tolist()  # the highest score
    assert at(png, (16.0, 12.0)) == colormap(np.array(0.75), "plasma").tolist()  # the next: 3 of 0..4
    for y in (0.0, 24.0):  # scores 1 and 2: left out
        assert at(png, (16.0, y)) == background
    everything = render_png(np.zeros((4, 8, 8), np.float32), lines, scores, best=0, cfg=CFG)
    assert at(everything, (16.0, 24.0)) == colormap(np.array(0.5), "plasma").tolist()  # without a cap: drawn


def test_the_route_draws_at_most_the_setting(tiny, monkeypatch):
    seen: list[int] = []
    plain = render.render_png

    def spy(cost_map, trajectories, scores, best, cfg, native=None, max_drawn=None):
        seen.append(max_drawn)
        return plain(cost_map, trajectories, scores, best, cfg, native, max_drawn)

    monkeypatch.setattr("service.routes.render.render_png", spy)
    inputs = make_inputs(tiny.configs["wote"], batch=1, seed=3)
    with TestClient(create_app(make_settings(tiny, models=["wote"], render_max_anchors=5))) as client:
        r = client.post(
            "/v1/models/wote/render", content=msgpack_body(inputs), headers={"Content-Type": "application/msgpack"}
        )
    assert r.status_code == 200 and r.headers["content-type"] == "image/png", r.text[:300]
    assert seen == [5] and inputs["anchors"].shape[1] > 5
