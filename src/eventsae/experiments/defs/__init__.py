"""One module per closed-loop experiment, each registering its spec (see :mod:`eventsae.experiments.registry`)."""
