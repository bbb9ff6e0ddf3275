"""The restricted unpickler of LeRobot's async-inference payloads (eventsae.serve.pickles): it admits LeRobot's
message classes and numeric numpy values and refuses everything else, on a plain install (no LeRobot, no grpcio)."""

from __future__ import annotations

import builtins
import os
import pickle
import subprocess
import sys
import types
from dataclasses import dataclass

import numpy as np
import pytest

# Classes with LeRobot's names, module and fields, so that pickle writes what LeRobot's client writes (where LeRobot
# is installed, its own classes are pickled instead by the LeRobot-environment test).
from lerobot_helpers import HELPERS, RemotePolicyConfig, TimedObservation

from eventsae.serve.pickles import (
    MAX_DEPTH,
    PickleRefused,
    RemotePolicyConfigData,
    dump_timed_actions,
    load_policy_setup,
    load_timed_actions,
    load_timed_observation,
    restricted_loads,
)


@pytest.fixture
def lerobot_names(monkeypatch):
    """Make the two classes picklable under LeRobot's module name (a fake module, removed after the test)."""
    mod = types.ModuleType(HELPERS)
    for cls in (TimedObservation, RemotePolicyConfig):
        setattr(mod, cls.__name__, cls)
    for name in ("lerobot", "lerobot.async_inference"):
        if name not in sys.modules:
            monkeypatch.setitem(sys.modules, name, types.ModuleType(name))
    monkeypatch.setitem(sys.modules, HELPERS, mod)


def observation(**extra):
    obs = {"x.pos": np.float64(0.1), "y.pos": 0.6, "z.pos": np.float32(0.15), "gripper.pos": 1.0,
           "front": np.zeros((48, 64, 3), np.uint8), "task": "reach the red goal"}
    obs.update(extra)
    return obs


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_lerobot_observation_pickles_are_read_in_every_protocol(lerobot_names, protocol):
    data = pickle.dumps(TimedObservation(12.5, 7, observation(), must_go=True), protocol=protocol)
    got = load_timed_observation(data, 1 << 20)
    assert (got.timestamp, got.timestep, got.must_go) == (12.5, 7, True)
    assert got.observation["front"].shape == (48, 64, 3) and got.observation["front"].dtype == np.uint8
    assert float(got.observation["x.pos"]) == 0.1 and got.observation["task"] == "reach the red goal"


def test_policy_setup_is_read(lerobot_names):
    feats = {"observation.state": {"dtype": "float32", "shape": (4,), "names": ["x.pos", "y.pos", "z.pos", "g.pos"]}}
    data = pickle.dumps(RemotePolicyConfig("act", "eventsae", feats, 8, "cpu", {}))
    got = load_policy_setup(data, 1 << 20)
    assert isinstance(got, RemotePolicyConfigData) and got.actions_per_chunk == 8
    assert got.lerobot_features["observation.state"]["names"][0] == "x.pos"


class _Gadget:
    def __init__(self, fn, *args):
        self.fn, self.args = fn, args

    def __reduce__(self):
        return self.fn, self.args


@pytest.mark.parametrize("payload", [
    _Gadget(os.system, "touch /tmp/eventsae-pwned"),
    _Gadget(subprocess.Popen, ["true"]),
    _Gadget(builtins.eval, "1 + 1"),
    _Gadget(builtins.exec, "import os"),
    _Gadget(builtins.__import__, "os"),
    _Gadget(pickle.loads, b"."),
], ids=["os.system", "subprocess.Popen", "builtins.eval", "builtins.exec", "__import__", "nested pickle.loads"])
def test_reduce_gadgets_are_refused(payload, tmp_path):
    data = pickle.dumps(payload)
    with pytest.raises(PickleRefused, match="not among the admitted types"):
        restricted_loads(data, 1 << 20)
    with pytest.raises(PickleRefused):
        load_timed_observation(data, 1 << 20)


def test_a_gadget_inside_an_observation_is_refused_before_it_runs(lerobot_names, tmp_path):
    marker = tmp_path / "ran"
    data = pickle.dumps(TimedObservation(1.0, 0, observation(evil=_Gadget(os.system, f"touch {marker}"))))
    with pytest.raises(PickleRefused, match="posix.system|os.system|not among"):
        load_timed_observation(data, 1 << 20)
    assert not marker.exists()


def test_hand_written_global_opcodes_are_refused():
    for module, name in (("os", "system"), ("builtins", "eval"), ("subprocess", "check_output"),
                         ("numpy", "load"), ("torch", "load"), ("copyreg", "_reconstructor")):
        data = b"\x80\x02c" + f"{module}\n{name}\n".encode() + b"X\x04\x00\x00\x00echo\x85R."
        with pytest.raises(PickleRefused, match=f"{module}.{name}"):
            restricted_loads(data, 1 << 20)


@dataclass
class Unexpected:
    x: int = 1


def test_an_unexpected_class_is_refused(lerobot_names, monkeypatch):
    monkeypatch.setattr(Unexpected, "__module__", HELPERS)
    monkeypatch.setattr(sys.modules[HELPERS], "Unexpected", Unexpected, raising=False)
    with pytest.raises(PickleRefused, match="Unexpected"):
        restricted_loads(pickle.dumps(Unexpected()), 1 << 20)
    with pytest.raises(PickleRefused, match="expected a TimedObservation"):
        load_timed_observation(pickle.dumps({"timestep": 0}), 1 << 20)


def test_object_arrays_persistent_ids_and_bad_fields_are_refused(lerobot_names):
    with pytest.raises(PickleRefused, match="objects"):
        load_timed_observation(pickle.dumps(TimedObservation(1.0, 0, observation(
            bad=np.array([1, "a"], dtype=object)))), 1 << 20)
    with pytest.raises(PickleRefused, match="numbers, strings or numeric arrays"):
        load_timed_observation(pickle.dumps(TimedObservation(1.0, 0, observation(bad=[1, 2]))), 1 << 20)
    with pytest.raises(PickleRefused, match="timestep"):
        load_timed_observation(pickle.dumps(TimedObservation(1.0, -3, observation())), 1 << 20)
    with pytest.raises(PickleRefused, match="timestamp"):
        load_timed_observation(pickle.dumps(TimedObservation(float("nan"), 0, observation())), 1 << 20)
    with pytest.raises(PickleRefused, match="persistent id"):
        restricted_loads(b"\x80\x02X\x01\x00\x00\x00aQ.", 1 << 20)


def test_oversized_deep_and_broken_payloads_are_refused(lerobot_names):
    data = pickle.dumps(TimedObservation(1.0, 0, observation(front=np.zeros((512, 512, 3), np.uint8))))
    with pytest.raises(PickleRefused, match="over the limit"):
        load_timed_observation(data, 100_000)
    deep: list = []
    for _ in range(MAX_DEPTH + 5):
        deep = [deep]
    with pytest.raises(PickleRefused, match="deeper"):
        restricted_loads(pickle.dumps(deep), 1 << 20)
    shared: list = [1.0]
    for _ in range(60):  # 2**60 paths through shared lists: the check visits each list once, then refuses the depth
        shared = [shared, shared]
    with pytest.raises(PickleRefused, match="deeper"):
        restricted_loads(pickle.dumps(shared), 1 << 20)
    for junk in (b"", b"\x80\x05", b"not a pickle", pickle.dumps(TimedObservation(1.0, 0, {}))[:-5]):
        with pytest.raises(PickleRefused):
            restricted_loads(junk, 1 << 20)


def test_the_answer_reads_back_as_timed_actions():
    chunk = np.array([[0.1, -0.2, 0.3, 1.0], [0.2, -0.1, 0.25, 0.5]], np.float32)
    rows = load_timed_actions(dump_timed_actions(chunk, 40, 1000.0, 0.05), 1 << 20)
    assert [r.timestep for r in rows] == [40, 41]
    assert [r.timestamp for r in rows] == pytest.approx([1000.0, 1000.05])
    assert np.array_equal(np.stack([r.action for r in rows]), chunk)
    # the answer names only LeRobot's TimedAction and torch.tensor (what LeRobot's own client unpickles)
    import pickletools

    names = {a for op, a, _ in pickletools.genops(dump_timed_actions(chunk, 0, 0.0, 0.1)) if op.name == "GLOBAL"}
    assert names == {f"{HELPERS} TimedAction", "torch tensor"}


def test_torch_tensor_pickles_are_refused():
    torch = pytest.importorskip("torch")
    with pytest.raises(PickleRefused, match="torch"):
        restricted_loads(pickle.dumps(torch.zeros(3)), 1 << 20)
