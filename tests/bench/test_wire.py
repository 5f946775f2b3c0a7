"""The bench's request bodies decode, with the service's own parsers, to the arrays they were built from."""

from __future__ import annotations

import numpy as np

from bench import graphs, wire
from service import codec
from service.protocol.v2 import from_v2
from tests.helpers.parameters import Recorded


def test_v1_bodies_round_trip_through_the_service_codec(tiny_wote):
    feeds = graphs.feeds(tiny_wote, 2)
    inputs, params = wire.split_feeds(feeds)
    for body, _fmt in ((wire.msgpack_body(feeds), codec.MSGPACK), (wire.json_body(feeds), codec.JSON)):
        got_inputs, got_params = codec.request_parts(codec.load_body(body.data, codec.body_format(body.content_type)))
        arrays = codec.decode_inputs(got_inputs, 1 << 30)
        assert set(arrays) == set(inputs) and got_params == params == {"lambda": 1.0} and body.samples == 2
        for n, a in inputs.items():
            np.testing.assert_array_equal(arrays[n], a)


def test_v2_body_parses_with_the_service_v2_codec(tiny_wote):
    feeds = graphs.feeds(tiny_wote, 2)
    body = wire.v2_body(feeds, ["fused_scores", "best_anchor"])
    name, _, length = body.header.partition(": ")
    assert name == wire.V2_HEADER
    model = Recorded()
    parsed = from_v2(body.data, length, model, 1 << 30)
    inputs, params = wire.split_feeds(feeds)
    assert model.parameters == params and set(model.outputs or ()) == {"fused_scores", "best_anchor"}
    for n, a in inputs.items():
        np.testing.assert_array_equal(parsed.arrays[n], a)
