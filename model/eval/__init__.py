"""Evaluation on held-out synthetic scenes: the loop, calibration and the report over the presets (`plans-eval`:
model.evaluate); the metrics they compute are `model.metrics`, below the presets."""
