"""Operations: Prometheus `/metrics`, the `/v1/stats` summary, and a model list."""
from __future__ import annotations

from fastapi import APIRouter, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from service.deps import RuntimeDep

router = APIRouter(tags=["ops"])


@router.get("/metrics", response_class=Response)
async def metrics(runtime: RuntimeDep) -> Response:
    """Prometheus text exposition of the `plans_` metrics."""
    return Response(generate_latest(runtime.metrics.registry), media_type=CONTENT_TYPE_LATEST)


@router.get("/v1/stats")
async def stats(runtime: RuntimeDep) -> dict[str, dict[str, float | int | str]]:
    """Per model over the sliding window: p50/p95/p99 ms, requests and inferences per second, mean batch size, provider."""
    return {name: runtime.metrics.windows[name].summary(served.api.provider) for name, served in runtime.models.items()}


@router.get("/v1/models")
async def models(runtime: RuntimeDep) -> dict[str, object]:
    """The served models, their cost sources and whether the server is ready."""
    return {"ready": runtime.ready, "models": {n: {"cost_sources": list(s.api.sources), "provider": s.api.provider} for n, s in runtime.models.items()}}
