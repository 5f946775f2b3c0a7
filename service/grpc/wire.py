"""ModelInfer's tensor bytes on the wire without copies: a top-level scan of the request, a hand-framed response.

protobuf's parser would copy every `raw_input_contents` entry into a new bytes object, and its serializer would
copy every `raw_output_contents` entry twice. So the request is split before parsing: the (small) metadata fields
go to protobuf, the raw tensors stay memoryviews into the received message. The response is the metadata
message serialized by protobuf followed by the raw outputs framed by hand, joined once (as the HTTP route does).
"""

from __future__ import annotations

from service.errors import bad_request
from service.grpc.messages import ModelInferRequest

RAW_INPUT_FIELD = 7  # ModelInferRequest.raw_input_contents
RAW_OUTPUT_TAG = bytes([6 << 3 | 2])  # ModelInferResponse.raw_output_contents, length-delimited
VARINT, FIXED64, LENGTH, FIXED32 = 0, 1, 2, 5


def _varint(data: memoryview, pos: int) -> tuple[int, int]:
    """The varint at `pos` and the position after it; 400 when it runs off the end or past 10 bytes."""
    value, shift = 0, 0
    for i in range(pos, min(pos + 10, len(data))):
        byte = data[i]
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, i + 1
        shift += 7
    raise bad_request(f"body: truncated or overlong varint at byte {pos} of the ModelInferRequest")


def _skip(data: memoryview, pos: int, wire_type: int) -> tuple[int, int]:
    """(start of the field's payload, end of the field) for a field whose payload starts at `pos`."""
    if wire_type == VARINT:
        return pos, _varint(data, pos)[1]
    if wire_type == LENGTH:
        size, start = _varint(data, pos)
        return start, start + size
    if wire_type in (FIXED64, FIXED32):
        return pos, pos + (8 if wire_type == FIXED64 else 4)
    raise bad_request(f"body: wire type {wire_type} at byte {pos} is not one a ModelInferRequest uses")


def split_request(message: bytes) -> tuple[object, list[memoryview]]:
    """A serialized ModelInferRequest -> (the request parsed without its raw tensors, the raw tensors as views)."""
    data = memoryview(message)
    kept: list[memoryview] = []
    raws: list[memoryview] = []
    pos = 0
    while pos < len(data):
        tag, payload = _varint(data, pos)
        field, wire_type = tag >> 3, tag & 7
        if field == 0:
            raise bad_request(f"body: field number 0 at byte {pos} of the ModelInferRequest")
        start, end = _skip(data, payload, wire_type)
        if end > len(data):
            raise bad_request(f"body: a field at byte {pos} runs past the {len(data)}-byte ModelInferRequest")
        if field == RAW_INPUT_FIELD and wire_type == LENGTH:
            raws.append(data[start:end])
        else:
            kept.append(data[pos:end])
        pos = end
    try:
        request = ModelInferRequest.FromString(b"".join(kept))
    except Exception as exc:  # protobuf's DecodeError, or a field of the wrong wire type
        raise bad_request(f"body: not a ModelInferRequest ({exc})") from None
    return request, raws


def join_response(head: bytes, raws: list[memoryview]) -> bytes:
    """The serialized response without raw outputs + each raw output as field 6: one copy of each tensor."""
    parts = [head]
    for raw in raws:
        parts += [RAW_OUTPUT_TAG, _encode_varint(raw.nbytes), raw]
    return b"".join(parts)


def _encode_varint(value: int) -> bytes:
    out = bytearray()
    while value >= 0x80:
        out.append(value & 0x7F | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)
