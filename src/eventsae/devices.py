"""Where policies and SAEs run: ``--device cuda|cpu|auto`` and the device of a module.

:func:`resolve_device` turns an option value into a torch device string. A stage that opens a policy does so inside
:func:`using` (or through :func:`open_policy_on`, a picklable factory for trial workers): the real-VLA adapters
(``openvla:``, ``lerobot:``) load on :func:`requested_device` unless told otherwise; the built-in policies run on the
CPU, whatever the device asked for (only an adapter reads :func:`requested_device`). Hooks see tensors on the
policy's device: captured activations are copied to the host (``eventsae.recording``) and interventions move their
SAE and tensors to that device (``eventsae.interventions``, :func:`module_on`).

Every stage that runs a policy or an SAE takes the option: ``record``, ``sites``, ``policy eval``, ``sae train`` (its
calibration and diagnostics too), ``sae eval``, ``codes``, ``rank`` (its codes, and the policy its
``--attribution-rows`` re-runs), ``monitor train`` (its codes), ``serve`` (the policy; the served SAEs, their edits and
the monitor on the policy's device, :func:`policy_device`), every ``evaluate <experiment>`` (the trial workers open the
policy through :func:`open_policy_on`; the experiment's own codes and offline metrics run there) and the study
(``StudyConfig.device`` / ``demo --device``, passed to each of these stages). The device is part of no
stage's identity: a stage's pinned config leaves it out or does not compare it, so a run resumes on another device.
"""

from __future__ import annotations

import contextlib
import contextvars
import copy
import weakref
from collections.abc import Iterator
from typing import TypeVar

import torch

T = TypeVar("T", torch.Tensor, torch.nn.Module)
DEVICES = ("auto", "cpu", "cuda")


def resolve_device(name: str | None = None) -> str:
    """``auto`` / None -> ``cuda`` when torch sees a GPU, else ``cpu``; ``cpu``, ``cuda``, ``cuda:<i>`` as given.

    A ValueError for another value, or for ``cuda`` on a machine where torch sees no GPU."""
    value = "auto" if name is None else str(name).strip().lower()
    if value == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if value == "cpu":
        return "cpu"
    if value == "cuda" or (value.startswith("cuda:") and value[5:].isdigit()):
        if not torch.cuda.is_available():
            raise ValueError(f"device {name!r}: torch sees no CUDA device here (torch {torch.__version__}); "
                             "use --device cpu or auto")
        return value
    raise ValueError(f"device {name!r}; valid: {', '.join(DEVICES)} (or cuda:<index>)")


_REQUESTED: contextvars.ContextVar[str | None] = contextvars.ContextVar("eventsae_device", default=None)


@contextlib.contextmanager
def using(name: str | None) -> Iterator[str]:
    """Within the block, :func:`requested_device` is ``resolve_device(name)`` (checked on entry)."""
    token = _REQUESTED.set(resolve_device(name))
    try:
        yield _REQUESTED.get() or "cpu"
    finally:
        _REQUESTED.reset(token)


def requested_device() -> str:
    """The device of the enclosing :func:`using` block, else ``auto``'s (CUDA when there is one)."""
    return _REQUESTED.get() or resolve_device("auto")


def open_policy_on(spec: str, device: str | None):
    """``open_policy(spec)`` with its adapter loading on ``device`` (a module-level function: trial workers rebuild
    ``functools.partial(open_policy_on, spec, device)`` by reference)."""
    from eventsae.policies.resolve import open_policy

    with using(device):
        return open_policy(spec)


def module_device(module: torch.nn.Module | None) -> torch.device:
    """The device of ``module``'s first parameter (or buffer); the CPU for a module without any, or None."""
    if module is not None:
        for t in module.parameters():
            return t.device
        for t in module.buffers():
            return t.device
    return torch.device("cpu")


def policy_device(policy) -> torch.device:
    """Where ``policy`` runs: its ``device`` attribute where it has one (the real-VLA adapters), else the device of
    its modules' first parameter (``root_module()``, or the policy itself when it is a module), else the CPU."""
    dev = getattr(policy, "device", None)
    if isinstance(dev, (torch.device, str)):
        return torch.device(dev)
    root = getattr(policy, "root_module", None)
    module = root() if callable(root) else policy if isinstance(policy, torch.nn.Module) else None
    if isinstance(module, torch.nn.Module):
        for t in module.parameters():
            return device_of(t)
    return torch.device("cpu")


def device_of(t: torch.Tensor) -> torch.device:
    """The device a tensor lives on (one place to read it, so tests can stand in a device they do not have)."""
    return t.device


def to_device(x: T, device: torch.device | str) -> T:
    """``x.to(device)`` for a tensor or a module (one place to move things, for the same reason)."""
    return x.to(device)


_COPIES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def module_on(module: torch.nn.Module, device: torch.device) -> torch.nn.Module:
    """``module`` itself when its parameters are on ``device``, else one frozen copy of it there, shared by every
    caller (an SAE used by many interventions is copied to the policy's GPU once; the original stays where it was,
    so code that encodes stored activations on the host keeps working)."""
    first = next(iter(module.parameters()), None)
    if first is None or device_of(first) == device:
        return module
    per = _COPIES.setdefault(module, {})
    key = str(device)
    if key not in per:
        per[key] = to_device(copy.deepcopy(module), device)
    return per[key]


__all__ = ["DEVICES", "device_of", "module_device", "module_on", "open_policy_on", "policy_device", "requested_device",
           "resolve_device", "to_device", "using"]
