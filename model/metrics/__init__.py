"""Leaf metrics of the evaluation: plain functions of arrays and scenes (driving sub-scores, cost-map and horizon
measures, selections, intervals, figures). The presets use them; `model.eval` (the loop, calibration, reports)
runs them. Nothing here imports a preset, so the presets and the evaluation form no package cycle."""
