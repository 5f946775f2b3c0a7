"""`POST /v1/models/{model}/render`: the predict inputs in, a PNG of the cost map and trajectories out."""
from __future__ import annotations

import asyncio

from fastapi import APIRouter, Request, Response

from service.deps import V1_BODY, Authorized, RuntimeDep, read_v1_request
from service.render import render_png

router = APIRouter(tags=["render"], dependencies=Authorized)


@router.post("/v1/models/{model}/render", response_class=Response, responses={200: {"content": {"image/png": {}}}}, openapi_extra=V1_BODY)
async def render(model: str, request: Request, runtime: RuntimeDep) -> Response:
    """Sample 0 of the request: four channel panels, anchors coloured by fused score (best in white) or the waypoints."""
    with runtime.track(model) as outcome, runtime.lease() as lease:
        served = runtime.served(model)
        _, arrays, parameters = await read_v1_request(request, runtime, lease)
        scored = "anchors" in served.api.input_specs()
        wanted = ("cost_map", "fused_scores", "best_anchor") if scored else ("cost_map", "waypoints")
        _, answer = await runtime.infer(served, arrays, parameters, outcome, outputs=wanted)
        out = answer.arrays
        if scored:
            trajectories, scores, best = arrays["anchors"][0, ..., :2], out["fused_scores"][0], int(out["best_anchor"][0])
        else:
            trajectories, scores, best = out["waypoints"][:1], None, 0
        png = await asyncio.to_thread(render_png, out["cost_map"][0], trajectories, scores, best, served.api.config)
        return Response(png, media_type="image/png", headers={"Server-Timing": outcome.server_timing()})
