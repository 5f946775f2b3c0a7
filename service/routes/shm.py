"""The V2 system shared-memory routes (Triton's extension), so that tritonclient's register, unregister
and status calls work unchanged. Behind the API token, and behind `PLANS_SHM_TOKEN` (header `Plans-Shm-Token`)
when set, as Triton's `--http-restricted-api`; 400 unless `PLANS_SHARED_MEMORY=true`."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request, Response

from service import codec
from service.asgi import read_body
from service.auth import SHM_TOKEN_HEADER, check_shm_token
from service.deps import Authorized, RuntimeDep
from service.errors import ApiError, bad_request
from service.openapi import errors
from service.runtime import Runtime
from service.shm import DISABLED, Registry

PREFIX = "/v2/systemsharedmemory"
MAX_REGISTER_BYTES = 4096


async def require_shm_token(request: Request, runtime: RuntimeDep) -> None:
    """401 unless the `Plans-Shm-Token` header matches `PLANS_SHM_TOKEN`; no-op without one."""
    check_shm_token(runtime.settings.shm_token, request.headers.get(SHM_TOKEN_HEADER))


router = APIRouter(tags=["v2 shared memory"], dependencies=[*Authorized, Depends(require_shm_token)])


def registry(runtime: Runtime) -> Registry:
    if runtime.shm is None:
        raise bad_request(f"{PREFIX}: {DISABLED}")
    return runtime.shm


def register_body(raw: bytes | bytearray) -> object:
    """The register body parsed strictly: a key given twice is a 400 (not last-wins), and so is nesting too deep
    for the parser (a RecursionError, not a ValueError)."""
    try:
        return codec.load_json(raw)
    except ApiError:
        raise
    except (ValueError, RecursionError) as exc:  # UnicodeDecodeError is a ValueError
        raise bad_request(f"body: not valid JSON ({type(exc).__name__}: {exc})") from None


@router.post(PREFIX + "/region/{name}/register", responses=errors(400, 401, 403, 413, 503))
async def register(name: str, request: Request, runtime: RuntimeDep) -> Response:
    """Open the POSIX shared-memory object of `{"key", "offset", "byte_size"[, "read_only"]}` as region `name`
    (403 for a key outside PLANS_SHM_KEY_PREFIX or an object of another user)."""
    regions = registry(runtime)
    body = await read_body(request.receive, request.headers.get("content-length"), MAX_REGISTER_BYTES)
    regions.register(name, register_body(body))
    return Response(status_code=200)


@router.post(PREFIX + "/region/{name}/unregister", responses=errors(400, 401, 409, 503))
async def unregister(name: str, runtime: RuntimeDep) -> Response:
    """Forget region `name` in every worker (409 while a request uses it)."""
    registry(runtime).unregister(name)
    return Response(status_code=200)


@router.post(PREFIX + "/unregister", responses=errors(400, 401, 409, 503))
async def unregister_all(runtime: RuntimeDep) -> Response:
    """Forget every region (409, and nothing forgotten, while a request uses one)."""
    registry(runtime).unregister(None)
    return Response(status_code=200)


@router.get(PREFIX + "/status", responses=errors(400, 401, 503))
async def status(runtime: RuntimeDep) -> list[dict[str, object]]:
    """Every registered region: name, key, offset, byte_size."""
    return registry(runtime).status(None)


@router.get(PREFIX + "/region/{name}/status", responses=errors(400, 401, 404, 503))
async def region_status(name: str, runtime: RuntimeDep) -> list[dict[str, object]]:
    """The one region `name` (404 when unknown)."""
    return registry(runtime).status(name)
