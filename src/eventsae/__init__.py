"""eventsae: event-grounded sparse-autoencoder interpretability for VLA robot policies."""

__version__ = "0.1.0"
