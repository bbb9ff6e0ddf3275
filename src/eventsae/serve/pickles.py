"""The pickled payloads of LeRobot's async-inference protocol, read with a restricted unpickler and written by hand.

LeRobot's robot client (``lerobot.async_inference.robot_client``, LeRobot 0.3-0.4) sends Python pickles inside its
gRPC messages: a ``RemotePolicyConfig`` in ``PolicySetup.data`` and a ``TimedObservation`` (a dict of motor
readings, camera frames and the task string) in the ``Observation.data`` parts; it reads back a pickled list of
``TimedAction`` from ``Actions.data``. ``pickle.loads`` on such bytes runs whatever the sender put in them, so the
server never calls it: :class:`RestrictedUnpickler` resolves only the globals in :data:`ADMITTED` (LeRobot's three
message classes and its ``PolicyFeature``/``FeatureType``, each mapped to a plain stand-in here, and numpy's array and
scalar constructors, wrapped to refuse object dtypes); any other global (``os.system``, ``builtins.eval``,
``subprocess.Popen``, a ``__reduce__`` gadget's callable, an unknown class) and any persistent id or out-of-band
buffer is refused with :class:`PickleRefused`, as is a payload over its byte limit, a graph deeper than
:data:`MAX_DEPTH` or with more than :data:`MAX_NODES` objects, and a decoded value of another type than the
message's fields allow. LeRobot need not be installed: the stand-ins are eventsae's own.

:func:`dump_timed_actions` writes the answer without pickling any eventsae object: the opcodes of a list of
``lerobot.async_inference.helpers.TimedAction`` whose ``action`` is ``torch.tensor([...])``, which LeRobot's client
unpickles into its own classes (float32 tensors, as its server sends).
"""

from __future__ import annotations

import dataclasses
import io
import math
import pickle
import struct
from dataclasses import dataclass, field
from typing import Any

import numpy as np

LEROBOT_HELPERS = "lerobot.async_inference.helpers"
LEROBOT_TYPES = "lerobot.configs.types"
MAX_DEPTH = 12
MAX_NODES = 100_000
MAX_TEXT = 10_000


class PickleRefused(ValueError):
    """A pickled payload the restricted unpickler does not admit (names what it refused)."""


@dataclass
class TimedObservationData:
    """eventsae's stand-in of LeRobot's ``TimedObservation`` (its fields, checked)."""

    timestamp: float = math.nan
    timestep: int = -1
    observation: dict = field(default_factory=dict)
    must_go: bool = False


@dataclass
class TimedActionData:
    """eventsae's stand-in of LeRobot's ``TimedAction`` (what eventsae's own test client reads back)."""

    timestamp: float = math.nan
    timestep: int = -1
    action: Any = None


@dataclass
class RemotePolicyConfigData:
    """eventsae's stand-in of LeRobot's ``RemotePolicyConfig``."""

    policy_type: str = ""
    pretrained_name_or_path: str = ""
    lerobot_features: dict = field(default_factory=dict)
    actions_per_chunk: int = 0
    device: str = "cpu"
    rename_map: dict = field(default_factory=dict)


@dataclass
class PolicyFeatureData:
    """eventsae's stand-in of LeRobot's ``PolicyFeature`` (``type`` as the FeatureType's value)."""

    type: str = ""
    shape: tuple = ()


def _fields_setter(cls: type) -> Any:
    fields_ = dataclasses.fields(cls)  # type: ignore[arg-type]
    names = {f.name for f in fields_}

    def setstate(self: Any, state: Any) -> None:
        if isinstance(state, tuple) and len(state) == 2 and state[0] is None:  # (None, slots) of slotted classes
            state = state[1]
        if not isinstance(state, dict) or not all(isinstance(k, str) for k in state):
            raise PickleRefused(f"{cls.__name__}: its state is not a map of field names")
        unknown = sorted(set(state) - names)
        if unknown:
            raise PickleRefused(f"{cls.__name__}: unexpected fields {unknown[:5]}")
        for f in fields_:
            default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
            object.__setattr__(self, f.name, state.get(f.name, default))

    return setstate


for _cls in (TimedObservationData, TimedActionData, RemotePolicyConfigData, PolicyFeatureData):
    _cls.__setstate__ = _fields_setter(_cls)  # type: ignore[attr-defined]


def _no_object(dtype: Any) -> np.dtype:
    dt = np.dtype(dtype)
    if dt.hasobject:
        raise PickleRefused("numpy arrays of Python objects are not admitted")
    return dt


def _reconstruct(subtype: Any, shape: Any, dtype: Any) -> np.ndarray:
    if subtype is not np.ndarray:
        raise PickleRefused(f"numpy array subclass {getattr(subtype, '__name__', subtype)!r} is not admitted")
    return np.ndarray.__new__(np.ndarray, shape, _no_object(dtype))


def _scalar(dtype: Any, data: Any = None) -> Any:
    dt = _no_object(dtype)
    if not isinstance(data, bytes) or len(data) != dt.itemsize:
        raise PickleRefused("a numpy scalar's bytes do not match its dtype")
    return np.frombuffer(data, dt)[0]


def _frombuffer(buf: Any, dtype: Any, shape: Any, order: Any) -> np.ndarray:
    dt = _no_object(dtype)
    if not isinstance(buf, (bytes, bytearray)):
        raise PickleRefused("a numpy array's buffer must be bytes")
    arr = np.frombuffer(bytes(buf), dt)
    return arr.reshape(shape, order="F" if order == "F" else "C").copy()


def _dtype(obj: Any, align: Any = False, copy: Any = False) -> np.dtype:
    if not isinstance(obj, str) or len(obj) > 16:
        raise PickleRefused("a numpy dtype must be named by a short type string")
    _no_object(obj)
    return np.dtype(obj, bool(align), bool(copy))


def _latin1(text: Any, encoding: Any = "utf-8") -> bytes:
    """``_codecs.encode`` as protocol-2 pickles use it for bytes (a latin-1 string); nothing else."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise PickleRefused("_codecs.encode is admitted only for the latin-1 bytes of protocol-2 pickles")
    return text.encode("latin1")


def _feature_type(value: Any) -> str:
    if not isinstance(value, str) or len(value) > 100:
        raise PickleRefused("FeatureType: its value must be a short string")
    return value


def _tensor(values: Any) -> np.ndarray:
    if not isinstance(values, list) or not all(isinstance(v, float) for v in values):
        raise PickleRefused("torch.tensor: only a flat list of floats is admitted")
    return np.asarray(values, np.float32)


# (module, name) -> what it stands for when unpickled. numpy moved its internals to numpy._core in 2.0; pickles name
# the module of the numpy that wrote them.
ADMITTED: dict[tuple[str, str], Any] = {
    (LEROBOT_HELPERS, "TimedObservation"): TimedObservationData,
    (LEROBOT_HELPERS, "RemotePolicyConfig"): RemotePolicyConfigData,
    (LEROBOT_TYPES, "PolicyFeature"): PolicyFeatureData,
    (LEROBOT_TYPES, "FeatureType"): _feature_type,
    **{(f"numpy.{core}.multiarray", "_reconstruct"): _reconstruct for core in ("core", "_core")},
    **{(f"numpy.{core}.multiarray", "scalar"): _scalar for core in ("core", "_core")},
    **{(f"numpy.{core}.numeric", "_frombuffer"): _frombuffer for core in ("core", "_core")},
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): _dtype,
    ("_codecs", "encode"): _latin1,
}
# What an answer holds: eventsae's own client (tests) reads actions back with these.
ADMITTED_ACTIONS: dict[tuple[str, str], Any] = {(LEROBOT_HELPERS, "TimedAction"): TimedActionData,
                                                ("torch", "tensor"): _tensor}


class RestrictedUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` that resolves only ``admitted`` globals (see the module docstring)."""

    def __init__(self, data: bytes, admitted: dict[tuple[str, str], Any]):
        super().__init__(io.BytesIO(data))
        self._admitted = admitted

    def find_class(self, module: str, name: str) -> Any:
        found = self._admitted.get((module, name))
        if found is None:
            raise PickleRefused(f"pickled payload names {module}.{name}, which is not among the admitted types")
        return found

    def persistent_load(self, pid: Any) -> Any:
        raise PickleRefused("pickled payload uses a persistent id, which is not admitted")


def _check_graph(obj: Any) -> None:
    """PickleRefused for a graph deeper than MAX_DEPTH or with more than MAX_NODES containers and values (each node
    counted once, so shared references cannot multiply the walk)."""
    seen: set[int] = set()
    stack: list[tuple[Any, int]] = [(obj, 0)]
    while stack:
        o, depth = stack.pop()
        if depth > MAX_DEPTH:
            raise PickleRefused(f"pickled payload nests deeper than {MAX_DEPTH} levels")
        if id(o) in seen:
            continue
        seen.add(id(o))
        if len(seen) > MAX_NODES:
            raise PickleRefused(f"pickled payload holds more than {MAX_NODES} objects")
        if isinstance(o, np.ndarray) and o.dtype.hasobject:
            raise PickleRefused("numpy arrays of Python objects are not admitted")
        children: Any = ()
        if isinstance(o, dict):
            children = [*o.keys(), *o.values()]
        elif isinstance(o, (list, tuple, set, frozenset)):
            children = o
        elif hasattr(o, "__dataclass_fields__"):
            children = list(vars(o).values())
        stack.extend((c, depth + 1) for c in children)


def restricted_loads(data: bytes, max_bytes: int, admitted: dict[tuple[str, str], Any] = ADMITTED) -> Any:
    """The object pickled in ``data``, through :class:`RestrictedUnpickler`; PickleRefused otherwise."""
    if not isinstance(data, (bytes, bytearray)):
        raise PickleRefused(f"expected bytes, got {type(data).__name__}")
    if len(data) > max_bytes:
        raise PickleRefused(f"pickled payload of {len(data)} bytes is over the limit of {max_bytes}")
    try:
        obj = RestrictedUnpickler(bytes(data), admitted).load()
    except PickleRefused:
        raise
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError,
            struct.error, MemoryError, RecursionError, OverflowError) as exc:
        raise PickleRefused(f"not a valid pickle of the admitted types ({type(exc).__name__}: {exc})"[:300]) from exc
    _check_graph(obj)
    return obj


def _is_value(v: Any) -> bool:
    if isinstance(v, (bool, int, float)) or v is None:
        return True
    if isinstance(v, str):
        return len(v) <= MAX_TEXT
    return isinstance(v, (np.ndarray, np.generic)) and v.dtype.kind in "biuf"


def load_timed_observation(data: bytes, max_bytes: int) -> TimedObservationData:
    """A ``TimedObservation`` (timestamp, timestep, a map of readings / frames / the task, must_go), checked."""
    obs = restricted_loads(data, max_bytes)
    if not isinstance(obs, TimedObservationData):
        raise PickleRefused(f"expected a TimedObservation, got {type(obs).__name__}")
    ts, step = obs.timestamp, obs.timestep
    if not isinstance(ts, (int, float)) or isinstance(ts, bool) or not math.isfinite(ts):
        raise PickleRefused("TimedObservation.timestamp must be a finite number")
    if not isinstance(step, int) or isinstance(step, bool) or not 0 <= step < (1 << 30):
        raise PickleRefused("TimedObservation.timestep must be an integer in [0, 2**30)")
    if not isinstance(obs.must_go, bool):
        raise PickleRefused("TimedObservation.must_go must be a bool")
    if not isinstance(obs.observation, dict) or not all(isinstance(k, str) for k in obs.observation):
        raise PickleRefused("TimedObservation.observation must be a map with string keys")
    bad = sorted(k for k, v in obs.observation.items() if not _is_value(v))
    if bad:
        raise PickleRefused(f"TimedObservation.observation: values of {bad[:5]} are not numbers, strings or "
                            "numeric arrays")
    return obs


def load_policy_setup(data: bytes, max_bytes: int) -> RemotePolicyConfigData:
    """A ``RemotePolicyConfig``, checked (its features: maps of plain values or PolicyFeatures)."""
    cfg = restricted_loads(data, max_bytes)
    if not isinstance(cfg, RemotePolicyConfigData):
        raise PickleRefused(f"expected a RemotePolicyConfig, got {type(cfg).__name__}")
    for name in ("policy_type", "pretrained_name_or_path", "device"):
        v = getattr(cfg, name)
        if not isinstance(v, str) or len(v) > MAX_TEXT:
            raise PickleRefused(f"RemotePolicyConfig.{name} must be a string")
    n = cfg.actions_per_chunk
    if not isinstance(n, int) or isinstance(n, bool) or not 0 < n <= 100_000:
        raise PickleRefused("RemotePolicyConfig.actions_per_chunk must be a positive integer")
    if not isinstance(cfg.lerobot_features, dict) or not isinstance(cfg.rename_map, dict):
        raise PickleRefused("RemotePolicyConfig.lerobot_features and rename_map must be maps")
    return cfg


def _op_float(x: float) -> bytes:
    return pickle.BINFLOAT + struct.pack(">d", float(x))


def _op_int(n: int) -> bytes:
    n = int(n)
    if 0 <= n < (1 << 31):
        return pickle.BININT + struct.pack("<i", n)
    raw = n.to_bytes((n.bit_length() + 8) // 8, "little", signed=True)
    return pickle.LONG1 + bytes([len(raw)]) + raw


def _op_text(s: str) -> bytes:
    raw = s.encode()
    return pickle.SHORT_BINUNICODE + bytes([len(raw)]) + raw


def dump_timed_actions(actions: np.ndarray, first_timestep: int, first_timestamp: float, dt: float) -> bytes:
    """The pickle of ``[TimedAction(timestamp=first_timestamp + i * dt, timestep=first_timestep + i,
    action=torch.tensor(actions[i])) ...]`` (protocol 2, LeRobot's classes named, nothing else imported)."""
    rows = np.asarray(actions, np.float32)
    if rows.ndim != 2 or not np.isfinite(rows).all():
        raise ValueError("actions must be a finite float array [H, A]")
    out = [pickle.PROTO + b"\x02", pickle.EMPTY_LIST]
    if len(rows):
        out.append(pickle.MARK)
    for i, row in enumerate(rows):
        out += [pickle.GLOBAL + f"{LEROBOT_HELPERS}\nTimedAction\n".encode(), pickle.EMPTY_TUPLE, pickle.NEWOBJ,
                pickle.EMPTY_DICT, pickle.MARK,
                _op_text("timestamp"), _op_float(first_timestamp + i * dt),
                _op_text("timestep"), _op_int(first_timestep + i),
                _op_text("action"), pickle.GLOBAL + b"torch\ntensor\n", pickle.EMPTY_LIST, pickle.MARK,
                *[_op_float(v) for v in row.tolist()], pickle.APPENDS, pickle.TUPLE1, pickle.REDUCE,
                pickle.SETITEMS, pickle.BUILD]
    if len(rows):
        out.append(pickle.APPENDS)
    out.append(pickle.STOP)
    return b"".join(out)


def load_timed_actions(data: bytes, max_bytes: int) -> list[TimedActionData]:
    """The answer :func:`dump_timed_actions` wrote (or LeRobot's server), read back restricted (actions as float32
    arrays); for eventsae's own client."""
    rows = restricted_loads(data, max_bytes, ADMITTED_ACTIONS)
    if not isinstance(rows, list) or not all(isinstance(r, TimedActionData) for r in rows):
        raise PickleRefused("expected a list of TimedAction")
    return rows


__all__ = ["ADMITTED", "ADMITTED_ACTIONS", "MAX_DEPTH", "MAX_NODES", "PickleRefused", "PolicyFeatureData",
           "RemotePolicyConfigData", "RestrictedUnpickler", "TimedActionData", "TimedObservationData",
           "dump_timed_actions", "load_policy_setup", "load_timed_actions", "load_timed_observation",
           "restricted_loads"]
