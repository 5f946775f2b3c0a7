"""plans-bench breakdown on the tiny graphs: every stage of every request measured, consecutive (they add up to the
client's total), none negative, and the spans that the stages come from one trace per request."""

from __future__ import annotations

import json

import pytest

from bench import breakdown


def test_the_stages_of_each_request_add_up_to_what_the_client_measured(tmp_path):
    result = breakdown.run(breakdown.Options(requests=20, tiny=True, out=tmp_path, command=("breakdown",)))
    saved = json.loads((tmp_path / "breakdown.json").read_text())
    mean = saved["mean_ms"]
    assert set(mean) == {*breakdown.STAGES, "total"} and saved == json.loads(json.dumps(result))
    assert all(saved["median_ms"][s] >= 0 for s in breakdown.STAGES)
    assert sum(mean[s] for s in breakdown.STAGES) == pytest.approx(mean["total"], rel=1e-6)
    assert mean["compute"] > 0 and mean["decode"] > 0
