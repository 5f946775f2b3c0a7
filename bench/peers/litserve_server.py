"""LitServe around one ONNX graph, the way LitServe documents a batched `LitAPI`.

Run by `plans-bench peers` with `.venv-peers/litserve/bin/python`; imports nothing from this project.
It takes the plans v1 JSON body (`{"inputs": {name: {dtype, shape, data: base64}}, "parameters":
{"lambda": ..}}`) on LitServe's own `/predict` route and answers in the same form, with LitServe's
batching on (`max_batch_size`, `batch_timeout`), one CPU worker, on 127.0.0.1.
"""

from __future__ import annotations

import argparse
import base64

import litserve as ls
import numpy as np
import onnxruntime as ort

HIDDEN = ("cost_logits",)  # the same default outputs as the plans service


def session_options(threads: int) -> ort.SessionOptions:
    """The plans service's settings: `threads` intra-op threads (0: ORT's default), one inter-op thread."""
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    return opts


def decode_tensor(t: dict) -> np.ndarray:
    return np.frombuffer(base64.b64decode(t["data"]), dtype=np.dtype(t["dtype"]).newbyteorder("<")).reshape(t["shape"])


def encode_tensor(a: np.ndarray) -> dict:
    return {
        "dtype": a.dtype.name,
        "shape": list(a.shape),
        "data": base64.b64encode(np.ascontiguousarray(a).tobytes()).decode(),
    }


class OnnxAPI(ls.LitAPI):
    """decode -> batch (concatenate along B) -> one session run -> unbatch (split by each request's B) -> encode."""

    def __init__(self, path: str, threads: int, **kwargs) -> None:
        super().__init__(**kwargs)
        self.path, self.threads = path, threads

    def setup(self, device: str) -> None:
        self.session = ort.InferenceSession(
            self.path, session_options(self.threads), providers=["CPUExecutionProvider"]
        )
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.output_names = [o.name for o in self.session.get_outputs() if o.name not in HIDDEN]

    def decode_request(self, request: dict) -> dict[str, np.ndarray]:
        feeds = {name: decode_tensor(t) for name, t in request["inputs"].items()}
        if "lam" in self.input_names:
            lam = float(request.get("parameters", {}).get("lambda", 1.0))
            feeds["lam"] = np.full(next(iter(feeds.values())).shape[0], lam, np.float32)
        return feeds

    def batch(self, inputs: list[dict[str, np.ndarray]]) -> tuple[dict[str, np.ndarray], list[int]]:
        sizes = [next(iter(x.values())).shape[0] for x in inputs]
        return {n: np.concatenate([x[n] for x in inputs]) for n in inputs[0]}, sizes

    def predict(self, x: tuple[dict[str, np.ndarray], list[int]]) -> tuple[dict[str, np.ndarray], list[int]]:
        feeds, sizes = x
        return dict(zip(self.output_names, self.session.run(self.output_names, feeds), strict=True)), sizes

    def unbatch(self, output: tuple[dict[str, np.ndarray], list[int]]) -> list[dict[str, np.ndarray]]:
        arrays, sizes = output
        bounds = np.cumsum([0, *sizes])
        return [{n: a[lo:hi] for n, a in arrays.items()} for lo, hi in zip(bounds[:-1], bounds[1:], strict=True)]

    def encode_response(self, output: dict[str, np.ndarray]) -> dict:
        return {"outputs": {n: encode_tensor(a) for n, a in output.items()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--model-path", required=True)
    parser.add_argument("--name", required=True)
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--max-batch-size", type=int, default=16)
    parser.add_argument("--batch-timeout-ms", type=float, default=2.0)
    parser.add_argument("--threads", type=int, default=0)
    args = parser.parse_args()
    api = OnnxAPI(
        args.model_path, args.threads, max_batch_size=args.max_batch_size, batch_timeout=args.batch_timeout_ms / 1000.0
    )
    server = ls.LitServer(api, accelerator="cpu", workers_per_device=1, timeout=30)
    server.run(host="127.0.0.1", port=args.port, generate_client_file=False)


if __name__ == "__main__":
    main()
