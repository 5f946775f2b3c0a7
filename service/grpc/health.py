"""`grpc.health.v1.Health` on the gRPC port: grpcio-health-checking's own asyncio servicer, told about the drain.

The port opens only once every model is loaded and warm (the app's lifespan starts gRPC after the runtime), and
then both names a probe may ask for, "" (the server) and `inference.GRPCInferenceService`, are SERVING. A drain
makes them NOT_SERVING for good: a Check sees it at its first moment (it reads the drain itself), a Watch within
FOLLOW_S (the servicer is told by a task that follows the drain, which SIGTERM's handler sets without a loop
callback to hook). Health calls are not counted in the drain: an open Watch must not hold the shutdown.
"""

from __future__ import annotations

import asyncio
import contextlib
from typing import Any

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from service.drain import Drain
from service.grpc.messages import SERVICE

SERVICES = ("", SERVICE)  # the whole server, and the inference service by its full name
FOLLOW_S = 0.05  # how often the follower looks at the drain (the Watch streams' delay at most)
SERVING, NOT_SERVING = health_pb2.HealthCheckResponse.SERVING, health_pb2.HealthCheckResponse.NOT_SERVING


class Health(health.aio.HealthServicer):
    """The package's servicer, whose statuses follow the models' readiness and the drain."""

    def __init__(self, drain: Drain) -> None:
        super().__init__()
        self.drain = drain
        self.follower: asyncio.Task[None] | None = None

    async def start(self, ready: bool) -> None:
        """Publish every service as SERVING (`ready`) or NOT_SERVING, and follow the drain from now on."""
        for name in SERVICES:
            await self.set(name, SERVING if ready else NOT_SERVING)
        self.follower = asyncio.create_task(self._follow(), name="plans-grpc-health")

    async def Check(self, request: Any, context: grpc.aio.ServicerContext) -> Any:
        if self.drain.draining:  # the first moment of a drain, before the follower's next look
            await self.enter_graceful_shutdown()
        return await super().Check(request, context)

    async def _follow(self) -> None:
        while not self.drain.draining:
            await asyncio.sleep(FOLLOW_S)
        await self.enter_graceful_shutdown()  # NOT_SERVING for every service, and every Watch told

    async def stop(self) -> None:
        await self.enter_graceful_shutdown()
        if self.follower is not None:
            self.follower.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self.follower


def add(server: grpc.aio.Server, drain: Drain) -> Health:
    """Serve grpc.health.v1 on `server`; start it once the server runs."""
    servicer = Health(drain)
    health_pb2_grpc.add_HealthServicer_to_server(servicer, server)
    return servicer
