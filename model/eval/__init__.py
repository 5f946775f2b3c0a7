"""Evaluation on held-out synthetic scenes: metrics, the loop, figures and the report (`plans-eval`: model.evaluate)."""
