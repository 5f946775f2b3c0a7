"""A Python client for the v1 API (httpx + msgpack): `Client(url).predict(model, **arrays, **parameters)`.

A client on the server's machine can skip the wire: `client.shared_memory(name, byte_size)` creates and
registers a POSIX shared-memory region, and its `place(**arrays)` writes arrays there and returns the
tensor references that `predict` sends instead of the bytes.
"""
from __future__ import annotations

import secrets
from multiprocessing import shared_memory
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
    inputs = {k: v if isinstance(v, dict) else codec.encode_tensor(np.asarray(v), codec.MSGPACK) for k, v in kwargs.items() if k not in PARAMETER_NAMES}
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

    def shared_memory(self, name: str, byte_size: int) -> SharedArrays:
        """A new POSIX shared-memory object of `byte_size` bytes, registered with the server as region `name`."""
        return SharedArrays(self, name, byte_size)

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


class SharedArrays:
    """A shared-memory region this client created and registered: `place(**arrays)` -> tensor references for `predict`."""

    ALIGN = 64  # each array starts on a cache line

    def __init__(self, client: Client, name: str, byte_size: int) -> None:
        self.client, self.name = client, name
        self.memory = shared_memory.SharedMemory(f"plans_{name}_{secrets.token_hex(4)}", create=True, size=byte_size)
        try:
            self._post(f"region/{name}/register", {"key": "/" + self.memory.name, "offset": 0, "byte_size": byte_size})
        except BaseException:
            self._release()
            raise

    def _post(self, path: str, body: dict | None = None) -> None:
        r = self.client.http.post(f"{self.client.url}/v2/systemsharedmemory/{path}", json=body, headers={k: v for k, v in self.client.headers.items() if k == "Authorization"})
        if r.status_code != 200:
            raise PredictError(r.status_code, r.json().get("error", r.text) if r.headers.get("content-type") == "application/json" else r.text)

    def place(self, **arrays: np.ndarray) -> dict[str, dict[str, Any]]:
        """Copy the arrays into the region back to back (from offset 0) -> {name: {"shm", "offset", "dtype", "shape"}}."""
        refs, offset = {}, 0
        for key, value in arrays.items():
            arr = np.ascontiguousarray(value, dtype=np.asarray(value).dtype.newbyteorder("<"))
            if offset + arr.nbytes > self.memory.size:
                raise ValueError(f"{key}: {arr.nbytes} bytes at offset {offset} do not fit the {self.memory.size}-byte region {self.name!r}")
            np.frombuffer(self.memory.buf, arr.dtype, arr.size, offset).reshape(arr.shape)[...] = arr
            refs[key] = {"shm": self.name, "offset": offset, "dtype": arr.dtype.name, "shape": list(arr.shape)}
            offset += -(-arr.nbytes // self.ALIGN) * self.ALIGN
        return refs

    def _release(self) -> None:
        self.memory.close()
        self.memory.unlink()

    def close(self) -> None:
        """Unregister the region, then remove the shared-memory object."""
        try:
            self._post(f"region/{self.name}/unregister")
        finally:
            self._release()

    def __enter__(self) -> SharedArrays:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
