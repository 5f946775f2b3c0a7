"""`POST /v1/models/{model}/render`: the predict inputs in, a PNG of the cost map and trajectories out.

Served by `service.fastpath`; its OpenAPI entry is `service.openapi.INFERENCE_PATHS`.
"""

from __future__ import annotations

import asyncio
from dataclasses import replace

from service.fastpath import Call, Reply
from service.render import render_png
from service.routes.v1 import v1_request


async def handle(call: Call) -> Reply:
    """Sample 0 drawn off the event loop: what the preset's kind draws (`ServingAPI.drawing`)."""
    api = call.served.api
    request = await v1_request(call, formats=False)
    params = replace(request.params, outputs=api.render_outputs, output_dtype="float32")  # a PNG has no dtype
    outputs, _ = await call.runtime.infer(call.served, replace(request, params=params), call.outcome, call.hold)
    drawn = api.drawing(request.arrays, outputs)
    cap = call.runtime.settings.render_max_anchors  # drawing holds the GIL: off the loop is not enough
    png = await asyncio.to_thread(
        render_png, outputs["cost_map"][0], drawn.trajectories, drawn.scores, drawn.best, api.config, drawn.native, cap
    )
    return Reply(png, "image/png", {})
