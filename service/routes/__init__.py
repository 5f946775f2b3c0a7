"""One router per concern: v1 predict, v2 protocol, render, health and metrics."""
