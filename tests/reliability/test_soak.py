"""The soak bench in miniature (seconds, tiny graphs).

Its numbers add up, zero errors, and the stats window stays bounded.
"""

from __future__ import annotations

import json
import shutil
import time

import pytest

from bench import soak
from service.metrics import Window

pytestmark = pytest.mark.skipif(
    shutil.which("wrk") is None, reason="the soak drives wrk: `make bench-deps` installs it"
)


def test_short_soak_has_no_errors_and_consistent_figures(tiny, tmp_path):
    opts = soak.Options(
        connections=8,
        duration_s=4.0,
        slice_s=2.0,
        warmup_s=1.0,
        rss_every_s=0.25,
        model_dir=tiny.model_dir,
        out=tmp_path,
        command=("soak", "--smoke"),
    )
    result = soak.run(opts)
    saved = json.loads((tmp_path / "soak.json").read_text())
    assert saved["errors"] == 0 and saved["passed"] is True and (tmp_path / "soak.png").stat().st_size > 0
    rows = saved["rows"]
    assert len(rows) == 2 and saved["total_requests"] == sum(r["requests"] for r in rows) > 0
    assert saved["rps"] == pytest.approx(sum(r["ok"] for r in rows) / sum(r["seconds"] for r in rows))
    rss = [b for _, b in saved["rss_samples"]]
    assert len(rss) >= 8 and min(rss) > 50 << 20  # sampled throughout; an ONNX Runtime server is never this small
    assert result["rss_growth"] == pytest.approx(saved["rss_mib_last"] / saved["rss_mib_first"] - 1)


def test_stats_window_drops_events_past_its_span():
    w = Window(span_s=0.05)
    for i in range(100):
        w.add(w.requests, 0.001 * i)
    time.sleep(0.06)
    w.add(w.requests, 1.0)
    assert list(x for _, x in w.requests) == [1.0]
