"""ModelInfer's tensor bytes on the wire without copies: a bounded scan of the request, a hand-framed response.

protobuf's parser would copy every `raw_input_contents` entry into a new bytes object, and its serializer would
copy every `raw_output_contents` entry twice. So the request is split before parsing: the (small) metadata fields
go to protobuf, the raw tensors stay memoryviews into the received message. The response is the metadata
message serialized by protobuf followed by the raw outputs framed by hand, joined once (as the HTTP route does).

The scan is also where a message is bounded before protobuf builds anything (its parser holds the GIL, so not
even a worker thread would keep the event loop free): at most MAX_FIELDS fields are walked in all (the request's,
its inputs' and their contents'), the typed `*_contents` values are counted from their bytes (at most
codec.JSON_MAX_ITEMS in one request, the bound of a JSON body: they become Python numbers too), a shape has at most
codec.MAX_ARRAY_ITEMS dimensions, and everything but the tensors' bytes is at most MAX_META_BYTES.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np

from service.codec import JSON_MAX_ITEMS, MAX_ARRAY_ITEMS
from service.errors import ApiError, bad_request
from service.grpc.messages import ModelInferRequest

INPUTS_FIELD = 5  # ModelInferRequest.inputs
RAW_INPUT_FIELD = 7  # ModelInferRequest.raw_input_contents
NAME_FIELD, SHAPE_FIELD, CONTENTS_FIELD = 1, 3, 5  # InferInputTensor's
CONTENTS = {  # InferTensorContents: field -> (name, bytes per packed value; 0: a varint)
    1: ("bool_contents", 0),
    2: ("int_contents", 0),
    3: ("int64_contents", 0),
    4: ("uint_contents", 0),
    5: ("uint64_contents", 0),
    6: ("fp32_contents", 4),
    7: ("fp64_contents", 8),
    8: ("bytes_contents", -1),  # length-delimited: one value per field
}
MAX_FIELDS = 1024  # walked in one request: a valid one has a few per input (nine at most) and a few parameters
MAX_META_BYTES = 1 << 20  # of fields besides the tensors' bytes (names, shapes, parameters): a valid one has ~1 KiB
SCAN_BLOCK = 1 << 20  # varints are counted by blocks: the comparison's temporary stays small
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


class Scan:
    """One walk over a ModelInferRequest's bytes, counting what the bounds cap."""

    def __init__(self, data: memoryview) -> None:
        self.data, self.fields, self.typed, self.tensor_bytes = data, 0, 0, 0

    def fields_of(self, start: int, end: int, what: str) -> Iterator[tuple[int, int, int, int, int]]:
        """(field number, wire type, field start, payload start, field end) of each field in data[start:end]."""
        data, pos = self.data, start
        while pos < end:
            tag, payload = _varint(data, pos)
            field, wire_type = tag >> 3, tag & 7
            if field == 0:
                raise bad_request(f"body: field number 0 at byte {pos} of the ModelInferRequest")
            self.fields += 1
            if self.fields > MAX_FIELDS:
                raise bad_request(
                    f"body: more than {MAX_FIELDS} protobuf fields (field {field} of {what} at byte {pos} is one too "
                    "many); a ModelInferRequest has a few per input"
                )
            first, last = _skip(data, payload, wire_type)
            if last > end:
                raise bad_request(f"body: a field at byte {pos} runs past the {end - start}-byte {what}")
            yield field, wire_type, pos, first, last
            pos = last

    def tensor(self, index: int, start: int, end: int) -> None:
        """Bound one InferInputTensor: its shape's dimensions and the values of its typed contents."""
        label = f"inputs[{index}]"
        dims = 0
        for field, wire_type, _, first, last in self.fields_of(start, end, f"{label} (an InferInputTensor)"):
            if field == NAME_FIELD and wire_type == LENGTH and last - first <= 64:
                label = f"inputs.{bytes(self.data[first:last]).decode(errors='replace')}"  # the name comes first
            elif field == SHAPE_FIELD:
                dims += self.values(first, last, 0) if wire_type == LENGTH else 1
                if dims > MAX_ARRAY_ITEMS:
                    raise bad_request(f"{label}.shape: more than {MAX_ARRAY_ITEMS} dimensions")
            elif field == CONTENTS_FIELD and wire_type == LENGTH:
                self.contents(label, first, last)

    def contents(self, label: str, start: int, end: int) -> None:
        """Count an InferTensorContents' values from their bytes (a packed field is one field of many values)."""
        for field, wire_type, _, first, last in self.fields_of(start, end, f"{label}.contents"):
            name, size = CONTENTS.get(field, ("", -1))
            packed = wire_type == LENGTH and size >= 0
            self.typed += self.values(first, last, size) if packed else 1
            self.tensor_bytes += last - first
            if self.typed > JSON_MAX_ITEMS:
                raise ApiError(
                    413,
                    f"{label}.contents.{name or field}: over {JSON_MAX_ITEMS} typed values in one request (each "
                    "costs a Python number); send large tensors as raw_input_contents",
                )

    def values(self, start: int, end: int, size: int) -> int:
        """How many values a packed field of `size`-byte values (0: varints) holds in data[start:end]."""
        if size:
            return (end - start) // size
        count = 0
        for block in range(start, end, SCAN_BLOCK):  # a varint ends at each byte under 0x80
            raw = np.frombuffer(self.data[block : min(block + SCAN_BLOCK, end)], np.uint8)
            count += int(np.count_nonzero(raw < 0x80))
            if count > JSON_MAX_ITEMS:
                break  # enough to refuse it: the rest need not be counted
        return count


def split_request(message: bytes) -> tuple[Any, list[memoryview]]:
    """A serialized ModelInferRequest -> (the request parsed without its raw tensors, the raw tensors as views);
    a message past the bounds (module docstring) is a 400 or 413 before protobuf sees it."""
    data = memoryview(message)
    scan = Scan(data)
    kept: list[memoryview] = []
    raws: list[memoryview] = []
    inputs = 0
    for field, wire_type, pos, first, last in scan.fields_of(0, len(data), "the ModelInferRequest"):
        if field == RAW_INPUT_FIELD and wire_type == LENGTH:
            raws.append(data[first:last])
            continue
        if field == INPUTS_FIELD and wire_type == LENGTH:
            scan.tensor(inputs, first, last)
            inputs += 1
        kept.append(data[pos:last])
    meta = sum(k.nbytes for k in kept) - scan.tensor_bytes
    if meta > MAX_META_BYTES:
        raise ApiError(
            413,
            f"body: {meta} bytes of fields besides the tensors (names, shapes, parameters), over the "
            f"{MAX_META_BYTES} a ModelInferRequest may hold",
        )
    try:
        request = ModelInferRequest.FromString(b"".join(kept))
    except Exception as exc:  # protobuf's DecodeError, or a field of the wrong wire type
        raise bad_request(f"body: not a ModelInferRequest ({exc})") from None
    return request, raws


def join_response(head: bytes, raws: list[memoryview]) -> bytes:
    """The serialized response without raw outputs + each raw output as field 6: one copy of each tensor."""
    parts: list[bytes | memoryview] = [head]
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
