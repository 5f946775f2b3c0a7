"""Independent references for served answers: the torch graphs, and ONNX Runtime sessions of the test's own."""

from __future__ import annotations

import numpy as np
import torch

from model.presets import PlanS
from service.engine import Engine


def torch_reference(model: PlanS, graph: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The torch graph's outputs on numpy feeds: the independent reference for the served answers."""
    module = model.graphs[graph]
    names = module.input_names
    args = {n: torch.from_numpy(np.ascontiguousarray(feeds[n])) for n in names}
    with torch.no_grad():
        out = module(**args)
    return {k: v.numpy() for k, v in out._asdict().items()} if hasattr(out, "_asdict") else {"style": out.numpy()}


def direct(engines: dict[str, Engine], inputs: dict[str, np.ndarray], source: str, lam: float) -> dict[str, np.ndarray]:
    """The same request run straight on ONNX Runtime sessions of its own (style graph first when needed)."""
    feeds = dict(inputs)
    if "style" not in feeds:
        feeds["style"] = engines["style"].run({"history": feeds.pop("history")})["style"]
    engine = engines[source]
    feeds["lam"] = np.full(len(feeds["ego"]), lam, np.float32)
    return engine.run({n: feeds[n] for n in engine.inputs})
