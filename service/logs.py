"""How `plans-serve` writes its log: text lines (the default) or, with `PLANS_LOG_FORMAT=json`, one JSON object a
line, for a log shipper to read without a pattern per logger.

`configure` sets the root logger up for one process (the supervisor and each worker call it); uvicorn's and grpc's
own Python loggers then reach the same handler. `access` is the one access line of an inference request, HTTP or
gRPC, with its fields as `extra=` so that the JSON form carries them as keys.
"""

from __future__ import annotations

import json
import logging
import sys
import threading
from datetime import UTC, datetime
from types import TracebackType
from typing import Any, Literal, Protocol

LogFormat = Literal["text", "json"]
TEXT_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
ACCESS = logging.getLogger("plans.access")
# what every LogRecord has: anything else on a record came through `extra=` and becomes a key of its own
_STANDARD = set(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {"message", "asctime", "color_message"}
_UVICORN_ACCESS_ARGS = ("client", "method", "path", "http_version", "status")  # uvicorn's access line, in order


class Timed(Protocol):
    """What an access line reads of a request (service.runtime.Outcome)."""

    protocol: str
    request_id: str | None
    queue_s: float | None
    compute_s: float | None


class JsonFormatter(logging.Formatter):
    """One JSON object a line: time (ISO 8601, UTC), level, logger, message, pid, then the record's extra fields;
    a traceback as the string `exc_info`."""

    def format(self, record: logging.LogRecord) -> str:
        line: dict[str, Any] = {
            "time": datetime.fromtimestamp(record.created, UTC).isoformat(timespec="milliseconds"),
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
            "pid": record.process,
        }
        line |= {k: v for k, v in vars(record).items() if k not in _STANDARD}
        if record.name == "uvicorn.access" and isinstance(record.args, tuple) and len(record.args) == 5:
            line |= dict(zip(_UVICORN_ACCESS_ARGS, record.args, strict=True))
        if record.exc_info:
            line["exc_info"] = self.formatException(record.exc_info)
        if record.stack_info:
            line["stack_info"] = self.formatStack(record.stack_info)
        return json.dumps(line, default=str)  # default: a value of no JSON type is written as its str


def configure(log_format: LogFormat, level: str) -> dict[str, Any] | None:
    """Set up this process's logging; returns the `log_config` to give uvicorn (None: leave logging as set here).

    Text keeps uvicorn's own configuration (its `INFO:     ...` lines) beside ours. JSON gives every logger the one
    handler on stderr: uvicorn's loggers propagate to it, and Python warnings and uncaught exceptions are logged
    rather than printed, so that no line of the process is anything but JSON."""
    if log_format == "text":
        logging.basicConfig(level=level.upper(), format=TEXT_FORMAT)
        from uvicorn.config import LOGGING_CONFIG  # uvicorn's default, what it applies when given nothing

        return LOGGING_CONFIG
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter())
    logging.basicConfig(level=level.upper(), handlers=[handler], force=True)
    logging.captureWarnings(True)
    sys.excepthook = _log_uncaught
    threading.excepthook = lambda args: _log_uncaught(args.exc_type, args.exc_value, args.exc_traceback)
    return None


def _log_uncaught(kind: type[BaseException], exc: BaseException | None, tb: TracebackType | None) -> None:
    if exc is not None and not isinstance(exc, SystemExit | KeyboardInterrupt):
        logging.getLogger("plans").critical("uncaught %s: %s", kind.__name__, exc, exc_info=(kind, exc, tb))


def access(model: str, status: int, outcome: Timed, why: str = "") -> None:
    """The access line of one inference request (INFO on `plans.access`): `wote http 200 id=7 queue 0.1 ms, compute
    0.5 ms`; for a client gone away (`why` says how) the line it always had, `wote: client went away after ...`."""
    if not ACCESS.isEnabledFor(logging.INFO):  # the benchmarks run at warning: no record is built per request
        return
    queue_ms = None if outcome.queue_s is None else round(outcome.queue_s * 1e3, 3)
    compute_ms = None if outcome.compute_s is None else round(outcome.compute_s * 1e3, 3)
    fields = {"request_id": outcome.request_id, "model": model, "protocol": outcome.protocol, "status": status}
    extra = fields | {"queue_ms": queue_ms, "compute_ms": compute_ms}
    if why:
        ACCESS.info("%s: %s", model, why, extra=extra)
        return
    rid = f" id={outcome.request_id}" if outcome.request_id is not None else ""
    timing = f" queue {queue_ms} ms, compute {compute_ms} ms" if queue_ms is not None else ""
    ACCESS.info("%s %s %d%s%s", model, outcome.protocol, status, rid, timing, extra=extra)
