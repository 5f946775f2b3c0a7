"""The gRPC server: `inference.GRPCInferenceService` on the app's event loop, over the app's runtime.

Every RPC goes through the same runtime the HTTP routes use (engines, batcher, metrics, shared-memory registry,
token, limits), and an ApiError leaves as the gRPC code of its status with the same message. ModelInfer reads
and writes its tensors as raw bytes without protobuf's copies (`wire.py`); the other RPCs use plain messages.

ModelInfer is admitted as HTTP requests are, against the same budget of requests and bytes in flight
(`admission.py`), before its message is read. A message of PLANS_DECODE_OFFLOAD_BYTES or more is split (within
the bounds of `wire.py`) and decoded in the decode pool, off the event loop; a full model queue is refused before
the decoding. It is one request as `Runtime.serving` sees it, as over HTTP: its shared-memory lease (`Hold`) lasts
while a batch still runs its job, output regions are checked and leased when it is parsed, and a call that its client
cancels or lets pass its deadline (gRPC cancels the handler then) is counted as 499 and logged in one line. The
shared-memory RPCs need `PLANS_SHM_TOKEN` when it is set, in the `plans-shm-token` metadata (HTTP's
`Plans-Shm-Token` header; gRPC metadata keys are lower case).
"""

from __future__ import annotations

import asyncio
import functools
import logging
import traceback
import weakref
from collections.abc import Awaitable, Callable
from typing import Any

import grpc
from google.protobuf import json_format

from service import metadata
from service.admission import Budget
from service.auth import SHM_TOKEN_HEADER, check_bearer, check_shm_token
from service.drain import Drain
from service.errors import ApiError, Disconnected, bad_request, overloaded
from service.grpc import health
from service.grpc.admission import Intake
from service.grpc.messages import SERVICE, message, rpc_types
from service.grpc.status import code_for
from service.grpc.wire import split_request
from service.protocol.grpc import from_grpc, to_grpc
from service.runtime import Outcome, Runtime
from service.shm import DISABLED, Hold, Registry

log = logging.getLogger("plans.grpc")
STOP_GRACE_S = 1.0  # on shutdown: how long calls in flight may take (the HTTP drain has waited already)
DEADLINE_SLACK_S = 0.25  # see _why_cancelled
SHM_TOKEN_KEY = SHM_TOKEN_HEADER.lower()  # the metadata key of PLANS_SHM_TOKEN (gRPC metadata keys are lower case)
Handler = Callable[[Any, Any, grpc.aio.ServicerContext], Awaitable[Any]]  # a method: (self, request, context)
SERVICERS: weakref.WeakKeyDictionary[grpc.aio.Server, Servicer] = weakref.WeakKeyDictionary()  # each server's


def guarded(authorized: bool, shm: bool = False) -> Callable[[Handler], Handler]:
    """Count the call for the drain, check the token when `authorized` (and the shared-memory token when `shm`),
    and turn an ApiError into its gRPC code; a client gone away (counted by the runtime) ends as a cancelled call."""

    def wrap(method: Handler) -> Handler:
        @functools.wraps(method)
        async def call(self: Servicer, request: Any, context: grpc.aio.ServicerContext) -> Any:
            self.drain.inflight += 1
            try:
                try:
                    if self.drain.draining and method.__name__ != "ServerLive":  # alive while leaving, as over HTTP
                        raise ApiError(503, "server: draining for shutdown; retry (another replica will answer)")
                    if authorized:
                        self.check_token(context)
                    if shm:
                        self.check_shm_token(context)
                    return await method(self, request, context)
                except ApiError as exc:
                    code, details = code_for(exc.status), exc.message
                    released(exc)
                except Disconnected as exc:  # gRPC cancelled the call: it ends so, quietly (no other error logged)
                    released(exc)
                    raise asyncio.CancelledError from None
                except Exception as exc:  # a bug, not the client's fault: INTERNAL (gRPC would say UNKNOWN)
                    log.exception("%s failed", method.__name__)
                    code, details = grpc.StatusCode.INTERNAL, f"server: {type(exc).__name__}: {exc}"
                    released(exc)
                await context.abort(code, details)  # outside the except: the abort's exception carries no context
            finally:
                self.drain.inflight -= 1

        return call

    return wrap


def released(exc: BaseException | None) -> None:
    """Drop the locals of the finished frames `exc` went through: its traceback and the frames form a cycle that
    only the cyclic collector frees, and a frame's locals are the call's message (the soak kept gigabytes so)."""
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:  # and of the errors it was raised from or while handling
        seen.add(id(exc))
        traceback.clear_frames(exc.__traceback__)
        exc.__traceback__ = None
        exc = exc.__cause__ or exc.__context__


class Servicer:
    """The RPCs of the Open Inference Protocol that plans serves, and Triton's system shared-memory ones."""

    def __init__(self, runtime: Runtime, drain: Drain, budget: Budget) -> None:
        self.runtime, self.drain = runtime, drain
        s = runtime.settings
        self.intake = Intake(budget, s.max_body_bytes, s.body_timeout_s)  # HTTP's budget: one admission for both
        self.stopping = False  # set on shutdown: calls cancelled from then on are not the clients' doing
        self.health: health.Health | None = None  # grpc.health.v1, once the server is built

    def check_token(self, context: grpc.aio.ServicerContext) -> None:
        """UNAUTHENTICATED unless the `authorization: Bearer <api_token>` metadata matches (service.auth)."""
        check_bearer(self.runtime.settings.api_token, _metadata(context, "authorization"), "authorization")

    def check_shm_token(self, context: grpc.aio.ServicerContext) -> None:
        """UNAUTHENTICATED unless the `plans-shm-token` metadata matches PLANS_SHM_TOKEN, as the HTTP shared-memory
        routes check their header; nothing to check without one."""
        check_shm_token(self.runtime.settings.shm_token, _metadata(context, SHM_TOKEN_KEY), SHM_TOKEN_KEY)

    # -- health and metadata -------------------------------------------------------------------------
    @guarded(authorized=False)
    async def ServerLive(self, request: Any, context: grpc.aio.ServicerContext) -> Any:
        return message("ServerLiveResponse")(live=True)

    @guarded(authorized=False)
    async def ServerReady(self, request: Any, context: grpc.aio.ServicerContext) -> Any:
        return message("ServerReadyResponse")(ready=self.runtime.ready)

    @guarded(authorized=False)
    async def ModelReady(self, request: Any, context: grpc.aio.ServicerContext) -> Any:
        """NOT_FOUND for a model this server does not serve; ready false while it loads."""
        try:
            self.runtime.served(request.name)
        except ApiError as exc:
            if exc.status != 503:
                raise
            return message("ModelReadyResponse")(ready=False)
        return message("ModelReadyResponse")(ready=True)

    @guarded(authorized=False)
    async def ServerMetadata(self, request: Any, context: grpc.aio.ServicerContext) -> Any:
        return message("ServerMetadataResponse")(**metadata.server(self.runtime))

    @guarded(authorized=True)
    async def ModelMetadata(self, request: Any, context: grpc.aio.ServicerContext) -> Any:
        """Every input any cost source takes and every output, as the HTTP metadata lists them (the message has no
        parameters field)."""
        fields = metadata.model(request.name, self.runtime.served(request.name).api)
        del fields["parameters"]
        return message("ModelMetadataResponse")(**fields)

    @guarded(authorized=True)
    async def ModelConfig(self, request: Any, context: grpc.aio.ServicerContext) -> Any:
        """Triton's model configuration: the HTTP route's JSON as model_config.proto's message (same numbers)."""
        api = self.runtime.served(request.name).api
        metadata.check_version(request.name, request.version)
        reply = message("ModelConfigResponse")()
        json_format.ParseDict(metadata.config(request.name, api), reply.config)
        return reply

    @guarded(authorized=True)
    async def ModelStatistics(self, request: Any, context: grpc.aio.ServicerContext) -> Any:
        """Triton's statistics of one model, or of every model when the name is empty, merged across workers."""
        names = [request.name] if request.name else list(self.runtime.models)
        for name in names:
            self.runtime.served(name)
            metadata.check_version(name, request.version)
        return json_format.ParseDict(self.runtime.statistics.models(names), message("ModelStatisticsResponse")())

    # -- inference -----------------------------------------------------------------------------------
    @guarded(authorized=True)
    async def ModelInfer(self, messages: object, context: grpc.aio.ServicerContext) -> bytes:
        """The V2 HTTP infer path with a gRPC decoder and encoder, admitted before its message is read (served
        stream-unary for that). At the call's deadline, or when its client cancels it, gRPC cancels this handler:
        the job leaves the queue (a running batch keeps the lease)."""

        async def read() -> bytes:
            message = await context.read()
            if message is grpc.aio.EOF:
                raise bad_request("body: the call carried no ModelInferRequest")
            return message

        async with self.intake.message(read) as body:
            # the scan is bounded (wire.MAX_FIELDS) and keeps the tensors as views: cheap, inline for a lone call
            request, raws = await self.runtime.decoder.run(len(body), split_request, body, cheap=True)
            carrier = dict(context.invocation_metadata() or ())  # a W3C traceparent, when the caller traces
            with self.runtime.serving(request.model_name, "grpc", carrier) as (outcome, hold):
                outcome.request_id = request.id or None  # for the access line
                try:
                    return await self._infer(len(body), request, raws, outcome, hold)
                except asyncio.CancelledError:
                    if self.stopping:
                        raise
                    raise Disconnected(len(body), _why_cancelled(context.time_remaining())) from None

    async def _infer(self, nbytes: int, request: Any, raws: list[memoryview], outcome: Outcome, hold: Hold) -> bytes:
        model, runtime = request.model_name, self.runtime
        served = runtime.served(model)
        if runtime.queue_full(model):  # before the decoding, as HTTP's admission asks before the body is read
            n = runtime.settings.queue_limit
            raise overloaded(f"model: the {model} queue is full (queue_limit={n}, PLANS_QUEUE_LIMIT); retry shortly")
        limit, lease = runtime.settings.max_body_bytes, hold.lease
        with runtime.tracing.stage(outcome.span, "decode"):
            cheap = len(raws) == len(request.inputs)  # every tensor raw bytes: views, no numbers to build
            run = runtime.decoder.run
            decoded = await run(nbytes, from_grpc, request, raws, served.api, limit, lease, lease=lease, cheap=cheap)
        outputs, _ = await runtime.infer(served, decoded, outcome, hold)
        with runtime.tracing.stage(outcome.span, "encode"):
            return to_grpc(model, decoded, outputs, outcome.timing(), lease)

    # -- system shared memory ------------------------------------------------------------------------
    def registry(self) -> Registry:
        if self.runtime.shm is None:
            raise bad_request(f"system shared memory: {DISABLED}")
        return self.runtime.shm

    @guarded(authorized=True, shm=True)
    async def SystemSharedMemoryRegister(self, request: Any, context: grpc.aio.ServicerContext) -> Any:
        body = {"key": request.key, "offset": request.offset, "byte_size": request.byte_size}
        self.registry().register(request.name, body)
        return message("SystemSharedMemoryRegisterResponse")()

    @guarded(authorized=True, shm=True)
    async def SystemSharedMemoryUnregister(self, request: Any, context: grpc.aio.ServicerContext) -> Any:
        self.registry().unregister(request.name or None)  # no name: every region
        return message("SystemSharedMemoryUnregisterResponse")()

    @guarded(authorized=True, shm=True)
    async def SystemSharedMemoryStatus(self, request: Any, context: grpc.aio.ServicerContext) -> Any:
        reply = message("SystemSharedMemoryStatusResponse")()
        for region in self.registry().status(request.name or None):
            reply.regions[region["name"]].CopyFrom(reply.RegionStatus(**region))
        return reply


def _why_cancelled(remaining: float | None) -> str:
    """Why gRPC cancelled a call, from the time its deadline had left (None: it had none). The client's own timer
    usually fires first and cancels the call a moment before the server's copy of the deadline (that copy starts
    when the headers arrive): a cancel within DEADLINE_SLACK_S of the deadline is the deadline's."""
    return "its deadline passed" if remaining is not None and remaining <= DEADLINE_SLACK_S else "it cancelled the call"


def _metadata(context: grpc.aio.ServicerContext, key: str) -> str:
    """The call's metadata value under `key` ("" when absent)."""
    return dict(context.invocation_metadata() or ()).get(key, "")


RAW_METHODS = ("ModelInfer",)  # bytes in, bytes out: wire.py does the (de)serializing; stream-unary (admission.py)
METHODS = (
    "ServerLive",
    "ServerReady",
    "ModelReady",
    "ServerMetadata",
    "ModelMetadata",
    "ModelInfer",
    "ModelConfig",
    "ModelStatistics",
    "SystemSharedMemoryStatus",
    "SystemSharedMemoryRegister",
    "SystemSharedMemoryUnregister",
)


def handlers(servicer: Servicer) -> grpc.GenericRpcHandler:
    """The service's method handlers; an RPC not listed (ModelStreamInfer, the repository RPCs, ...) answers
    UNIMPLEMENTED."""
    table = {}
    for name in METHODS:
        request, response = rpc_types(name)
        coder = (
            {}
            if name in RAW_METHODS
            else {"request_deserializer": request.FromString, "response_serializer": response.SerializeToString}
        )
        kind = grpc.stream_unary_rpc_method_handler if name in RAW_METHODS else grpc.unary_unary_rpc_method_handler
        table[name] = kind(getattr(servicer, name), **coder)
    return grpc.method_handlers_generic_handler(SERVICE, table)


def address(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


async def start(runtime: Runtime, drain: Drain, budget: Budget | None = None) -> grpc.aio.Server | None:
    """Serve gRPC on grpc_host:grpc_port on the running loop (None when grpc_port is 0); a port taken fails startup.
    `budget`: the HTTP admission's, shared (None: one of gRPC's own from the settings)."""
    s = runtime.settings
    if s.grpc_port == 0:
        return None
    # gRPC's SO_REUSEPORT stays on: `plans-serve --workers N` puts N servers on the port, and the kernel spreads calls
    limit = s.max_body_bytes  # a message past it is RESOURCE_EXHAUSTED from gRPC itself, as HTTP's 413
    options = [
        ("grpc.max_receive_message_length", limit),
        ("grpc.max_send_message_length", limit),
        # no bandwidth probing: it grows every stream's flow-control window, so calls not admitted yet would be
        # buffered megabytes at a time (a read still opens the window to its whole message)
        ("grpc.http2.bdp_probe", 0),
    ]
    server = grpc.aio.server(options=options)
    budget = budget or Budget(s.max_connections, s.inflight_budget)
    servicer = SERVICERS[server] = Servicer(runtime, drain, budget)
    server.add_generic_rpc_handlers((handlers(servicer),))
    servicer.health = health.add(server, drain)
    where = address(s.grpc_host, s.grpc_port)
    try:
        bound = server.add_insecure_port(where)
    except RuntimeError as exc:
        raise RuntimeError(f"gRPC: cannot listen on {where} ({exc}); set PLANS_GRPC_PORT (0 turns gRPC off)") from None
    if bound == 0:
        raise RuntimeError(f"gRPC: cannot listen on {where}; set PLANS_GRPC_PORT (0 turns gRPC off)")
    await server.start()
    await servicer.health.start(runtime.ready)
    log.info("gRPC (Open Inference Protocol, grpc.health.v1) on %s", where)
    return server


async def stop(server: grpc.aio.Server | None) -> None:
    if server is not None:
        servicer = SERVICERS[server]
        servicer.stopping = True
        if servicer.health is not None:
            await servicer.health.stop()
        await server.stop(STOP_GRACE_S)
