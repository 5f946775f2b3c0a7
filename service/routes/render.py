"""`POST /v1/models/{model}/render`: the predict inputs in, a PNG of the cost map and trajectories out."""

from __future__ import annotations

import asyncio

import numpy as np
from fastapi import APIRouter, Request, Response

from service.deps import V1_BODY, Authorized
from service.fastpath import Call, Reply, respond
from service.openapi import INFERENCE, errors
from service.render import render_png
from service.routes.v1 import v1_arrays

router = APIRouter(tags=["render"], dependencies=Authorized)


async def handle(call: Call) -> Reply:
    """The lean render: sample 0 drawn off the event loop."""
    _, arrays, parameters = await v1_arrays(call)
    api = call.served.api
    scored = "anchors" in api.input_specs()
    wanted = ("cost_map", "fused_scores", "best_anchor") if scored else ("cost_map", "waypoints")
    answer = await call.runtime.infer(call.served, arrays, parameters, call.outcome, call.hold, outputs=wanted)
    out = answer.arrays
    native = None
    if scored:
        trajectories, scores, best = arrays["anchors"][0, ..., :2], out["fused_scores"][0], int(out["best_anchor"][0])
        given = arrays.get("scores")
        if given is not None and np.ptp(given[0]) > 0:  # the host's own choice, when its scores choose one
            native = int(np.argmax(given[0]))
    else:
        trajectories, scores, best = out["waypoints"][:1], None, 0
    cap = call.runtime.settings.render_max_anchors  # drawing holds the GIL: off the loop is not enough
    png = await asyncio.to_thread(render_png, out["cost_map"][0], trajectories, scores, best, api.config, native, cap)
    return Reply(png, "image/png", {})


@router.post(
    "/v1/models/{model}/render",
    response_class=Response,
    openapi_extra=V1_BODY,
    responses={200: {"description": "a PNG: a panel per cost channel", "content": {"image/png": {}}}}
    | errors(*INFERENCE),
)
async def render(model: str, request: Request) -> Response:
    """Sample 0 of the request: four channel panels with metre axes and colour bars; anchors coloured by fused score,
    the chosen one white and the native best (highest input score) cyan; or the predicted waypoints. Past
    PLANS_RENDER_MAX_ANCHORS (1024) anchors only the chosen, the native best and the highest fused scores are drawn."""
    return await respond(request, handle, model)
