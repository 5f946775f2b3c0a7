"""Every knob of the service in one pydantic-settings class (environment variables `PLANS_*`)."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from service.engine import DEFAULT_PROVIDERS, OPT_LEVELS

KNOWN_MODELS = ("wote", "resworld")  # the presets; the service cannot import model.config (torch)

CommaList = Annotated[list[str], NoDecode]  # "a,b" or '["a","b"]' in the environment


class Settings(BaseSettings):
    """Service settings; an invalid value stops startup with a message saying what to fix."""

    model_config = SettingsConfigDict(env_prefix="PLANS_", extra="forbid")

    model_dir: Path = Field(Path("models"), description="exported graphs: MODEL_DIR/<preset>/<graph>.onnx")
    models: CommaList = Field(list(KNOWN_MODELS), description="presets to serve")
    providers: CommaList = Field(list(DEFAULT_PROVIDERS), description="ONNX Runtime execution providers, in order")
    threads: int = Field(0, ge=0, description="intra-op threads per session; 0 lets ONNX Runtime choose")
    optimization: str = Field("all", description="ONNX Runtime graph optimization level")
    warmup: bool = Field(True, description="run each graph once before reporting ready")
    max_batch_size: int = Field(32, ge=1, le=4096, description="samples per engine call (and per request)")
    max_queue_delay_ms: float = Field(0.0, ge=0.0, le=1000.0, description="longest wait for a batch to fill; 0: take what queued while the engine was busy")
    queue_limit: int = Field(256, ge=1, description="requests waiting per model before 503")
    request_timeout_s: float = Field(10.0, gt=0.0, description="a request waiting longer gets 504")
    max_body_bytes: int = Field(64 << 20, ge=1024, description="largest request body (413 above)")
    max_anchors: int = Field(8192, ge=1, le=8192, description="largest A per request (the export allows 8192)")
    max_history: int = Field(256, ge=2, le=256, description="largest history length L (the export allows 256)")
    api_token: SecretStr | None = Field(None, description="bearer token required on inference routes when set")
    stats_window_s: float = Field(60.0, gt=0.0, description="sliding window of /v1/stats")
    shared_memory: bool = Field(False, description="serve the V2 system shared-memory extension (regions under /dev/shm) to colocated clients")
    drain_timeout_s: float = Field(15.0, gt=0.0, le=3600.0, description="after SIGTERM: longest wait for admitted requests before exit")

    @field_validator("models", "providers", mode="before")
    @classmethod
    def _split(cls, value: object) -> object:
        if isinstance(value, str):
            text = value.strip()
            if text.startswith("["):
                return json.loads(text)
            return [v.strip() for v in text.split(",") if v.strip()]
        return value

    @field_validator("models")
    @classmethod
    def _known_models(cls, value: list[str]) -> list[str]:
        unknown = [m for m in value if m not in KNOWN_MODELS]
        if unknown or not value:
            raise ValueError(f"PLANS_MODELS must name some of {', '.join(KNOWN_MODELS)}; got {value}")
        if len(set(value)) != len(value):
            raise ValueError(f"PLANS_MODELS names a model twice: {value}")
        return value

    @field_validator("providers")
    @classmethod
    def _some_provider(cls, value: list[str]) -> list[str]:
        if not value or not all(p.endswith("ExecutionProvider") for p in value):
            raise ValueError(f"PLANS_PROVIDERS must be ONNX Runtime provider names like CPUExecutionProvider; got {value}")
        return value

    @field_validator("optimization")
    @classmethod
    def _level(cls, value: str) -> str:
        if value not in OPT_LEVELS:
            raise ValueError(f"PLANS_OPTIMIZATION must be one of {', '.join(OPT_LEVELS)}; got {value!r}")
        return value

    @field_validator("api_token")
    @classmethod
    def _token_length(cls, value: SecretStr | None) -> SecretStr | None:
        if value is not None and len(value.get_secret_value()) < 16:
            raise ValueError("PLANS_API_TOKEN must be at least 16 characters (or unset to disable auth)")
        return value

    def graph_path(self, model: str, graph: str) -> Path:
        """Where the exported graph `graph` of preset `model` lies."""
        return self.model_dir / model / f"{graph}.onnx"
