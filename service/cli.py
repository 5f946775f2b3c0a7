"""`plans-serve`: run the service under uvicorn (settings from flags, else `PLANS_*` environment)."""
from __future__ import annotations

import argparse
import logging
import os
import sys

import uvicorn
from pydantic import ValidationError

from service.app import LOG_FORMAT
from service.settings import Settings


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
        Settings()  # fail here, with the message, rather than inside each worker
    except ValidationError as exc:
        sys.exit(f"plans-serve: invalid settings:\n{exc}")
    logging.basicConfig(level=args.log_level.upper(), format=LOG_FORMAT)
    uvicorn.run("service.app:create_app_from_env", factory=True, host=args.host, port=args.port, workers=args.workers, log_level=args.log_level)


if __name__ == "__main__":
    main()
