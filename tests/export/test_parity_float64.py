"""export.verify.float64_excess: ONNX Runtime is held to float32's own accuracy on a graph that amplifies rounding,
and to the plain tolerance on one that does not (references: float64 torch, and the float32 run itself)."""

from __future__ import annotations

import torch
from torch import nn

from export.verify import float64_excess

TOL = 1e-4


class Amplifier(nn.Module):
    """sin(1e4 x): float32 rounding of x is amplified 1e4 times, as resworld's refinement does with its offsets."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sin(x * 1e4)


class Doubler(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return 2.0 * x


def test_float32s_own_answer_passes_on_a_graph_that_amplifies_rounding():
    x = {"x": torch.linspace(0.1, 3.0, 257)}
    with torch.no_grad():
        own = Amplifier()(**x).numpy()
    wide = torch.sin(x["x"].double() * 1e4).numpy()
    assert abs(own - wide).max() / abs(wide).max() > TOL  # float32 itself is off by more than the tolerance
    assert float64_excess(Amplifier(), x, "style", own, TOL) <= TOL / 2 + 1e-12


def test_an_answer_far_from_float64_still_fails_there():
    x = {"x": torch.linspace(0.1, 3.0, 257)}
    far = torch.sin(x["x"].double() * 1e4).numpy() + 0.5
    assert float64_excess(Amplifier(), x, "style", far, TOL) > TOL


def test_a_well_conditioned_graph_gets_no_looser_tolerance():
    x = {"x": torch.linspace(0.1, 3.0, 257)}
    off = (2.0 * x["x"].double()).numpy() * (1 + 1e-3)  # 1e-3 relative error: ten times the tolerance
    assert float64_excess(Doubler(), x, "style", off, TOL) > 5 * TOL
