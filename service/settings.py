"""Every knob of the service in one pydantic-settings class (environment variables `PLANS_*`)."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Annotated

from pydantic import Field, SecretStr, ValidationInfo, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from model.contract import DIM_RANGES, PRESET_NAMES
from service.logs import LogFormat
from service.ort_names import OPT_LEVEL_NAMES

CommaList = Annotated[list[str], NoDecode]  # "a,b" or '["a","b"]' in the environment
IntList = Annotated[list[int], NoDecode]
SHM_PREFIX = re.compile(r"/[A-Za-z0-9_][A-Za-z0-9_.-]*")  # the start of a key: a slash, then a key's characters


class Settings(BaseSettings):
    """Service settings; an invalid value stops startup with a message saying what to fix."""

    model_config = SettingsConfigDict(
        env_prefix="PLANS_", extra="forbid", hide_input_in_errors=True
    )  # never echo a token

    model_dir: Path = Field(Path("models"), description="exported graphs: MODEL_DIR/<preset>/<graph>.onnx")
    models: CommaList = Field(list(PRESET_NAMES), description="presets to serve")
    providers: CommaList = Field(
        [],
        description="ONNX Runtime execution providers, in order (empty, the default: "
        "those of TensorRT, CUDA, CPU that this machine can run, probed when the engines start)",
    )
    threads: int = Field(0, ge=0, description="intra-op threads per session; 0 lets ONNX Runtime choose")
    spin: bool = Field(
        False,
        description="let ONNX Runtime's intra-op threads spin while waiting for work "
        "(faster alone, slower under load on a few cores: docs/bench.md)",
    )
    optimization: str = Field("all", description="ONNX Runtime graph optimization level")
    trace_sample: float = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="share of traces sampled (OpenTelemetry, OTLP/HTTP to OTEL_EXPORTER_OTLP_ENDPOINT); 0: off",
    )
    inline_alone: bool = Field(
        True,
        description="a request alone in its worker decodes (up to 2 MiB) and runs (a key that computes within "
        "5 ms) on the event loop, on the idle_threads sessions: no thread hops",
    )
    idle_threads: int = Field(
        0,
        ge=0,
        description="intra-op threads of a second session per graph, which runs a request that is alone in its "
        "worker; 0: none (on 2 cores without spinning a second thread gained nothing: docs/bench.md)",
    )
    warmup: bool = Field(True, description="run each graph once before reporting ready")
    max_batch_size: int = Field(
        32, ge=1, le=DIM_RANGES["batch"][1], description="samples per engine call (and per request)"
    )
    max_queue_delay_ms: float = Field(
        0.0,
        ge=0.0,
        le=1000.0,
        description="longest wait for a batch to fill; 0: take what queued while the engine was busy",
    )
    queue_limit: int = Field(256, ge=1, description="requests waiting per model before 503")
    priority_levels: int = Field(
        2, ge=1, le=16, description="request priority levels (V2 `priority`: 1 is served first, and shed last)"
    )
    default_priority: int = Field(
        2, ge=1, le=16, description="the level of a request without a priority (at most priority_levels)"
    )
    request_timeout_s: float = Field(10.0, gt=0.0, description="a request waiting longer gets 504")
    max_body_bytes: int = Field(64 << 20, ge=1024, description="largest request body (413 above)")
    max_inflight_bytes: int | None = Field(
        None,
        ge=1024,
        description="request body bytes admitted at once (declared "
        "Content-Length; chunked bodies as they arrive): 503 past it, nothing "
        "read; unset: 4 x max_body_bytes",
    )
    max_connections: int = Field(512, ge=1, description="requests in flight at once, probes excepted: 503 past it")
    body_timeout_s: float = Field(
        30.0,
        gt=0.0,
        le=3600.0,
        description="longest wait for a request's headers and "
        "for each chunk of its body: 408 and the connection closed past it",
    )
    max_header_bytes: int = Field(
        64 << 10, ge=1024, le=16 << 20, description="a request's line and headers together: 431 and closed past it"
    )
    max_headers: int = Field(100, ge=8, le=10_000, description="headers per request: 431 and closed past it")
    max_header_value_bytes: int = Field(
        8 << 10, ge=256, le=16 << 20, description="one header's value: 431 and closed past it"
    )
    max_url_bytes: int = Field(8 << 10, ge=256, le=16 << 20, description="a request's URL: 414 and closed past it")
    idle_timeout_s: float = Field(
        5.0, gt=0.0, le=3600.0, description="a new connection that sends nothing for this long is closed"
    )
    max_open_connections: int = Field(
        4096,
        ge=2,
        description="open HTTP connections; one more closes the connection waiting longest with no request in "
        "the app (kept below the process's open-file limit)",
    )
    send_timeout_s: float = Field(
        30.0,
        gt=0.0,
        le=3600.0,
        description="longest wait for a client to take an answer that filled the send buffer: the connection is "
        "dropped past it (the answer's unsent bytes count against max_inflight_bytes meanwhile)",
    )
    decode_offload_bytes: int = Field(1 << 20, ge=0, description="bodies this large decode in a worker thread")
    decode_threads: int = Field(2, ge=1, le=64, description="large bodies decoded at once")
    malloc_mmap_threshold: int = Field(
        0,
        ge=0,
        le=32 << 20,
        description="allocations this large get their own mapping, returned to the OS when freed (glibc's "
        "M_MMAP_THRESHOLD, fixed; 131072 bounds RSS at about 25% of throughput: docs/bench.md); 0: glibc's dynamic "
        "default",
    )
    max_anchors: int | None = Field(None, ge=1, description="largest A per request; unset: the graphs' exported range")
    render_max_anchors: int = Field(
        1024,
        ge=1,
        le=1 << 16,
        description="anchors a render draws at most: the chosen, the native best and those of highest fused score "
        "(the drawing holds the GIL for about 0.15 ms per anchor and panel); the legend says how many were drawn",
    )
    max_history: int | None = Field(
        None, ge=2, description="largest history length L; unset: the graphs' exported range"
    )
    api_token: SecretStr | None = Field(None, description="bearer token required on inference routes when set")
    stats_window_s: float = Field(60.0, gt=0.0, description="sliding window of /v1/stats")
    shared_memory: bool = Field(
        False, description="serve the V2 system shared-memory extension (regions under /dev/shm) to colocated clients"
    )
    max_shm_read_bytes: int | None = Field(
        None,
        ge=1024,
        description="bytes one request may read from shared-memory regions, all its inputs together (413 past it, "
        "checked before a byte is read); unset: max_body_bytes",
    )
    drain_timeout_s: float = Field(
        15.0, gt=0.0, le=3600.0, description="after SIGTERM: longest wait for admitted requests before exit"
    )
    grpc_port: int = Field(
        8001, ge=0, le=65535, description="the Open Inference Protocol over gRPC (Triton's port); 0 turns it off"
    )
    grpc_host: str = Field("127.0.0.1", description="the gRPC listen address (plans-serve sets it to its --host)")
    shm_key_prefix: str = Field(
        "/plans_",
        description="only shared-memory keys that start so can be registered; several prefixes comma-separated "
        "(perf_analyzer's keys are '/' and a tensor's name: docs/bench.md)",
    )
    shm_allowed_uids: IntList = Field(
        [], description="users besides the server's own whose objects can be registered as shared-memory regions"
    )
    shm_token: SecretStr | None = Field(
        None, description="when set, the shared-memory routes also need it in the Plans-Shm-Token header"
    )
    workers: int = Field(1, ge=1, description="worker processes serving the port (plans-serve --workers sets it)")
    run_dir: Path | None = Field(
        None,
        description="the private directory the workers of one plans-serve share "
        "(metrics, stats, shared-memory table); plans-serve sets it",
    )
    log_format: LogFormat = Field(
        "text", description="plans-serve's log lines: text, or json (one object a line: time, level, logger, ...)"
    )

    @field_validator("models", "providers", "shm_allowed_uids", mode="before")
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
        unknown = [m for m in value if m not in PRESET_NAMES]
        if unknown or not value:
            raise ValueError(f"PLANS_MODELS must name some of {', '.join(PRESET_NAMES)}; got {value}")
        if len(set(value)) != len(value):
            raise ValueError(f"PLANS_MODELS names a model twice: {value}")
        return value

    @field_validator("providers")
    @classmethod
    def _some_provider(cls, value: list[str]) -> list[str]:
        if not all(p.endswith("ExecutionProvider") for p in value):  # empty: the engines pick what runs here
            raise ValueError(
                f"PLANS_PROVIDERS must be ONNX Runtime provider names like CPUExecutionProvider; got {value}"
            )
        return value

    @field_validator("optimization")
    @classmethod
    def _level(cls, value: str) -> str:
        if value not in OPT_LEVEL_NAMES:
            raise ValueError(f"PLANS_OPTIMIZATION must be one of {', '.join(OPT_LEVEL_NAMES)}; got {value!r}")
        return value

    @property
    def inflight_budget(self) -> int:
        """max_inflight_bytes, its default filled in (by _budget_fits_a_body, when the settings were made)."""
        return self.max_inflight_bytes or 4 * self.max_body_bytes

    @model_validator(mode="after")
    def _budget_fits_a_body(self) -> Settings:
        if self.max_inflight_bytes is None:
            self.max_inflight_bytes = 4 * self.max_body_bytes
        elif self.max_inflight_bytes < self.max_body_bytes:
            raise ValueError(
                f"PLANS_MAX_INFLIGHT_BYTES ({self.max_inflight_bytes}) must be at least "
                f"PLANS_MAX_BODY_BYTES ({self.max_body_bytes}), or the largest body is never admitted"
            )
        return self

    @model_validator(mode="after")
    def _default_priority_is_a_level(self) -> Settings:
        if self.default_priority > self.priority_levels:
            raise ValueError(
                f"PLANS_DEFAULT_PRIORITY ({self.default_priority}) must be one of the "
                f"PLANS_PRIORITY_LEVELS ({self.priority_levels}) levels"
            )
        return self

    @field_validator("api_token", "shm_token")
    @classmethod
    def _token_length(cls, value: SecretStr | None, info: ValidationInfo) -> SecretStr | None:
        if value is not None and len(value.get_secret_value()) < 16:
            raise ValueError(f"PLANS_{str(info.field_name).upper()} must be at least 16 characters (or unset)")
        return value

    @field_validator("shm_key_prefix")
    @classmethod
    def _prefix(cls, value: str) -> str:
        if not all(SHM_PREFIX.fullmatch(p) for p in value.split(",")):  # a bare "/" would let every object in
            raise ValueError(
                f"PLANS_SHM_KEY_PREFIX must be '/' and at least one of letters, digits, '_', '.', '-' (several: "
                f"comma-separated); got {value!r}"
            )
        return value

    def graph_path(self, model: str, graph: str) -> Path:
        """Where the exported graph `graph` of preset `model` lies."""
        return self.model_dir / model / f"{graph}.onnx"
