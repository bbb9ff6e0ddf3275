"""``python -m eventsae.cli``."""

from eventsae.cli import main

main()
