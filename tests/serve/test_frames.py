"""The msgpack-numpy wire format against openpi_client's own (where it is installed), and the reader's refusals."""

import msgpack
import numpy as np
import pytest

from eventsae.serve.frames import FrameError, pack, unpack


def sample() -> dict:
    return {"actions": np.arange(12, dtype=np.float32).reshape(3, 4), "ids": np.array([1, -2], np.int64),
            "mask": np.array([True, False]), "scalar": np.float32(2.5), "prompt": "open the drawer",
            "nested": {"image": np.zeros((2, 2, 3), np.uint8)}, "n": 3}


def _same(a, b) -> None:
    if isinstance(a, dict):
        assert set(a) == set(b)
        for k in a:
            _same(a[k], b[k])
    elif isinstance(a, (np.ndarray, np.generic)):
        assert a.dtype == b.dtype and np.shape(a) == np.shape(b) and np.array_equal(a, b)
    else:
        assert a == b


def test_round_trip_both_ways_with_openpi_client_on_numpy_2():
    openpi_msgpack = pytest.importorskip("openpi_client.msgpack_numpy")  # the compatibility check needs the real one
    assert int(np.__version__.split(".")[0]) >= 2
    _same(sample(), unpack(openpi_msgpack.packb(sample())))  # what the client sends, we read
    _same(sample(), openpi_msgpack.unpackb(pack(sample())))  # what we send, the client reads


@pytest.mark.parametrize("frame, match", [
    (b"\xc1", "malformed msgpack"),
    (pack({"a": np.zeros(3)})[:-2], "malformed msgpack"),
    (msgpack.packb(msgpack.ExtType(5, b"x")), "extension type 5"),
    (msgpack.packb({1: 2}), "malformed msgpack"),
    (b"\x91" * 5000, "malformed msgpack"),  # nesting deeper than the reader's stack
    (msgpack.packb({b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}), "not allowed"),
    (msgpack.packb({b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "<f4", b"shape": [3]}), "needs 12 bytes"),
    (msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "<f4", b"shape": [-1]}), "non-negative"),
    (msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "<f4", b"shape": [1] * 9}), "at most 8"),
    (msgpack.packb({b"__ndarray__": True, b"dtype": "<f4", b"shape": [0]}), "raw 'data'"),
    (msgpack.packb({b"__ndarray__": True, b"data": b"\0" * 4, b"dtype": "V4", b"shape": [1]}), "not allowed"),
    (msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "not-a-dtype", b"shape": [0]}), "dtype"),
    (msgpack.packb({b"__npgeneric__": True, b"data": "text", b"dtype": "<f4"}), "non-numeric"),
])
def test_malformed_frames_are_frame_errors(frame, match):
    with pytest.raises(FrameError, match=match):
        unpack(frame)


def test_object_arrays_are_not_sent():
    with pytest.raises(FrameError, match="dtype object"):
        pack({"a": np.array([object()])})
