"""`plans`: print the presets, their parameter counts and one forward pass of every graph."""
from __future__ import annotations

import argparse

import torch

from model.config import PRESETS, PlanSConfig
from model.examples import example_inputs
from model.scorer import PlanS


def count_params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def plug_in_parts(model: PlanS) -> dict[str, torch.nn.Module]:
    """What PLAN-S adds to a host, part by part (the resworld RefinementPlanner stands in for the host's own head)."""
    g = model.graphs
    if "coupler" not in g:
        return {"style score (kinematic)": g["style"], "decoder (learned)": g["learned"], "decoder (residual)": g["residual"]}
    planner = g["coupler"].planner
    gates = torch.nn.ModuleList(layer.attn.gate for layer in planner.layers)
    return {"style encoder (GRU)": g["style"], "decoder (AdaFiLM + head)": g["coupler"].decoder,
            "upstream cost prior": planner.prior, "downstream cost gates": gates, "refinement planner, all of it": planner}


def summarize(cfg: PlanSConfig, batch: int = 2) -> None:
    model = PlanS(cfg).eval()
    print(f"[{cfg.name}] grid {cfg.grid_h}x{cfg.grid_w}, C={cfg.bev_channels}, d_s={cfg.style_dim}, T={cfg.horizon}")
    print(f"  trainable parameters: {count_params(model) / 1e6:.3f} M in all")
    for part, module in plug_in_parts(model).items():
        print(f"    {part:30s} {count_params(module) / 1e6:.3f} M")
    for name, graph in model.graphs.items():
        inputs = example_inputs(cfg, name, batch=batch)
        with torch.no_grad():
            out = graph(**inputs)
        shapes = {k: tuple(v.shape) for k, v in out._asdict().items()} if hasattr(out, "_asdict") else {"style": tuple(out.shape)}
        print(f"  {name:9s} {count_params(graph) / 1e6:.3f} M  {shapes}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--preset", choices=sorted(PRESETS), action="append", help="default: all")
    args = parser.parse_args(argv)
    for name in args.preset or list(PRESETS):
        summarize(PRESETS[name]())


if __name__ == "__main__":
    main()
