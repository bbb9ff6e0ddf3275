"""Per-step failure monitors on a site's SAE codes (:mod:`eventsae.monitor.probe`: the probes and the conformal
threshold; :mod:`eventsae.monitor.stage`: ``eventsae monitor train``); served by ``eventsae serve --monitor``
(:mod:`eventsae.serve.monitor`)."""
