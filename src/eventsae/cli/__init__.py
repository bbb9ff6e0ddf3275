"""The ``eventsae`` command: one sub-command per pipeline stage.

Each stage module exposes ``register(app)``, which adds its commands; heavy imports
happen inside the command functions so that ``eventsae --help`` stays fast.
"""

from __future__ import annotations

import importlib
import logging

import typer

app = typer.Typer(
    name="eventsae",
    help="Event-grounded sparse-autoencoder interpretability for vision-language-action policies.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

# Stage modules, in pipeline order. Each defines register(app: typer.Typer).
COMMAND_MODULES = [
    "eventsae.cli.expert_demos",
    "eventsae.cli.policies",
    "eventsae.cli.record",
    "eventsae.cli.sae",
    "eventsae.cli.events",
    "eventsae.cli.evaluate",
    "eventsae.cli.study",
]


@app.callback()
def _main(verbose: bool = typer.Option(False, "--verbose", "-v", help="Debug logging.")) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")


def _register_all() -> None:
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(app)


def _user_errors() -> tuple[type[BaseException], ...]:
    """Errors that name bad input (what and where): printed as one line, without a traceback."""
    from eventsae.experiments.registry import ExperimentError
    from eventsae.interventions import InterventionError
    from eventsae.policies.base import PolicyError
    from eventsae.rundir import RunDirError
    from eventsae.sae.config import SAEConfigError
    from eventsae.sae.data import SAEDataError
    from eventsae.sae.files import SAEFormatError
    from eventsae.sites import SiteError

    return (RunDirError, SiteError, PolicyError, InterventionError, SAEConfigError, SAEDataError, SAEFormatError,
            ExperimentError)


def main() -> None:
    _register_all()
    try:
        app()
    except Exception as exc:
        if not isinstance(exc, _user_errors()) or logging.getLogger().isEnabledFor(logging.DEBUG):
            raise  # a bug, or --verbose: the full traceback
        typer.echo(f"error: {exc}", err=True)
        raise SystemExit(1) from None


if __name__ == "__main__":
    main()
