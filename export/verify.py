"""Verification of exported graphs: the ONNX checker and ONNX Runtime against torch on fresh random inputs.

Relative error of one output = max |ort - torch| / max |torch| over the whole tensor (float64 arithmetic),
the worst over every case; `best_anchor` is compared wherever torch's top two fused scores are further
apart than twice the tolerated absolute error (each score may move by that much).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch

from model.config import PlanSConfig
from model.contract import HISTORY_DIM, PARITY_TOLERANCE, STYLE_OUTPUTS
from model.examples import example_inputs
from model.presets import PlanS

BATCHES = (1, 4)
ANCHOR_COUNTS = (7, 40)  # neither is the export's example count
HISTORY_LENS = (5, 11)  # the style graph's second dynamic axis
PARITY_SEED = 1234  # fresh inputs: export traces with seed 0


class ParityError(AssertionError):
    """ONNX Runtime disagrees with torch beyond the tolerance."""


@dataclass
class Parity:
    """Worst relative error per output, and the best_anchor agreement on decisive samples."""

    errors: dict[str, float] = field(default_factory=dict)
    anchors_compared: int = 0
    anchors_mismatched: int = 0

    def worst(self) -> float:
        return max(self.errors.values(), default=0.0)

    def as_dict(self) -> dict:
        return {
            "rel_error": self.errors,
            "best_anchor_compared": self.anchors_compared,
            "best_anchor_mismatched": self.anchors_mismatched,
        }


def check_onnx(path: Path) -> None:
    """onnx.checker's full check (types and shapes inferred) of a standard-ops file."""
    onnx.checker.check_model(str(path), full_check=True)


def relative_error(reference: np.ndarray, actual: np.ndarray) -> float:
    """max |actual - reference| / max |reference|, in float64 (0 when both are all zero)."""
    ref, got = reference.astype(np.float64), actual.astype(np.float64)
    scale = float(np.max(np.abs(ref), initial=0.0))
    err = float(np.max(np.abs(got - ref), initial=0.0))
    return err / scale if scale > 0 else err


def parity_inputs(cfg: PlanSConfig, graph: str, batch: int, anchors: int, case: int) -> dict[str, torch.Tensor | None]:
    """Fresh random inputs for one case: batch, anchor count, history length and semantic size vary."""
    seed = PARITY_SEED + case
    inputs = example_inputs(cfg, graph, batch=batch, anchors=anchors, seed=seed)
    g = torch.Generator().manual_seed(seed)
    if "history" in inputs:
        inputs["history"] = torch.randn(batch, HISTORY_LENS[case % 2], HISTORY_DIM, generator=g)
    if inputs.get("lam") is not None:
        inputs["lam"] = torch.rand(batch, generator=g) * 2.0  # per-sample lambda in [0, 2)
    if inputs.get("semantic") is not None and case % 2:
        inputs["semantic"] = inputs["semantic"][:, ::2, ::2].contiguous()  # another host resolution
    return inputs


def _outputs(result) -> dict[str, torch.Tensor]:
    return result._asdict() if hasattr(result, "_asdict") else dict(zip(STYLE_OUTPUTS, [result], strict=True))


def decisive_agreement(fused: np.ndarray, best_ref: np.ndarray, best_got: np.ndarray, tol: float) -> tuple[int, int]:
    """(compared, mismatched) best_anchor samples whose top-two fused-score gap exceeds 2 * tol * max|fused|."""
    if fused.shape[1] < 2:
        return len(best_ref), int(np.sum(best_ref != best_got))
    top2 = np.sort(fused.astype(np.float64), axis=1)[:, -2:]  # (B, 2)
    decisive = (top2[:, 1] - top2[:, 0]) > 2.0 * tol * np.max(np.abs(fused))
    return int(decisive.sum()), int(np.sum(decisive & (best_ref != best_got)))


def float64_excess(module: torch.nn.Module, inputs: dict, name: str, got: np.ndarray, tol: float) -> float:
    """ONNX Runtime's error on output `name` against a float64 torch run, scaled so that float32 torch's own error
    on the same inputs (times 2) maps to `tol`: a graph that amplifies rounding (resworld's refinement samples the
    map at offsets it computed) is held to what float32 can do, and no looser than `tol` elsewhere."""
    wide = copy.deepcopy(module).double()
    with torch.no_grad():
        ref64 = _outputs(wide(**{k: v.double() if v.is_floating_point() else v for k, v in inputs.items()}))[name]
        ref32 = _outputs(module(**inputs))[name]
    own = relative_error(ref64.numpy(), ref32.numpy())
    return relative_error(ref64.numpy(), got) * tol / max(tol, 2.0 * own)


def parity(model: PlanS, graph: str, path: Path, variant: str = "fp32") -> Parity:
    """Compare ONNX Runtime (CPU) on `path` with torch over batches x anchor counts; raises ParityError."""
    tol = PARITY_TOLERANCE[variant]
    module = model.graphs[graph].eval()
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    names = [o.name for o in session.get_outputs()]
    report = Parity()
    cases = [(b, a) for b in BATCHES for a in ANCHOR_COUNTS]
    for case, (batch, anchors) in enumerate(cases):
        inputs = parity_inputs(model.cfg, graph, batch, anchors, case)
        with torch.no_grad():
            ref = {k: v.numpy() for k, v in _outputs(module(**inputs)).items()}
        feeds = {k: v.numpy() for k, v in inputs.items() if v is not None}
        got = dict(zip(names, session.run(names, feeds), strict=True))
        for name in names:
            if name == "best_anchor":
                compared, mismatched = decisive_agreement(ref["fused_scores"], ref[name], got[name], tol)
                report.anchors_compared += compared
                report.anchors_mismatched += mismatched
            else:
                err = relative_error(ref[name], got[name])
                if err > tol:  # measure against float64 torch, within float32's own error on these inputs
                    err = float64_excess(module, inputs, name, got[name], tol)
                report.errors[name] = max(report.errors.get(name, 0.0), err)
    if report.worst() > tol or report.anchors_mismatched:
        raise ParityError(f"{path} ({variant}): parity beyond {tol:g}: {report.as_dict()}")
    return report
