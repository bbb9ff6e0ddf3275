"""Where policies and SAEs run: ``--device cuda|cpu|auto`` and the device of a module.

:func:`resolve_device` turns an option value into a torch device string; :func:`module_device` reads the device a
policy's root module holds its parameters on, which is where its hooks' tensors live, so that captured activations
are copied to the host and SAE edits are moved to that device (``eventsae.recording``, ``eventsae.interventions``).
"""

from __future__ import annotations

import torch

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


def module_device(module: torch.nn.Module | None) -> torch.device:
    """The device of ``module``'s first parameter (or buffer); the CPU for a module without any, or None."""
    if module is not None:
        for t in module.parameters():
            return t.device
        for t in module.buffers():
            return t.device
    return torch.device("cpu")


__all__ = ["DEVICES", "module_device", "resolve_device"]
