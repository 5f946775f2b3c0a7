"""The service's FastAPI app on Ray Serve: replicas across a Ray cluster, autoscaled on requests in flight.

    serve run deploy.ray.serve_app:build model_dir=/abs/path/models num_gpus=1
    serve deploy deploy/ray/serve_config.yaml

Arguments are the service settings (the fields of `service.settings.Settings`, as in `PLANS_*`) plus
the deployment options below; each replica builds its own app (its engines, batcher and metrics).
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI
from ray import serve
from ray.serve import Application

from service.app import create_app
from service.settings import Settings

# Deployment options accepted beside the settings, with their defaults: one GPU per replica,
# 1 to 4 replicas aiming at 16 requests in flight each (half the default max_batch_size of 32,
# so a replica's batcher fills while its queue stays short).
DEPLOYMENT_DEFAULTS: dict[str, float] = {
    "num_gpus": 1.0,
    "num_cpus": 1.0,
    "min_replicas": 1,
    "max_replicas": 4,
    "target_ongoing_requests": 16.0,
    "max_ongoing_requests": 64,
}


@serve.deployment(name="plans")
@serve.ingress()
class PlansIngress:
    """One replica: the service app, built on the replica from the settings the driver validated."""

    def __init__(self, settings: dict[str, Any]) -> None:
        self.settings = Settings(**settings)
        self.service: FastAPI | None = None  # not `app`: Ray's ingress wrapper owns that name

    def __serve_build_asgi_app__(self) -> FastAPI:
        self.service = create_app(self.settings)
        return self.service

    def check_health(self) -> None:
        """Ray restarts a replica whose engines stopped (startup failures already fail the deploy)."""
        if self.service is not None and not self.service.state.runtime.ready:
            raise RuntimeError("plans runtime is not ready")


def deployment_options(opts: dict[str, str]) -> dict[str, Any]:
    """Ray Serve options: `num_replicas` fixes the count, else autoscaling between min and max."""
    o = {k: float(opts.get(k, v)) for k, v in DEPLOYMENT_DEFAULTS.items()}
    options: dict[str, Any] = {
        "ray_actor_options": {"num_gpus": o["num_gpus"], "num_cpus": o["num_cpus"]},
        "max_ongoing_requests": int(o["max_ongoing_requests"]),
    }
    if "num_replicas" in opts:
        return options | {"num_replicas": int(opts["num_replicas"]), "autoscaling_config": None}
    autoscaling = {
        "min_replicas": int(o["min_replicas"]),
        "max_replicas": int(o["max_replicas"]),
        "target_ongoing_requests": o["target_ongoing_requests"],
    }
    return options | {"autoscaling_config": autoscaling}


def build(args: dict[str, str]) -> Application:
    """Ray Serve's application builder: settings are checked here, on the driver, before any replica starts."""
    keys = {*DEPLOYMENT_DEFAULTS, "num_replicas"}
    opts = {k: v for k, v in args.items() if k in keys}
    # no gRPC server per replica unless asked: Ray's proxies route HTTP only to our app (Ray's own gRPC proxy wants
    # Ray-shaped servicers), and replicas sharing a node would share port 8001 unseen by Ray's routing
    settings = {"grpc_port": 0} | {k: v for k, v in args.items() if k not in keys}
    Settings(**settings)  # a bad value stops `serve run` with the service's own message
    return PlansIngress.options(**deployment_options(opts)).bind(settings)
