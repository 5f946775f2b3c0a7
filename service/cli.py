"""`plans-serve`: run the service under uvicorn (settings from flags, else `PLANS_*` environment)."""
from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import time
from types import FrameType

import uvicorn
from pydantic import ValidationError

from service.app import LOG_FORMAT, create_app
from service.drain import Drain
from service.settings import Settings

log = logging.getLogger("plans.cli")
STARTUP_FAILURE = 3  # uvicorn's exit status when the app's startup fails
EXIT_GRACE_S = 1.0  # after the drain: how long uvicorn may take to close connections


class DrainingServer(uvicorn.Server):
    """uvicorn whose first SIGTERM drains (new requests 503, admitted ones finish), then exits 0 within drain_timeout_s."""

    def __init__(self, config: uvicorn.Config, drain: Drain, drain_timeout_s: float) -> None:
        super().__init__(config)
        self.drain, self.drain_timeout_s = drain, drain_timeout_s
        self.drain_deadline: float | None = None

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        if sig == signal.SIGTERM and self.drain_deadline is None:  # a second signal stops at once
            self.drain_deadline = time.monotonic() + self.drain_timeout_s
            self.drain.draining = True
            log.info("SIGTERM: draining %d request(s) in flight, at most %g s", self.drain.inflight, self.drain_timeout_s)
            return
        super().handle_exit(sig, frame)

    async def on_tick(self, counter: int) -> bool:
        if self.drain_deadline is not None and not self.should_exit and (self.drain.idle or time.monotonic() >= self.drain_deadline):
            log.info("drained (%d request(s) still in flight): exiting", self.drain.inflight)
            self.should_exit = True
        return await super().on_tick(counter)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8000)
    parser.add_argument("--models", help="comma-separated presets (default: wote,resworld)")
    parser.add_argument("--model-dir", help="exported graphs (default: models)")
    parser.add_argument("--workers", type=int, default=1, help="uvicorn worker processes, each loading every model")
    parser.add_argument("--log-level", default="info")
    args = parser.parse_args(argv)
    for flag, env in (("models", "PLANS_MODELS"), ("model_dir", "PLANS_MODEL_DIR")):
        if getattr(args, flag):
            os.environ[env] = getattr(args, flag)
    try:
        settings = Settings()  # fail here, with the message, rather than inside each worker
    except ValidationError as exc:
        sys.exit(f"plans-serve: invalid settings:\n{exc}")
    logging.basicConfig(level=args.log_level.upper(), format=LOG_FORMAT)
    if args.workers > 1:  # uvicorn's own workers: SIGTERM stops accepting and finishes what is in flight
        uvicorn.run("service.app:create_app_from_env", factory=True, host=args.host, port=args.port, workers=args.workers,
                    log_level=args.log_level, timeout_graceful_shutdown=settings.drain_timeout_s)
        return
    app = create_app(settings)
    config = uvicorn.Config(app, host=args.host, port=args.port, log_level=args.log_level, timeout_graceful_shutdown=EXIT_GRACE_S)
    server = DrainingServer(config, app.state.drain, settings.drain_timeout_s)
    server.run()
    if not server.started:
        sys.exit(STARTUP_FAILURE)


if __name__ == "__main__":
    main()
