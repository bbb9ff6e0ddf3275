"""``eventsae serve``: the real-robot path, an openpi-compatible policy server (paper App. E).

* :mod:`~eventsae.serve.frames`: the msgpack-numpy wire format, read defensively;
* :mod:`~eventsae.serve.protocol`: metadata, observation keys and their checks;
* :mod:`~eventsae.serve.control`: live interventions (control messages, intervention ids);
* :mod:`~eventsae.serve.governor`: the safety governor (edit bound rho_max, action limits, fail-closed);
* :mod:`~eventsae.serve.engine`: batched forwards on a worker thread;
* :mod:`~eventsae.serve.steplog`: per-step logs in the rollout format;
* :mod:`~eventsae.serve.server`: the websocket server, its security checks and :func:`start_server`.

See docs/serve.md.
"""

from eventsae.serve.config import DEFAULT_RHO_MAX, GovernorConfig, ServeConfig
from eventsae.serve.server import BackgroundServer, PolicyServer, ServeError, serve_forever, start_server

__all__ = ["DEFAULT_RHO_MAX", "GovernorConfig", "ServeConfig", "BackgroundServer", "PolicyServer", "ServeError",
           "serve_forever", "start_server"]
