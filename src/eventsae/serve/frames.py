"""The wire format of the openpi websocket protocol: msgpack, with numpy arrays as openpi_client packs them.

An array travels as the map ``{b"__ndarray__": True, b"data": <raw bytes>, b"dtype": "<f4", b"shape": [..]}`` and
a numpy scalar as ``{b"__npgeneric__": True, b"data": <value>, b"dtype": "<f4"}`` (``openpi_client.msgpack_numpy``).
:func:`pack` writes that format; :func:`unpack` reads it defensively, since a frame comes from the network: only
bool, integer and float dtypes, at most :data:`MAX_NDIM` dimensions, a data length that matches the shape, no
msgpack extension types, map keys that are strings, and every error a :class:`FrameError` (never another exception
and never a crash of the reader).

Decoding runs on the server's event loop, so its cost is bounded before and while it runs, whatever the frame holds:
no array longer than :data:`MAX_ARRAY_LEN` or map longer than :data:`MAX_MAP_LEN` (refused at its header, before any
element is read), at most :data:`MAX_CONTAINERS` arrays and maps in a frame and :data:`MAX_ELEMENTS` elements in
them together (counted as each container is completed, so at most one array past the budget is built). A 16 MiB
frame of empty maps, which took seconds to decode, is refused after :data:`MAX_CONTAINERS` of them (well under a
millisecond); an observation with an ``ee_path`` of 10,000 listed points is far inside every bound.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

MAX_NDIM = 8
MAX_ARRAY_LEN = 65_536
MAX_MAP_LEN = 1024
MAX_CONTAINERS = 20_000
MAX_ELEMENTS = 262_144
ALLOWED_KINDS = frozenset("biuf")  # bool, signed and unsigned integers, floats


class FrameError(ValueError):
    """A frame that is not well-formed msgpack-numpy (names what is wrong)."""


def _encode(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind not in ALLOWED_KINDS:
        raise FrameError(f"cannot send an array of dtype {obj.dtype} (bool, integer and float only)")
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj)
        return {b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": arr.dtype.str, b"shape": list(arr.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot pack an object of type {type(obj).__name__}")


def pack(obj: Any) -> bytes:
    """One binary frame: ``obj`` (dicts, lists, str, numbers, numpy arrays) as msgpack-numpy."""
    data = msgpack.packb(obj, default=_encode, use_bin_type=True)
    assert data is not None  # packb without a stream returns the bytes
    return data


def _dtype(spec: Any) -> np.dtype:
    if not isinstance(spec, (str, bytes)) or len(spec) > 8:
        raise FrameError(f"array dtype must be a short dtype string such as '<f4', got {spec!r}")
    try:
        dt = np.dtype(spec.decode() if isinstance(spec, bytes) else spec)
    except (TypeError, ValueError) as exc:
        raise FrameError(f"unknown array dtype {spec!r}") from exc
    if dt.kind not in ALLOWED_KINDS or dt.fields is not None or dt.subdtype is not None:
        raise FrameError(f"array dtype {dt} is not allowed (bool, integer and float only)")
    return dt


def _array(obj: dict) -> np.ndarray:
    data, shape = obj.get(b"data"), obj.get(b"shape")
    if not isinstance(data, bytes):
        raise FrameError("array without its raw 'data' bytes")
    dt = _dtype(obj.get(b"dtype"))
    if not isinstance(shape, list) or len(shape) > MAX_NDIM or not all(
            isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape):
        raise FrameError(f"array shape must be a list of at most {MAX_NDIM} non-negative integers, got {shape!r}")
    n = 1
    for dim in shape:
        n *= dim
    if n * dt.itemsize != len(data):
        raise FrameError(f"array of shape {tuple(shape)} and dtype {dt} needs {n * dt.itemsize} bytes, "
                         f"the frame holds {len(data)}")
    return np.frombuffer(data, dtype=dt).reshape(shape)


def _scalar(obj: dict) -> np.generic:
    dt = _dtype(obj.get(b"dtype"))
    value = obj.get(b"data")
    if isinstance(value, (dict, list, str, bytes)) or value is None:
        raise FrameError(f"numpy scalar with a non-numeric value {value!r}")
    try:
        return dt.type(value)
    except (TypeError, ValueError, OverflowError) as exc:
        raise FrameError(f"numpy scalar {value!r} does not fit dtype {dt}") from exc


def _decode(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        return _array(obj)
    if b"__npgeneric__" in obj:
        return _scalar(obj)
    return obj


def _no_ext(code: int, data: bytes) -> Any:
    raise FrameError(f"msgpack extension type {code} is not allowed")


class _Budget:
    """Counts the containers and elements of one frame as the reader completes them (see the module docstring)."""

    def __init__(self) -> None:
        self.containers = 0
        self.elements = 0

    def _count(self, n: int) -> None:
        self.containers += 1
        self.elements += n
        if self.containers > MAX_CONTAINERS:
            raise FrameError(f"more than {MAX_CONTAINERS} arrays and maps in one frame")
        if self.elements > MAX_ELEMENTS:
            raise FrameError(f"more than {MAX_ELEMENTS} elements in the arrays and maps of one frame")

    def map(self, obj: dict) -> Any:
        self._count(len(obj))
        return _decode(obj)

    def list(self, obj: list) -> list:
        self._count(len(obj))
        return obj


def unpack(data: bytes) -> Any:
    """The object in one binary frame; :class:`FrameError` for anything that is not well-formed msgpack-numpy."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise FrameError(f"expected a binary frame, got {type(data).__name__}")
    budget = _Budget()
    try:
        return msgpack.unpackb(bytes(data), object_hook=budget.map, list_hook=budget.list, ext_hook=_no_ext, raw=False,
                               strict_map_key=True, timestamp=0, max_array_len=MAX_ARRAY_LEN, max_map_len=MAX_MAP_LEN)
    except FrameError:
        raise
    except Exception as exc:  # msgpack raises ExtraData, FormatError, StackError, ValueError, TypeError, ...
        raise FrameError(f"malformed msgpack ({type(exc).__name__}: {exc})"[:300]) from None


__all__ = ["FrameError", "pack", "unpack", "MAX_NDIM", "ALLOWED_KINDS", "MAX_ARRAY_LEN", "MAX_MAP_LEN", "MAX_CONTAINERS",
           "MAX_ELEMENTS"]
