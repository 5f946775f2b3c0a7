"""PLAN-S model core: style-conditioned cost-map decoder and its two planner couplings."""
