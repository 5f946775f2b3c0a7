"""One class per PLAN-S preset, on the pattern of an abstract agent with one subclass per planner: `Preset`
holds the hooks, `WotePreset` and `ResWorldPreset` fill them, `preset_for(cfg)` picks one, `PlanS(cfg)`
builds its graphs. Importing this package defines (and so registers) every preset."""

from model.presets.base import PlanS, Preset, TrainDefaults, call_graph, preset_for
from model.presets.resworld import ResWorldPreset
from model.presets.wote import WotePreset

__all__ = ["PlanS", "Preset", "ResWorldPreset", "TrainDefaults", "WotePreset", "call_graph", "preset_for"]
