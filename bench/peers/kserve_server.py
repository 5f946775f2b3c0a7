"""KServe's Python model server around one ONNX graph, the way KServe documents a custom `kserve.Model`.

Run by `plans-bench peers` with `.venv-peers/kserve/bin/python`; imports nothing from this project.
It speaks the V2 protocol with binary tensor data. KServe's request batcher is the Kubernetes
agent sidecar, not part of the `kserve` package, so this server runs one request per `predict`
(its batching flags are accepted and reported, not used). The one change to KServe: its REST
server is bound to 127.0.0.1 (kserve 0.21 hard-codes 0.0.0.0); gRPC is off.
"""

from __future__ import annotations

import argparse

import kserve
import numpy as np
import onnxruntime as ort
from kserve import InferOutput, InferRequest, InferResponse
from kserve.protocol.rest import server as rest_server
from kserve.utils.numpy_codec import from_np_dtype

HIDDEN = ("cost_logits",)  # the same default outputs as the plans service


def session_options(threads: int) -> ort.SessionOptions:
    """The plans service's settings: `threads` intra-op threads (0: ORT's default), one inter-op thread."""
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    return opts


class OnnxModel(kserve.Model):
    """One ONNX Runtime session; `lambda` comes as a request parameter, as in the plans V2 API."""

    def __init__(self, name: str, path: str, threads: int) -> None:
        super().__init__(name)
        self.path, self.threads = path, threads
        self.load()

    def load(self) -> bool:
        self.session = ort.InferenceSession(
            self.path, session_options(self.threads), providers=["CPUExecutionProvider"]
        )
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.output_names = [o.name for o in self.session.get_outputs() if o.name not in HIDDEN]
        self.ready = True
        return self.ready

    def predict(self, payload: InferRequest, headers: dict[str, str] | None = None) -> InferResponse:
        feeds = {i.name: i.as_numpy() for i in payload.inputs}
        if "lam" in self.input_names:
            lam = float((payload.parameters or {}).get("lambda", 1.0))
            feeds["lam"] = np.full(next(iter(feeds.values())).shape[0], lam, np.float32)
        arrays = self.session.run(self.output_names, feeds)
        outputs = []
        for name, array in zip(self.output_names, arrays, strict=True):
            out = InferOutput(name=name, shape=list(array.shape), datatype=from_np_dtype(array.dtype))
            out.set_data_from_numpy(array, binary_data=True)
            outputs.append(out)
        return InferResponse(
            response_id=payload.id or "", model_name=self.name, infer_outputs=outputs, use_binary_outputs=True
        )


def bind_loopback() -> None:
    """Make KServe's REST server listen on 127.0.0.1 only."""
    original = rest_server.RESTServer.__init__

    def init(self, *args, **kwargs) -> None:
        original(self, *args, **kwargs)
        self.config.host = "127.0.0.1"

    rest_server.RESTServer.__init__ = init


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--model-path", required=True)
    parser.add_argument("--name", required=True)
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--max-batch-size", type=int, default=1)
    parser.add_argument("--batch-timeout-ms", type=float, default=0.0)
    parser.add_argument("--threads", type=int, default=0)
    args, _ = parser.parse_known_args()
    bind_loopback()
    model = OnnxModel(args.name, args.model_path, args.threads)
    kserve.ModelServer(http_port=args.port, enable_grpc=False, workers=1).start([model])


if __name__ == "__main__":
    main()
