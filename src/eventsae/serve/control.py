"""Live interventions of ``eventsae serve``: the control messages and the current intervention.

A control message is a binary msgpack frame ``{"eventsae": {"op": ..., ...}}`` on the policy socket, from a
connection that presented the API key (``Authorization: Api-Key <key>``):

* ``{"op": "set", "site": S, "features": [i, ...], "mode": "latent" | "steer", "alpha": a, "token_kind": k,
  "shadow": false}``: ``latent`` is the residual-preserving edit z'_S = alpha z_S (alpha = 0: zero-out);
  ``steer`` adds alpha times the decoder row of the one feature given. ``shadow``: compute the edited chunk beside
  the unedited one, return the unedited, log the difference.
* ``{"op": "off"}``: no edit.
* ``{"op": "status"}``: the current intervention, unchanged.
* ``{"op": "end_episode", ...}``: see :mod:`eventsae.serve.steplog` (handled by the server).

``set`` and ``off`` give the new state the next intervention id (0 is "none" at the first start; a server restarted
on the same run starts at "none" with the id after the last one in ``serve/interventions.jsonl``); it applies from
the next request, reaching an arm that is executing a chunk as ``--edit-switch`` says (:mod:`eventsae.serve.switch`),
and every response and log row names the id it was computed under. The SAEs are the ones
the server was started with (``--sae``): a control message cannot make the server read a file.

Types are strict: ``features`` are integers (not ``True``), ``alpha`` a number (not ``"1e3"``), ``shadow`` a bool
(not ``"yes"``), ``site`` and ``token_kind`` strings; numpy scalars and integer arrays count as the Python values
they hold. A field an op does not take (``status`` with ``site``, say) is refused. A ``set`` message is a
:class:`ControlSpec`, the :class:`~eventsae.interventions.InterventionSpec` of the trial engine narrowed to these
fields, and becomes its hook through the same :func:`~eventsae.interventions.build_intervention`.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from pydantic import Field, ValidationError
from pydantic_core import ErrorDetails

from eventsae.interventions import InterventionError, InterventionSpec, build_intervention, validate_for_policy
from eventsae.protocols import SAELike
from eventsae.serve.protocol import RequestError
from eventsae.sites import Intervention

MAX_FEATURES = 4096


class ControlSpec(InterventionSpec):
    """The edit a ``set`` control message asks for: an :class:`~eventsae.interventions.InterventionSpec` of mode
    ``latent`` or ``steer`` (no seed), at most ``MAX_FEATURES`` features, and ``shadow``."""

    features: list[int] = Field(min_length=1, max_length=MAX_FEATURES)
    mode: Literal["latent", "steer"] = "latent"
    seed: None = Field(default=None, exclude=True)
    shadow: bool = False


@dataclass(frozen=True)
class ActiveIntervention:
    """One intervention state: ``id``, its spec (None: no edit), and when it was set."""

    id: int
    spec: ControlSpec | None
    set_at: float

    def describe(self) -> dict[str, Any]:
        return {"id": self.id, "spec": None if self.spec is None else self.spec.model_dump(), "set_at": self.set_at}


def error_line(e: ErrorDetails) -> str:
    """One validation error as ``field: message`` (a check of several fields names them in its message)."""
    msg = e["msg"].removeprefix("Value error, ")
    return f"{'.'.join(str(x) for x in e['loc'])}: {msg}" if e["loc"] else msg


def plain_value(v: Any) -> Any:
    """A decoded control field as the Python value it holds (numpy scalars and arrays to int/float/bool/lists)."""
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return v


class ControlState:
    """The served policy's SAEs and the current intervention (thread-safe; read by the inference worker)."""

    def __init__(self, policy: Any, saes: dict[str, SAELike], on_change=None, first_id: int = 0):
        for site, sae in saes.items():
            validate_for_policy(sae, policy, site)
        self.saes = dict(saes)
        self._lock = threading.Lock()
        self._current = ActiveIntervention(int(first_id), None, time.time())
        self._on_change = on_change

    @property
    def current(self) -> ActiveIntervention:
        with self._lock:
            return self._current

    def snapshot(self) -> tuple[ActiveIntervention, Intervention | None]:
        """The current state and a fresh intervention callable for it (None when no edit is on)."""
        cur = self.current
        return cur, self.build(cur)

    def build(self, state: ActiveIntervention) -> Intervention | None:
        """A fresh intervention callable of an intervention state (None when it is no edit)."""
        if state.spec is None:
            return None
        return build_intervention(state.spec, self.saes[state.spec.site])

    def handle(self, message: dict) -> dict[str, Any]:
        """Apply a ``set`` / ``off`` / ``status`` message; RequestError naming what is wrong (nothing changes)."""
        op = message.get("op")
        if op in ("status", "off"):
            extra = sorted(str(k) for k in message if k != "op")
            if extra:
                raise RequestError(f"bad control message: {op!r} takes no fields, got {extra}")
        if op == "status":
            return {"ok": True, "intervention_id": self.current.id, "intervention": self.current.describe()}
        if op == "off":
            return self._switch(None)
        if op != "set":
            raise RequestError(f"unknown control op {op!r}; valid: set, off, status, end_episode")
        try:
            spec = ControlSpec.model_validate({str(k): plain_value(v) for k, v in message.items() if k != "op"})
        except ValidationError as exc:
            raise RequestError("bad control message: " + "; ".join(map(error_line, exc.errors()))[:500]) from None
        if spec.site not in self.saes:
            raise RequestError(f"no SAE loaded for site {spec.site!r}; loaded: {', '.join(self.saes) or 'none'} "
                               "(start the server with --sae RUN/sae/SITE)")
        try:
            build_intervention(spec, self.saes[spec.site])
        except InterventionError as exc:
            raise RequestError(f"bad control message: {exc}") from None
        return self._switch(spec)

    def _switch(self, spec: ControlSpec | None) -> dict[str, Any]:
        with self._lock:
            self._current = ActiveIntervention(self._current.id + 1, spec, time.time())
            cur = self._current
        if self._on_change is not None:
            self._on_change(cur)
        return {"ok": True, "intervention_id": cur.id, "intervention": cur.describe()}


def send_control(uri: str, message: dict, *, api_key: str | None, timeout: float = 10.0) -> dict:
    """Send one control message to a running server and return its answer (RequestError on an error frame)."""
    from websockets.exceptions import InvalidStatus, WebSocketException
    from websockets.sync.client import connect

    from eventsae.serve.frames import pack, unpack
    from eventsae.serve.protocol import CONTROL_KEY

    headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
    try:
        with connect(uri, additional_headers=headers, compression=None, open_timeout=timeout, max_size=None) as ws:
            ws.recv(timeout=timeout)  # the metadata frame
            ws.send(pack({CONTROL_KEY: message}))
            reply = ws.recv(timeout=timeout)
    except InvalidStatus as exc:
        raise RequestError(f"{uri} refused the connection: HTTP {exc.response.status_code} "
                           f"{exc.response.body.decode(errors='replace').strip() if exc.response.body else ''}") from None
    except (WebSocketException, TimeoutError) as exc:
        raise RequestError(f"{uri}: {type(exc).__name__}: {exc}") from None
    if isinstance(reply, str):  # the server's error frame, "error: ..."
        raise RequestError(f"{uri} refused the message: {reply.removeprefix('error:').strip()}")
    return unpack(reply)


__all__ = ["ControlSpec", "ActiveIntervention", "ControlState", "plain_value", "send_control"]
