"""A Python client for the v1 API (httpx + msgpack): `Client(url).predict(model, **arrays, **parameters)`."""
from __future__ import annotations

from typing import Any

import httpx
import msgpack
import numpy as np

from service import codec

PARAMETER_NAMES = {"lam": "lambda", "cost_source": "cost_source", "outputs": "outputs", "output_dtype": "output_dtype"}


class PredictError(RuntimeError):
    """The server refused a request: its status and message."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(f"{status}: {message}")
        self.status, self.message = status, message


def request_body(kwargs: dict[str, Any]) -> bytes:
    """Keyword arrays and parameters (`lam`, `cost_source`, `outputs`, `output_dtype`) -> a msgpack body."""
    params = {PARAMETER_NAMES[k]: (list(v) if k == "outputs" else v) for k, v in kwargs.items() if k in PARAMETER_NAMES and v is not None}
    inputs = {k: codec.encode_tensor(np.asarray(v), codec.MSGPACK) for k, v in kwargs.items() if k not in PARAMETER_NAMES}
    return msgpack.packb({"inputs": inputs, "parameters": params}, use_bin_type=True)


def read_response(response: httpx.Response) -> dict[str, np.ndarray]:
    """A predict response -> its outputs as numpy arrays (PredictError for an error status)."""
    if response.status_code != 200:
        try:
            message = response.json()["error"]
        except (ValueError, KeyError):
            message = response.text
        raise PredictError(response.status_code, message)
    return codec.decode_outputs(msgpack.unpackb(response.content, raw=False)["outputs"])


class _Base:
    def __init__(self, url: str = "http://127.0.0.1:8000", token: str | None = None) -> None:
        self.url = url.rstrip("/")
        self.headers = {"Content-Type": codec.MSGPACK, "Accept": codec.MSGPACK}
        if token:
            self.headers["Authorization"] = f"Bearer {token}"

    def _path(self, model: str) -> str:
        return f"{self.url}/v1/models/{model}/predict"


class Client(_Base):
    """Synchronous client; one connection pool, reused across calls."""

    def __init__(self, url: str = "http://127.0.0.1:8000", token: str | None = None, timeout: float = 30.0) -> None:
        super().__init__(url, token)
        self.http = httpx.Client(timeout=timeout)

    def predict(self, model: str, **kwargs: Any) -> dict[str, np.ndarray]:
        """Arrays by input name plus parameters (lam=, cost_source=, outputs=, output_dtype=) -> outputs."""
        return read_response(self.http.post(self._path(model), content=request_body(kwargs), headers=self.headers))

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class AsyncClient(_Base):
    """Asynchronous client for asyncio callers."""

    def __init__(self, url: str = "http://127.0.0.1:8000", token: str | None = None, timeout: float = 30.0) -> None:
        super().__init__(url, token)
        self.http = httpx.AsyncClient(timeout=timeout)

    async def predict(self, model: str, **kwargs: Any) -> dict[str, np.ndarray]:
        """As `Client.predict`, awaited."""
        return read_response(await self.http.post(self._path(model), content=request_body(kwargs), headers=self.headers))

    async def aclose(self) -> None:
        await self.http.aclose()

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()
