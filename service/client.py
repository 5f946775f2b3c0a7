"""A Python client for the v1 API (httpx + msgpack): `Client(url).predict(model, **arrays, **parameters)`.

A client on the server's machine can skip the wire: `client.shared_memory(name, byte_size)` creates and
registers a POSIX shared-memory region, and its `place(**arrays)` writes arrays there and returns the
tensor references that `predict` sends instead of the bytes.
"""

from __future__ import annotations

import secrets
from multiprocessing import shared_memory
from pathlib import Path
from typing import Any

import httpx
import msgpack
import numpy as np

from model.contract import INPUT_NAMES, LAMBDA_INPUT, PARAMETERS
from service import codec
from service.errors import ApiError

# keyword -> wire name: `lambda` is a Python keyword, so `lam=` spells it; `**{"lambda": ..}` (load_request) works too
PARAMETER_NAMES = {"lam": "lambda"} | {p: p for p in PARAMETERS}
INPUTS = tuple(n for n in INPUT_NAMES if n != LAMBDA_INPUT)  # it travels as the `lambda` parameter
INPUT_DTYPES = {n: np.dtype(np.uint8 if n == "semantic" else np.float32) for n in INPUTS}  # the contract's
DEFAULT_URL = "http://127.0.0.1:8000"


class PredictError(RuntimeError):
    """The server refused a request (its status and message), or no answer came (status None, the cause)."""

    def __init__(self, status: int | None, message: str) -> None:
        super().__init__(f"{status}: {message}" if status is not None else message)
        self.status, self.message = status, message


def base_url(url: str) -> str:
    """`http://host:port`, `host:port` (tritonclient's form) or either ending in `/v1` -> the server's root URL."""
    text = url.strip()
    text = (text if "://" in text else "http://" + text).rstrip("/")
    try:
        parsed = httpx.URL(text)
    except httpx.InvalidURL:
        parsed = httpx.URL()
    if parsed.scheme not in ("http", "https") or not parsed.host:
        raise ValueError(f"url: expected http://host:port, https://host:port or host:port, got {url!r}")
    return text.removesuffix("/v1")


def wire_array(name: str, value: Any) -> np.ndarray:
    """An input as the server would take it: its contract dtype kept, other numbers cast as the server casts
    nested lists (through float64: floats to float32, integers in range to uint8); ValueError otherwise."""
    arr, want = np.asarray(value), INPUT_DTYPES[name]
    if arr.dtype == want or (name == "bev" and arr.dtype == np.float16):
        return arr
    if arr.dtype.kind not in "iuf":
        raise ValueError(f"{name}: expected numbers ({want.name}), got dtype {arr.dtype.name}")
    wide = arr.astype(np.float64)
    if want.kind == "u":
        info = np.iinfo(want)  # type: ignore[type-var]  # numpy's stubs: a dtype of unknown kind is not one
        if wide.size and (np.any(wide != np.round(wide)) or wide.min() < info.min or wide.max() > info.max):
            raise ValueError(f"{name}: expected integers in [{info.min}, {info.max}] for {want.name}")
    return wide.astype(want)


def request_body(kwargs: dict[str, Any]) -> bytes:
    """Keyword arrays and parameters (`lam` or `lambda`, `cost_source`, `outputs`, `output_dtype`) -> a msgpack body.

    A keyword that is neither an input nor a parameter, or lambda given twice, is refused here, before anything
    is sent.
    """
    unknown = sorted(set(kwargs) - set(INPUTS) - set(PARAMETER_NAMES))
    if unknown:
        raise TypeError(
            f"predict() got an unknown argument {unknown[0]!r}; inputs: {', '.join(INPUTS)}; "
            f"parameters: lam (or lambda), {', '.join(p for p in PARAMETERS if p != 'lambda')}"
        )
    if "lam" in kwargs and "lambda" in kwargs:
        raise TypeError("predict() got both lam and lambda: they are the same parameter; give one")
    params = {
        PARAMETER_NAMES[k]: (list(v) if k == "outputs" else v)
        for k, v in kwargs.items()
        if k in PARAMETER_NAMES and v is not None
    }
    inputs = {
        k: v if isinstance(v, dict) else codec.encode_tensor(wire_array(k, v), codec.MSGPACK)
        for k, v in kwargs.items()
        if k in INPUTS
    }  # a dict is a shared-memory reference from `place`
    return msgpack.packb({"inputs": inputs, "parameters": params}, use_bin_type=True)


def load_request(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """A v1 request file (msgpack or JSON, e.g. from `plans example`) -> (arrays, parameters), the parameters under
    their wire names (`lambda`), so that both `client.predict(model, **arrays, **parameters)` and tritonclient's
    `infer(..., parameters=parameters)` take them. ValueError naming the file if it is no request."""
    body = Path(path).read_bytes()
    fmt = codec.JSON if body.lstrip()[:1] == b"{" else codec.MSGPACK  # a msgpack map never starts with '{'
    try:
        inputs, parameters = codec.request_parts(codec.load_body(body, fmt))
        arrays = codec.decode_inputs(inputs, max_bytes=len(body))  # a tensor cannot hold more than its file
    except ApiError as exc:
        raise ValueError(f"{path}: {exc.message}") from None
    if parameters is not None and not isinstance(parameters, dict):
        raise ValueError(f"{path}: parameters: expected a map, got {type(parameters).__name__}")
    return arrays, dict(parameters or {})


def read_response(response: httpx.Response) -> dict[str, np.ndarray]:
    """A predict response -> its outputs as numpy arrays (PredictError for an error status)."""
    raise_for_error(response)
    return codec.decode_outputs(msgpack.unpackb(response.content, raw=False)["outputs"])


def raise_for_error(response: httpx.Response) -> None:
    """PredictError with the server's `{"error": ...}` message (or its text) unless the status is 200."""
    if response.status_code == 200:
        return
    try:
        message = response.json()["error"]
    except (ValueError, KeyError, TypeError):
        message = response.text
    raise PredictError(response.status_code, message)


def transport_error(method: str, url: str, exc: Exception) -> PredictError:
    """A request that got no answer: the URL and the cause, as the client's own error."""
    return PredictError(None, f"{method} {url}: no answer ({type(exc).__name__}: {exc})")


class _Base:
    def __init__(self, url: str = DEFAULT_URL, token: str | None = None) -> None:
        self.url = base_url(url)
        self.headers = {"Content-Type": codec.MSGPACK, "Accept": codec.MSGPACK}
        if token:
            self.headers["Authorization"] = f"Bearer {token}"

    def _path(self, model: str) -> str:
        return f"{self.url}/v1/models/{model}/predict"


class Client(_Base):
    """Synchronous client; one connection pool, reused across calls."""

    def __init__(self, url: str = DEFAULT_URL, token: str | None = None, timeout: float = 30.0) -> None:
        super().__init__(url, token)
        self.http = httpx.Client(timeout=timeout)

    def predict(self, model: str, **kwargs: Any) -> dict[str, np.ndarray]:
        """Arrays by input name plus parameters (lam= or **{"lambda": ..}, cost_source=, outputs=, output_dtype=)
        -> outputs."""
        return read_response(self.post(self._path(model), content=request_body(kwargs), headers=self.headers))

    def post(self, url: str, **kwargs: Any) -> httpx.Response:
        """POST through the pool; a transport failure (refused, timed out, bad URL) is a PredictError."""
        try:
            return self.http.post(url, **kwargs)
        except (httpx.HTTPError, httpx.InvalidURL) as exc:
            raise transport_error("POST", url, exc) from exc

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

    def __init__(self, url: str = DEFAULT_URL, token: str | None = None, timeout: float = 30.0) -> None:
        super().__init__(url, token)
        self.http = httpx.AsyncClient(timeout=timeout)

    async def predict(self, model: str, **kwargs: Any) -> dict[str, np.ndarray]:
        """As `Client.predict`, awaited."""
        url, body = self._path(model), request_body(kwargs)
        try:
            response = await self.http.post(url, content=body, headers=self.headers)
        except (httpx.HTTPError, httpx.InvalidURL) as exc:
            raise transport_error("POST", url, exc) from exc
        return read_response(response)

    async def aclose(self) -> None:
        await self.http.aclose()

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()


class SharedArrays:
    """A shared-memory region this client created and registered.

    `place(**arrays)` -> tensor references for `predict`.
    """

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
        auth = {k: v for k, v in self.client.headers.items() if k == "Authorization"}
        raise_for_error(self.client.post(f"{self.client.url}/v2/systemsharedmemory/{path}", json=body, headers=auth))

    def place(self, **arrays: np.ndarray) -> dict[str, dict[str, Any]]:
        """Copy the arrays into the region back to back (from offset 0).

        -> {name: {"shm", "offset", "dtype", "shape"}}.
        """
        refs, offset = {}, 0
        for key, value in arrays.items():
            arr = np.ascontiguousarray(value, dtype=np.asarray(value).dtype.newbyteorder("<"))
            if offset + arr.nbytes > self.memory.size:
                raise ValueError(
                    f"{key}: {arr.nbytes} bytes at offset {offset} do not fit "
                    f"the {self.memory.size}-byte region {self.name!r}"
                )
            buf = self.memory.buf  # typeshed's `memoryview | None`: None only once closed
            assert buf is not None
            np.frombuffer(buf, arr.dtype, arr.size, offset).reshape(arr.shape)[...] = arr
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
