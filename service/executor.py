"""The executor half of the model seam: a list of equal-key jobs -> batch -> predict -> unbatch, on the
batcher's inference thread. No HTTP and no wire formats here; `service.model_api` decodes requests into jobs.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from model.contract import METRIC_OUTPUT, STYLE_GRAPH
from service.engine import Engine

if TYPE_CHECKING:
    from service.model_api import Job


class Executor:
    """Runs jobs of one preset on its engines: the style graph for jobs that sent history, then one call."""

    def __init__(self, name: str, engines: dict[str, Engine]) -> None:
        self.name, self.engines = name, engines

    def batch(self, jobs: list[Job]) -> dict[str, np.ndarray]:
        """Complete the style of every job that sent history (one style call for them all), then stack along B."""
        groups: dict[tuple, list[Job]] = {}  # one style call per history length (equal keys may differ in it)
        for job in jobs:
            if job.history is not None:
                groups.setdefault(job.history.shape[1:], []).append(job)
        for waiting in groups.values():
            history = waiting[0].history if len(waiting) == 1 else np.concatenate([j.history for j in waiting])
            assert history is not None  # grouped above: each has one
            style = self.engines[STYLE_GRAPH].run({"history": history}, ["style"])["style"]
            for job, lo, hi in _rows(waiting):
                job.feeds["style"], job.history = style[lo:hi], None
        if len(jobs) == 1:
            return jobs[0].feeds
        return {n: np.concatenate([j.feeds[n] for j in jobs]) for n in jobs[0].feeds}

    def predict(self, graph: str, feeds: dict[str, np.ndarray], jobs: list[Job]) -> dict[str, np.ndarray]:
        """One engine call with the union of the jobs' outputs (and the metric's cost map)."""
        names = dict.fromkeys(o for j in jobs for o in j.params.outputs)
        if METRIC_OUTPUT in self.engines[graph].outputs:
            names[METRIC_OUTPUT] = None
        return self.engines[graph].run(feeds, list(names))

    def unbatch(self, outputs: dict[str, np.ndarray], jobs: list[Job]) -> list[dict[str, np.ndarray]]:
        """Split the batch's outputs back, one dict per job, checking that every job gets its own rows."""
        rows = _rows(jobs)
        answers = [{n: a[lo:hi] for n, a in outputs.items()} for _, lo, hi in rows]
        if len(answers) != len(jobs) or any(a.shape[0] != rows[-1][2] for a in outputs.values()):
            raise RuntimeError(f"{self.name}: unbatch made {len(answers)} answers for {len(jobs)} jobs")
        return answers

    def run(self, jobs: list[Job]) -> list[dict[str, np.ndarray]]:
        """batch -> predict -> unbatch for a list of jobs sharing one key."""
        return self.unbatch(self.predict(jobs[0].graph, self.batch(jobs), jobs), jobs)


def _rows(jobs: list[Job]) -> list[tuple[Job, int, int]]:
    """Each job with its rows [lo, hi) in the stacked batch."""
    out, lo = [], 0
    for job in jobs:
        out.append((job, lo, lo + job.samples))
        lo += job.samples
    return out
