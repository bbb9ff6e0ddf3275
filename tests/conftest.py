"""Fixtures every test folder shares: ``simulated_device``, a CUDA device simulated on the CPU."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch


class OnDevice(torch.Tensor):
    """A tensor on a simulated device: mixing it with a host tensor of rank > 0 raises as CUDA does, ``numpy()``
    refuses; ``.cpu()`` / ``.to("cpu")`` give a host tensor. A sparse tensor built from device tensors is on their
    device, so sparse layouts are not checked (and stay plain tensors)."""

    @classmethod
    def __torch_function__(cls, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        name = getattr(func, "__name__", "")
        if name == "cpu" or (name == "to" and any(str(a) == "cpu" for a in list(args[1:]) + [kwargs.get("device")])):
            out = super().__torch_function__(func, types, args, kwargs)
            return out.as_subclass(torch.Tensor) if isinstance(out, torch.Tensor) else out
        if name == "numpy":
            raise TypeError("can't convert cuda:0 device type tensor to numpy")
        if not (name.startswith("_") and not name.startswith("__")):
            flat = []
            for a in list(args) + list(kwargs.values()):
                flat += list(a) if isinstance(a, (list, tuple)) else [a]
            with torch._C.DisableTorchFunctionSubclass():
                dense = [a for a in flat if isinstance(a, torch.Tensor) and a.layout == torch.strided]
            if any(isinstance(a, OnDevice) for a in dense) and any(
                    not isinstance(a, OnDevice) and a.dim() > 0 for a in dense):
                raise RuntimeError(f"Expected all tensors to be on the same device, cuda:0 and cpu! ({name})")
        with torch._C.DisableTorchFunctionSubclass():
            return _on_device(func(*args, **kwargs))


def _on_device(out):
    """Results on the simulated device: dense tensors become OnDevice (sparse ones stay as they are)."""
    if isinstance(out, torch.Tensor):
        return out.as_subclass(OnDevice) if out.layout == torch.strided else out
    if isinstance(out, (tuple, list)):
        return type(out)([_on_device(o) for o in out])
    return out


SIMULATED = torch.device("meta")  # the label the simulated device's tensors report (none lives there)


@pytest.fixture
def simulated_device(monkeypatch):
    """``eventsae.devices`` reads and moves devices through ``device_of`` / ``to_device``: route them to OnDevice for
    the device ``SIMULATED``. Returns a namespace: ``device``, ``tensor`` (the OnDevice class)."""
    from eventsae import devices

    def device_of(t):
        return SIMULATED if isinstance(t, OnDevice) else t.device

    def to_device(x, device):
        if device != SIMULATED:
            return x.to(device)
        if isinstance(x, torch.nn.Module):
            for mod in x.modules():
                for name, p in list(mod._parameters.items()):
                    if p is not None:
                        mod._parameters[name] = torch.nn.Parameter(p.detach().as_subclass(OnDevice),
                                                                   requires_grad=False)
                for name, b in list(mod._buffers.items()):
                    if b is not None:
                        mod._buffers[name] = b.as_subclass(OnDevice)
            return x
        return x.as_subclass(OnDevice)

    monkeypatch.setattr(devices, "device_of", device_of)
    monkeypatch.setattr(devices, "to_device", to_device)
    monkeypatch.setattr(devices, "_COPIES", type(devices._COPIES)())
    return SimpleNamespace(device=SIMULATED, tensor=OnDevice)
