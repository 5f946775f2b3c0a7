"""Request bodies and end-to-end callers for each wire format, built with the service's own codec
(v1 msgpack / JSON) and with Triton's own client (KServe V2 binary), never re-implemented here.

`TRANSPORTS` maps a transport name to a caller class: `caller(url, model, outputs)(feeds) -> outputs`.
A new transport (fp16 on the wire, shared memory) is one more entry."""

from __future__ import annotations

import http.client
import json
import re
from collections.abc import Callable
from urllib.parse import urlsplit

import msgpack
import numpy as np
import tritonclient.http as triton
from tritonclient.utils import np_to_triton_dtype

from bench.loadgen import Body
from model.contract import HIDDEN_BY_DEFAULT, V2_HEADER
from service import codec
from service.client import Client, request_body

HIDDEN = HIDDEN_BY_DEFAULT  # the service's default outputs are all the others (the bench modules read it here)


def split_feeds(feeds: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """Graph feeds -> wire inputs and request parameters (`lam` is the `lambda` parameter on the wire)."""
    inputs = {k: v for k, v in feeds.items() if k != "lam"}
    return inputs, ({"lambda": float(feeds["lam"][0])} if "lam" in feeds else {})


def batch_of(feeds: dict[str, np.ndarray]) -> int:
    return next(iter(feeds.values())).shape[0]


def msgpack_body(feeds: dict[str, np.ndarray]) -> Body:
    """The v1 msgpack request, as `service.client` encodes it."""
    inputs, params = split_feeds(feeds)
    return Body(
        request_body({**inputs, **({"lam": params["lambda"]} if params else {})}),
        codec.MSGPACK,
        samples=batch_of(feeds),
    )


def json_body(feeds: dict[str, np.ndarray]) -> Body:
    """The v1 JSON request (base64 tensor data), encoded with the service's codec."""
    inputs, params = split_feeds(feeds)
    obj = {"inputs": {n: codec.encode_tensor(a, codec.JSON) for n, a in inputs.items()}, "parameters": params}
    return Body(codec.dump_body(obj, codec.JSON), codec.JSON, samples=batch_of(feeds))


def v2_request(feeds: dict[str, np.ndarray], outputs: list[str]) -> tuple[list, list, dict]:
    """tritonclient inputs (binary data), requested outputs (binary) and parameters."""
    inputs, params = split_feeds(feeds)
    infer_inputs = []
    for name, a in inputs.items():
        i = triton.InferInput(name, list(a.shape), np_to_triton_dtype(a.dtype))
        i.set_data_from_numpy(a, binary_data=True)
        infer_inputs.append(i)
    return infer_inputs, [triton.InferRequestedOutput(n, binary_data=True) for n in outputs], params


def v2_body(feeds: dict[str, np.ndarray], outputs: list[str]) -> Body:
    """The KServe V2 request with binary tensor data, exactly as tritonclient builds it."""
    inputs, requested, params = v2_request(feeds, outputs)
    data, json_size = triton.InferenceServerClient.generate_request_body(inputs, requested, parameters=params)
    header = f"{V2_HEADER}: {json_size}" if json_size is not None else ""
    return Body(data, "application/octet-stream", header, samples=batch_of(feeds))


BODIES: dict[str, Callable[[dict[str, np.ndarray], list[str]], Body]] = {
    "msgpack": lambda feeds, outputs: msgpack_body(feeds),
    "json": lambda feeds, outputs: json_body(feeds),
    "v2": v2_body,
}


def server_timing(header: str | None) -> dict[str, float]:
    """`Server-Timing: queue;dur=.., compute;dur=.., total;dur=..` -> {name: ms}."""
    return {m[0]: float(m[1]) for m in re.findall(r"(\w+);dur=([0-9.eE+-]+)", header or "")}


class V1Caller:
    """One keep-alive connection POSTing v1 requests; encodes, sends, decodes on every call."""

    fmt = codec.MSGPACK

    def __init__(self, url: str, model: str, outputs: list[str]) -> None:
        u = urlsplit(url)
        self.conn = http.client.HTTPConnection(u.hostname, u.port, timeout=60)
        self.path = f"/v1/models/{model}/predict"
        self.last_timing: dict[str, float] = {}

    def body(self, feeds: dict[str, np.ndarray]) -> Body:
        return msgpack_body(feeds)

    def __call__(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        body = self.body(feeds)
        headers = {"Content-Type": body.content_type, "Accept": self.fmt}
        try:
            self.conn.request("POST", self.path, body=body.data, headers=headers)
        except (BrokenPipeError, ConnectionResetError):  # idle past the server's keep-alive while the body was built
            self.conn.close()
            self.conn.request("POST", self.path, body=body.data, headers=headers)
        r = self.conn.getresponse()
        data = r.read()
        if r.status != 200:
            raise RuntimeError(f"{self.path}: HTTP {r.status}: {data[:300]!r}")
        self.last_timing = server_timing(r.getheader("Server-Timing"))
        obj = msgpack.unpackb(data, raw=False) if self.fmt == codec.MSGPACK else json.loads(data)
        return codec.decode_outputs(obj["outputs"])

    def close(self) -> None:
        self.conn.close()


class JsonCaller(V1Caller):
    fmt = codec.JSON

    def body(self, feeds: dict[str, np.ndarray]) -> Body:
        return json_body(feeds)


class V2Caller:
    """tritonclient.http, binary tensor data both ways: what a Triton user would run."""

    def __init__(self, url: str, model: str, outputs: list[str]) -> None:
        self.client = triton.InferenceServerClient(urlsplit(url).netloc, connection_timeout=60, network_timeout=60)
        self.model, self.outputs = model, outputs
        self.last_timing: dict[str, float] = {}

    def __call__(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        inputs, requested, params = v2_request(feeds, self.outputs)
        result = self.client.infer(self.model, inputs, outputs=requested, parameters=params)
        return {n: result.as_numpy(n) for n in self.outputs}

    def close(self) -> None:
        self.client.close()


class Fp16Caller(V1Caller):
    """v1 msgpack with fp16 on the wire both ways: `bev` as float16 (a planner whose features are fp16 already:
    converted once per feeds, outside the timed call) and `output_dtype=float16`."""

    rtol, atol = 2e-3, 2e-3  # float16 outputs of the same (fp16-rounded) inputs

    def __init__(self, url: str, model: str, outputs: list[str]) -> None:
        super().__init__(url, model, outputs)
        self._half: tuple[int, np.ndarray] | None = None

    @staticmethod
    def seen(feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """What the graph computes on: bev rounded to float16 and widened back."""
        return {**feeds, "bev": feeds["bev"].astype(np.float16).astype(np.float32)}

    def body(self, feeds: dict[str, np.ndarray]) -> Body:
        if self._half is None or self._half[0] != id(feeds["bev"]):
            self._half = (id(feeds["bev"]), feeds["bev"].astype(np.float16))
        inputs, params = split_feeds({**feeds, "bev": self._half[1]})
        kwargs = {**inputs, "output_dtype": "float16", **({"lam": params["lambda"]} if params else {})}
        return Body(request_body(kwargs), codec.MSGPACK, samples=batch_of(feeds))


class ShmCaller(V1Caller):
    """v1 msgpack whose inputs lie in a shared-memory region (`service.client`'s helper) and travel as references;
    outputs come back as msgpack. `shm`: a planner that writes its features straight into the region (placed
    once per feeds, outside the timed call); `shm-copy`: the feeds copied into the region on every call."""

    copy_each_call = False

    def __init__(self, url: str, model: str, outputs: list[str]) -> None:
        super().__init__(url, model, outputs)
        self.client, self.region = Client(url), None
        self._placed: tuple[int, dict] | None = None

    def body(self, feeds: dict[str, np.ndarray]) -> Body:
        inputs, params = split_feeds(feeds)
        if self.region is None:
            self.region = self.client.shared_memory(f"bench-{id(self):x}", sum(a.nbytes + 64 for a in inputs.values()))
        if self.copy_each_call or self._placed is None or self._placed[0] != id(feeds):
            self._placed = (id(feeds), self.region.place(**inputs))
        kwargs = {**self._placed[1], **({"lam": params["lambda"]} if params else {})}
        return Body(request_body(kwargs), codec.MSGPACK, samples=batch_of(feeds))

    def close(self) -> None:
        if self.region is not None:
            self.region.close()
        self.client.close()
        super().close()


class ShmCopyCaller(ShmCaller):
    copy_each_call = True


TRANSPORTS: dict[str, type] = {
    "msgpack": V1Caller,
    "json": JsonCaller,
    "v2": V2Caller,
    "msgpack-fp16": Fp16Caller,
    "shm": ShmCaller,
    "shm-copy": ShmCopyCaller,
}
SHM_TRANSPORTS = ("shm", "shm-copy")  # need the server's PLANS_SHARED_MEMORY=true
