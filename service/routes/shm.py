"""The V2 system shared-memory routes (Triton's extension), so that tritonclient's register, unregister
and status calls work unchanged. Behind the API token; 400 unless `PLANS_SHARED_MEMORY=true`."""
from __future__ import annotations

import json

from fastapi import APIRouter, Request, Response

from service.deps import Authorized, RuntimeDep, read_body
from service.errors import bad_request
from service.runtime import Runtime
from service.shm import DISABLED, Registry

router = APIRouter(tags=["v2 shared memory"], dependencies=Authorized)
PREFIX = "/v2/systemsharedmemory"
MAX_REGISTER_BYTES = 4096


def registry(runtime: Runtime) -> Registry:
    if runtime.shm is None:
        raise bad_request(f"{PREFIX}: {DISABLED}")
    return runtime.shm


@router.post(PREFIX + "/region/{name}/register")
async def register(name: str, request: Request, runtime: RuntimeDep) -> Response:
    """Map the POSIX shared-memory object of `{"key", "offset", "byte_size"}` as region `name`."""
    regions = registry(runtime)
    try:
        body = json.loads(await read_body(request, MAX_REGISTER_BYTES))
    except ValueError as exc:
        raise bad_request(f"body: not valid JSON ({exc})") from None
    regions.register(name, body)
    return Response(status_code=200)


@router.post(PREFIX + "/region/{name}/unregister")
async def unregister(name: str, runtime: RuntimeDep) -> Response:
    """Forget region `name` (409 while a request uses it)."""
    registry(runtime).unregister(name)
    return Response(status_code=200)


@router.post(PREFIX + "/unregister")
async def unregister_all(runtime: RuntimeDep) -> Response:
    """Forget every region (409, and nothing forgotten, while a request uses one)."""
    registry(runtime).unregister(None)
    return Response(status_code=200)


@router.get(PREFIX + "/status")
async def status(runtime: RuntimeDep) -> list[dict[str, object]]:
    """Every registered region: name, key, offset, byte_size."""
    return registry(runtime).status(None)


@router.get(PREFIX + "/region/{name}/status")
async def region_status(name: str, runtime: RuntimeDep) -> list[dict[str, object]]:
    """The one region `name` (404 when unknown)."""
    return registry(runtime).status(name)
