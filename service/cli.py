"""`plans-serve`: run the service under uvicorn (settings from flags, else `PLANS_*` environment).

`--workers N` runs N worker processes on the port (service/workers.py; by default one per core on CPU, one with
a GPU). SIGTERM drains (service/drain.py): the listening socket closes, every request begun is answered, and
the exit status is 0.
"""

from __future__ import annotations

import argparse
import importlib.util
import logging
import os
import resource
import signal
import socket
import sys
import time
from collections.abc import Callable
from types import FrameType
from typing import Any, NoReturn

import uvicorn
from pydantic import ValidationError

from model.cli import HelpFormatter
from service import logs, workers
from service.app import create_app
from service.drain import Drain, busy_connections, counting_protocol
from service.engine import select_providers, usable_providers
from service.http_protocol import Limits, bounded_protocol
from service.memory import fix_mmap_threshold
from service.serving import serving_api
from service.settings import Settings

log = logging.getLogger("plans.cli")
EXIT_GRACE_S = 1  # s (uvicorn takes an int): after the drain, how long uvicorn may take to close connections before
# it cancels requests
LOOP = "uvloop" if importlib.util.find_spec("uvloop") else "asyncio"  # uvicorn[standard] ships it: measured faster
SPARE_FILES = 256  # descriptors kept free below the open-file limit for graphs, shared memory, gRPC and logs


class DrainingServer(uvicorn.Server):
    """uvicorn whose first SIGTERM drains: it stops listening, answers every request begun, and exits 0 within
    drain_timeout_s. A second signal, or SIGINT, stops at once. A worker also drains when its supervisor is gone."""

    def __init__(
        self,
        config: uvicorn.Config,
        drain: Drain,
        drain_timeout_s: float,
        parent: int | None = None,
        on_ready: Callable[[int], None] = lambda port: None,
    ) -> None:
        super().__init__(config)
        self.drain, self.drain_timeout_s, self.parent, self.on_ready = drain, drain_timeout_s, parent, on_ready
        self.deadline: float | None = None
        self.listening = True

    async def startup(self, sockets: list[socket.socket] | None = None) -> None:
        await super().startup(sockets=sockets)
        if self.started:  # listening, and the lifespan has loaded and warmed every model
            ports = [s.getsockname()[1] for server in getattr(self, "servers", []) for s in server.sockets]
            self.on_ready(ports[0] if ports else self.config.port)  # the port the kernel picked for port 0

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        if sig == signal.SIGTERM and self.deadline is None:  # runs between two bytecodes: just note it
            self.deadline = time.monotonic() + self.drain_timeout_s
            self.drain.begin()
            return
        super().handle_exit(sig, frame)

    async def on_tick(self, counter: int) -> bool:
        if self.parent is not None and self.deadline is None and os.getppid() != self.parent:
            log.warning("the supervisor is gone: draining")
            self.handle_exit(signal.SIGTERM, None)
        if self.deadline is not None and not self.should_exit:
            self.drain_step(self.deadline)
        return await super().on_tick(counter)

    def drain_step(self, deadline: float) -> None:
        """Stop listening (once), then exit when nothing begun is left, or at the deadline."""
        busy = busy_connections(self.server_state.connections)
        if self.listening:
            for server in getattr(self, "servers", []):
                server.close()  # new connections are refused: clients and load balancers go elsewhere
            self.listening = False
            log.info(
                "SIGTERM: stopped listening; draining %d connection(s) with a request begun, %d call(s) in the "
                "app, at most %g s",
                busy,
                self.drain.inflight,
                self.drain_timeout_s,
            )
        if (busy == 0 and self.drain.inflight == 0) or time.monotonic() >= deadline:
            log.info("drained (%d request(s) still in flight): exiting", busy)
            self.should_exit = True


def serve_one(
    settings: Settings, host: str, port: int, log_level: str, worker: bool, log_config: dict[str, Any] | None
) -> None:
    """One server process: alone, or one worker of `--workers` (its own SO_REUSEPORT socket on the port);
    `log_config` is uvicorn's (service.logs.configure)."""
    fix_mmap_threshold(settings.malloc_mmap_threshold)  # before any request buffer exists (service/memory.py)
    app = create_app(settings)
    # No limit_concurrency: uvicorn's counts open sockets, so idle ones would refuse every request; admission
    # counts requests in flight (service/admission.py), the protocol bounds connections (service/http_protocol.py)
    protocol = counting_protocol(bounded_protocol(Limits.of(settings, open_connections(settings))))
    config = uvicorn.Config(
        app,
        host=host,
        port=port,
        log_level=log_level,
        log_config=log_config,
        timeout_graceful_shutdown=EXIT_GRACE_S,
        http=protocol,
        loop=LOOP,
    )
    parent = os.getppid() if worker else None
    server = DrainingServer(
        config, app.state.drain, settings.drain_timeout_s, parent, ready_hook(settings, host, worker)
    )
    server.run(sockets=[workers.reuse_port_socket(host, port)] if worker else None)
    if not server.started:
        sys.exit(workers.STARTUP_FAILURE)


def ready_hook(settings: Settings, host: str, worker: bool) -> Callable[[int], None]:
    """What a server does once it serves: a worker tells its supervisor (which says the line once all do); a
    server alone says the line itself."""
    if worker:
        run_dir = settings.run_dir
        assert run_dir is not None  # the supervisor sets PLANS_RUN_DIR
        return lambda port: workers.mark_ready(run_dir)
    return lambda port: log.info("%s", workers.ready_message(host, port, 1, settings.models, settings.grpc_port))


def open_connections(settings: Settings) -> int:
    """PLANS_MAX_OPEN_CONNECTIONS, lowered below the open-file limit: past that limit accept fails and no
    connection can be made room for."""
    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    fits = soft - SPARE_FILES if soft != resource.RLIM_INFINITY else settings.max_open_connections
    if fits < settings.max_open_connections:
        log.warning(
            "PLANS_MAX_OPEN_CONNECTIONS=%d is above the open-file limit (%d) less %d: using %d",
            settings.max_open_connections,
            soft,
            SPARE_FILES,
            max(fits, 2),
        )
    return max(min(fits, settings.max_open_connections), 2)


def refuse_settings(exc: ValidationError, log_level: str) -> NoReturn:
    """Exit with one line per bad setting: JSON lines when PLANS_LOG_FORMAT asks for them (and is itself valid)."""
    lines = [f"plans-serve: invalid setting {'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors()]
    if os.environ.get("PLANS_LOG_FORMAT") != "json" or any(e["loc"] == ("log_format",) for e in exc.errors()):
        sys.exit("\n".join(lines))
    logs.configure("json", log_level)
    for line in lines:
        log.error("%s", line)
    sys.exit(1)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="plans-serve", description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument(
        "--host", default="127.0.0.1", help="address to listen on (HTTP, and gRPC unless told otherwise)"
    )
    parser.add_argument("--port", type=int, default=8000, help="HTTP port")
    parser.add_argument("--models", help="comma-separated presets (default: PLANS_MODELS, else wote,resworld)")
    parser.add_argument("--model-dir", help="exported graphs (default: PLANS_MODEL_DIR, else models)")
    parser.add_argument(
        "--workers",
        type=int,
        help="worker processes on the port, each loading every model (default: one per core on CPU, 1 with a GPU)",
    )
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)  # one of --workers' processes
    parser.add_argument("--log-level", default="info", help="uvicorn's and the service's log level")
    args = parser.parse_args(argv)
    if args.workers is not None and args.workers < 1:
        parser.error(f"--workers: expected at least 1, got {args.workers}")
    for flag, env in (("models", "PLANS_MODELS"), ("model_dir", "PLANS_MODEL_DIR")):
        if getattr(args, flag):
            os.environ[env] = getattr(args, flag)
    os.environ.setdefault("PLANS_GRPC_HOST", args.host)  # gRPC listens where HTTP does unless told otherwise
    try:
        settings = Settings()  # fail here, with the message, rather than inside each worker
    except ValidationError as exc:  # one line per bad setting; inputs are hidden (a token must not be echoed)
        refuse_settings(exc, args.log_level)
    log_config = logs.configure(settings.log_format, args.log_level)
    count = 1 if args.worker else args.workers or workers.default_workers(settings.providers or usable_providers())
    if count == 1:
        serve_one(settings, args.host, args.port, args.log_level, args.worker, log_config)
        return
    try:  # a missing or altered graph is refused here, in one line, rather than once by each worker
        for model in settings.models:
            serving_api(model, settings).check_files(quiet=True)
    except Exception as exc:
        log.error("startup refused: %s", exc)
        sys.exit(workers.STARTUP_FAILURE)
    # the providers are resolved here, once: the workers get what runs, and a skipped one is warned of in one line
    os.environ["PLANS_PROVIDERS"] = ",".join(select_providers(settings.providers or usable_providers()))
    try:
        status = workers.serve(
            count,
            args.host,
            args.port,
            args.log_level,
            settings.drain_timeout_s,
            threads_set="PLANS_THREADS" in os.environ,
            models=settings.models,
            grpc_port=settings.grpc_port,
        )
    except OSError as exc:  # the port is taken, or the host is not ours
        sys.exit(f"plans-serve: cannot listen on {args.host}:{args.port}: {exc.strerror}")
    sys.exit(status)


if __name__ == "__main__":
    main()
