"""The hot path's conversions agree with numpy's own: the ORT Cast with astype bit for bit, all_finite with isfinite."""

from __future__ import annotations

import numpy as np
import pytest

from service.convert import all_finite, cast

UINT = {2: np.uint16, 4: np.uint32, 8: np.uint64}


def same_floats(a: np.ndarray, b: np.ndarray) -> None:
    """Equal bit patterns, except that any NaN matches any NaN."""
    assert a.dtype == b.dtype and a.shape == b.shape
    nan = np.isnan(b)
    np.testing.assert_array_equal(np.isnan(a), nan)
    np.testing.assert_array_equal(a[~nan].view(UINT[a.itemsize]), b[~nan].view(UINT[b.itemsize]))


def test_widening_every_float16_matches_astype():
    every = np.arange(1 << 16, dtype=np.uint16).view(np.float16).reshape(256, 256)
    same_floats(cast(every, np.float32), every.astype(np.float32))


def test_narrowing_matches_astype_rounding_overflow_and_subnormals():
    rng = np.random.default_rng(0)
    edges = np.array([65504, 65519.99, 65520, 6e-8, 3e-8, 2.9e-8, 1e-5, -0.0, np.inf, -np.inf, np.nan], np.float32)
    scaled = (rng.normal(size=20_000) * 10.0 ** rng.integers(-10, 7, 20_000)).astype(np.float32)
    any_bits = rng.integers(0, 1 << 32, 20_000, dtype=np.uint64).astype(np.uint32).view(np.float32)
    x = np.concatenate([edges, scaled, any_bits])
    with np.errstate(over="ignore"):
        same_floats(cast(x, np.float16), x.astype(np.float16))


def test_cast_leaves_other_dtypes_to_numpy_and_equal_dtypes_alone():
    a = np.arange(6, dtype=np.float32)
    assert cast(a, np.float32) is a
    np.testing.assert_array_equal(cast(np.arange(3.0), np.float32), np.arange(3, dtype=np.float32))


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
def test_all_finite_agrees_with_isfinite_on_any_bits(dtype):
    rng = np.random.default_rng(1)
    size = np.dtype(dtype).itemsize
    bits = rng.integers(0, 1 << 63, 6000, dtype=np.uint64).astype(UINT[size]).view(dtype)
    for chunk in np.split(bits, 1000):
        assert all_finite(chunk) == bool(np.isfinite(chunk).all())
    for special in (
        np.nan,
        -np.nan,
        np.inf,
        -np.inf,
        np.finfo(dtype).max,
        -np.finfo(dtype).max,
        np.finfo(dtype).smallest_subnormal,
        -0.0,
    ):
        arr = rng.normal(size=(3, 5)).astype(dtype)
        arr[2, 1] = special
        assert all_finite(arr) == bool(np.isfinite(arr).all()), special
        assert all_finite(arr[:, ::2]) == bool(np.isfinite(arr[:, ::2]).all())  # strided views too
        assert all_finite(arr, chunk=4) == bool(np.isfinite(arr).all())  # a chunk boundary anywhere
    assert all_finite(np.zeros((0, 4), dtype))


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
def test_all_finite_reads_tensors_at_odd_offsets_of_their_body(dtype):
    # as a raw tensor lies in a gRPC message or a V2 body: a view at any byte offset, a NaN or Inf anywhere in it
    rng, size = np.random.default_rng(2), 1000
    for offset in (1, 3):
        body = bytearray(offset + size * np.dtype(dtype).itemsize)
        arr = np.frombuffer(memoryview(body)[offset:], dtype)
        assert not arr.flags.aligned
        arr[:] = rng.normal(size=size)
        assert all_finite(arr, chunk=64)
        for special, at in ((np.nan, 0), (np.inf, 63), (-np.inf, 64), (np.nan, size - 1)):
            arr[at] = special
            assert not all_finite(arr, chunk=64), (offset, special, at)
            arr[at] = 0.0
