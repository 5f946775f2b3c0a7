"""Triton Inference Server around one ONNX graph, through PyTriton: ONNX Runtime runs inside the bound
Python function, behind Triton's dynamic batcher (`--max-batch-size`, `--batch-timeout-ms` of queue delay).

Run by `plans-bench peers` with `.venv-peers/triton/bin/python`; imports nothing from this project.
`nvidia-pytriton` ships the `tritonserver` binary; its Python backend stub links the system's
libpython3.11, which is why this venv is made from /usr/bin/python3.11. Triton speaks KServe V2 with the
binary tensor extension, so it takes the very bytes KServe takes. HTTP only, on 127.0.0.1; gRPC and
metrics are off. A per-sample scalar (`best_anchor`, graph shape [B]) is [B, 1] on Triton's wire: a
batched model's tensor needs dims beyond the batch axis, so Triton's API shape for it is dims [1].
"""

from __future__ import annotations

import argparse

import numpy as np
import onnxruntime as ort
from pytriton.model_config import DynamicBatcher, ModelConfig, Tensor
from pytriton.proxy.types import Request
from pytriton.triton import Triton, TritonConfig

HIDDEN = ("cost_logits",)  # the same default outputs as the plans service
DTYPES = {
    "tensor(float)": np.float32,
    "tensor(float16)": np.float16,
    "tensor(int64)": np.int64,
    "tensor(int32)": np.int32,
}


class OnnxFunction:
    """The function Triton calls with each dynamic batch of requests: concatenate along B, one session run,
    split back by each request's B. `lambda` comes as a request parameter, as in the plans V2 API."""

    def __init__(self, path: str, threads: int) -> None:
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads  # the plans service's settings: N intra-op threads, one inter-op
        opts.inter_op_num_threads = 1
        self.session = ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.output_names = [o.name for o in self.session.get_outputs() if o.name not in HIDDEN]

    def feeds(self, request: Request) -> dict[str, np.ndarray]:
        feeds = dict(request.data)
        if "lam" in self.input_names:
            lam = float((request.parameters or {}).get("lambda", 1.0))
            feeds["lam"] = np.full(next(iter(feeds.values())).shape[0], lam, np.float32)
        return feeds

    def __call__(self, requests: list[Request]) -> list[dict[str, np.ndarray]]:
        each = [self.feeds(r) for r in requests]
        sizes = [next(iter(f.values())).shape[0] for f in each]
        batch = {n: np.concatenate([f[n] for f in each]) for n in each[0]}
        arrays = {
            n: a.reshape(len(a), -1) if a.ndim == 1 else a  # (B,) -> (B, 1): Triton's dims [1]
            for n, a in zip(self.output_names, self.session.run(self.output_names, batch), strict=True)
        }
        bounds = np.cumsum([0, *sizes])
        return [{n: a[lo:hi] for n, a in arrays.items()} for lo, hi in zip(bounds[:-1], bounds[1:], strict=True)]


def tensors(args: list[ort.NodeArg], skip: tuple[str, ...] = ()) -> list[Tensor]:
    """Triton's tensor specs from the graph's: the batch axis left out (Triton adds it), other free axes -1,
    a per-sample scalar as dims [1]."""

    def shape(a: ort.NodeArg) -> tuple[int, ...]:
        return tuple(d if isinstance(d, int) else -1 for d in a.shape[1:]) or (1,)

    return [Tensor(name=a.name, dtype=DTYPES[a.type], shape=shape(a)) for a in args if a.name not in skip]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--model-path", required=True)
    parser.add_argument("--name", required=True)
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--max-batch-size", type=int, default=16)
    parser.add_argument("--batch-timeout-ms", type=float, default=2.0)
    parser.add_argument("--threads", type=int, default=0)
    args = parser.parse_args()
    fn = OnnxFunction(args.model_path, args.threads)
    batcher = DynamicBatcher(max_queue_delay_microseconds=int(args.batch_timeout_ms * 1000))
    config = TritonConfig(http_address="127.0.0.1", http_port=args.port, allow_grpc=False, allow_metrics=False)
    with Triton(config=config) as triton:
        triton.bind(
            model_name=args.name,
            infer_func=fn,
            inputs=tensors(fn.session.get_inputs(), skip=("lam",)),
            outputs=tensors(fn.session.get_outputs(), skip=HIDDEN),
            config=ModelConfig(max_batch_size=args.max_batch_size, batcher=batcher),
        )
        triton.serve()


if __name__ == "__main__":
    main()
