"""Operations: Prometheus `/metrics`, the `/v1/stats` summary, and a model list."""

from __future__ import annotations

from fastapi import APIRouter, Response
from prometheus_client import CONTENT_TYPE_LATEST

from service import metadata
from service.deps import RuntimeDep
from service.openapi import errors

router = APIRouter(tags=["ops"])


@router.get("/metrics", response_class=Response, responses=errors(503))
async def metrics(runtime: RuntimeDep) -> Response:
    """Prometheus text exposition of the `plans_` metrics (of every worker, under `--workers N`)."""
    return Response(runtime.metrics.exposition(), media_type=CONTENT_TYPE_LATEST)


@router.get("/v1/stats", responses=errors(503))
async def stats(runtime: RuntimeDep) -> dict[str, dict[str, float | int | str]]:
    """Per model over the sliding window, merged across the workers: p50/p95/p99 ms, requests and inferences per
    second, mean batch size, how many workers had events, provider."""
    return {name: runtime.metrics.summary(name, served.api.provider) for name, served in runtime.models.items()}


@router.get("/v1/models", responses=errors(503))
async def models(runtime: RuntimeDep) -> dict[str, object]:
    """The served models, their cost sources (and their calibration where rewards are fused), whether the server
    is ready."""
    return {"ready": runtime.ready, "models": {n: metadata.summary(s.api) for n, s in runtime.models.items()}}
