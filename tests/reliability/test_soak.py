"""The soak bench in miniature (seconds, tiny graphs), with and without hostile requests mixed in.

Its numbers add up, zero errors on the valid requests, every hostile request answered as it must be, and the
stats window stays bounded. The hostile generator's own pieces (the bodies, the judge of an answer, the reading
of the server's counter) are checked against hand-built references first.
"""

from __future__ import annotations

import json
import os
import shutil
import struct
import time

import msgpack
import pytest

from bench import hostile, soak
from service.metrics import Window

needs_wrk = pytest.mark.skipif(shutil.which("wrk") is None, reason="the soak drives wrk: `make bench-deps` installs it")


def short(tiny, tmp_path, **kw) -> soak.Options:
    """A soak of two 2 s slices after a 1 s warm-up, 8 clients, on the tiny graphs."""
    base = dict(connections=8, duration_s=4.0, slice_s=2.0, warmup_s=1.0, rss_every_s=0.25)
    return soak.Options(**(base | kw), model_dir=tiny.model_dir, out=tmp_path, command=("soak", "--smoke"))


@needs_wrk
def test_short_soak_has_no_errors_and_consistent_figures(tiny, tmp_path):
    result = soak.run(short(tiny, tmp_path, hostile_share=0.0))
    saved = json.loads((tmp_path / "soak.json").read_text())
    assert saved["errors"] == 0 and saved["passed"] is True and (tmp_path / "soak.png").stat().st_size > 0
    rows = saved["rows"]
    assert len(rows) == 2 and saved["total_requests"] == sum(r["requests"] for r in rows) > 0
    assert saved["rps"] == pytest.approx(sum(r["ok"] for r in rows) / sum(r["seconds"] for r in rows))
    rss = [b for _, b in saved["rss_samples"]]
    assert len(rss) >= 8 and min(rss) > 50 << 20  # sampled throughout; an ONNX Runtime server is never this small
    assert result["rss_growth"] == pytest.approx(saved["rss_mib_last"] / saved["rss_mib_first"] - 1)
    assert saved["hostile_share_target"] == 0 and all(r["hostile"] == 0 for r in rows)  # 0 turns it off
    assert "PLANS_BODY_TIMEOUT_S" not in saved["service_env"]  # nor is the service's deadline shortened


@needs_wrk
def test_short_soak_with_hostile_requests_answers_every_one_as_it_must(tiny, tmp_path):
    share = 0.05  # the benchmark's own share: the tiny graphs answer faster than the mix can send a fifth as many
    opts = short(tiny, tmp_path, hostile_share=share, hostile_bomb_bytes=2 << 20)
    opts.service_env["PLANS_SHARED_MEMORY"] = "true"  # the shared-memory kinds too
    # no gRPC listener, so no gRPC kinds: their floods take longer than 4 s of pacing allows on a busy machine; they
    # are held by test_grpc_hostile.py and mixed into the 5-minute `make bench-soak`
    opts.service_env["PLANS_GRPC_PORT"] = "0"
    soak.run(opts)
    saved = json.loads((tmp_path / "soak.json").read_text())
    # the answers are this test's property; the RSS bound is the 5-minute benchmark's (4 s of gRPC floods on a tiny
    # server move RSS by about 10% either way), reported by `make bench-soak`, not asserted here
    assert saved["errors"] == 0 and saved["hostile_passed"] is True, saved.get("hostile_kinds")
    kinds = {k["kind"]: k for k in saved["hostile_kinds"]}
    assert len([k for k in kinds.values() if k["sent"] > 0]) >= 3
    assert {"stalled-upload", "oversize-length", "shm-foreign-key"} <= set(kinds)
    assert saved["hostile_bad"] == 0 and all(k["as_expected"] == k["sent"] for k in kinds.values()), kinds
    assert all(set(k["statuses"]) == {str(k["expected"])} for k in kinds.values())  # JSON keys: strings
    rows = saved["rows"]
    for r in rows:
        assert r["hostile_share"] == pytest.approx(r["hostile"] / (r["hostile"] + r["requests"]))
    in_slices = sum(r["hostile"] for r in rows)
    assert in_slices == saved["hostile_in_slices"] <= saved["hostile_total"] == sum(k["sent"] for k in kinds.values())
    achieved = in_slices / (in_slices + saved["total_requests"])
    assert 0.5 * share <= achieved <= 1.25 * share, achieved  # paced to the valid answers, not a fixed rate
    assert saved["service_env"]["PLANS_BODY_TIMEOUT_S"] == "2"
    table = (tmp_path / "soak.md").read_text()
    assert "| hostile | hostile_bad |" in table and "stalled-upload" in table
    assert not hostile.foreign_path(os.getpid()).exists()  # the foreign object the bench made is gone


# -- the generator's pieces, against hand-built references ----------------------------------------------------
def test_msgpack_bomb_is_an_array_of_empty_maps_that_claims_every_byte():
    bomb = hostile.msgpack_bomb(1000)
    assert len(bomb) == 1000 and bomb[0] == 0xDD and struct.unpack(">I", bomb[1:5]) == (995,)
    assert msgpack.unpackb(bomb) == [{}] * 995  # what an unbounded decoder builds from it


def test_json_bombs_hold_what_they_say():
    assert json.loads(hostile.json_flat_bomb(1000)) == {"inputs": {"bev": [0] * 1000}}
    deep, depth = json.loads(hostile.json_deep(50))["inputs"]["bev"], 0
    while isinstance(deep, list):
        deep, depth = deep[0], depth + 1
    assert depth == 50 and deep == 0


STALL = hostile.Kind("stalled-upload", "", b"", 408, "PLANS_BODY_TIMEOUT_S", (1.5, 7.0))


@pytest.mark.parametrize(
    "status,error,seconds,wrong",
    [
        (408, "body: no data for 2 s (PLANS_BODY_TIMEOUT_S); closing", 2.01, None),
        (200, "", 0.01, "status 200, expected 408"),
        (0, "", 17.0, "status none, expected 408"),
        (408, "body: something else", 2.0, "does not name"),
        (408, "PLANS_BODY_TIMEOUT_S", 0.2, "after 0.20 s"),
        (408, "PLANS_BODY_TIMEOUT_S", 9.0, "after 9.00 s"),
    ],
)
def test_judge_refuses_every_answer_but_the_expected_one(status, error, seconds, wrong):
    verdict = hostile.judge(STALL, status, error, seconds)
    assert verdict is None if wrong is None else wrong in verdict


def test_valid_answers_reads_the_200_counter_of_the_model_whatever_the_label_order():
    text = (
        "# TYPE plans_request_total counter\n"
        'plans_request_total{model="wote",status="422"} 7.0\n'
        'plans_request_total{status="200",model="wote"} 1234.0\n'
        'plans_request_total{model="resworld",status="200"} 5.0\n'
    )
    assert hostile.valid_answers(text, "wote") == 1234 and hostile.valid_answers(text, "resworld") == 5
    assert hostile.valid_answers("# nothing counted yet\n", "wote") == 0


def test_stats_window_drops_events_past_its_span():
    w = Window(span_s=0.05)
    for i in range(100):
        w.add(w.requests, 0.001 * i)
    time.sleep(0.06)
    w.add(w.requests, 1.0)
    assert list(x for _, x in w.requests) == [1.0]
