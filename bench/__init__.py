"""`plans-bench`: latency, load and peer benchmarks of the PLAN-S graphs and the service, on loopback."""
