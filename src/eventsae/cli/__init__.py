"""The ``eventsae`` command: one sub-command per pipeline stage.

Each stage module exposes ``register(app)``, which adds its commands; heavy imports
happen inside the command functions so that ``eventsae --help`` stays fast.
"""

from __future__ import annotations

import importlib
import logging
import sys
from typing import TYPE_CHECKING, cast

import typer

if TYPE_CHECKING:
    from typer._click.exceptions import UsageError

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
    "eventsae.cli.rank",
    "eventsae.cli.evaluate",
    "eventsae.cli.study",
    "eventsae.cli.serve",
    "eventsae.cli.monitor",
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
    from eventsae.serve.server import ServeError
    from eventsae.sites import SiteError

    return (RunDirError, SiteError, PolicyError, InterventionError, SAEConfigError, SAEDataError, SAEFormatError,
            ExperimentError, ServeError)


def describe_error(exc: BaseException) -> tuple[str, int] | None:
    """One line naming what was wrong, and the exit code (2: a bad option value, 1: anything else the user can
    fix); None for an error that is a bug (the traceback then shows)."""
    import sqlite3

    from pydantic import ValidationError

    if isinstance(exc, ValidationError):
        parts = []
        for e in exc.errors():
            where = ".".join(str(x) for x in e.get("loc", ())) or exc.title
            parts.append(f"{where}: {e.get('msg', 'invalid')}")
        return f"invalid value ({exc.title}): " + "; ".join(parts), 2
    if isinstance(exc, _user_errors()):
        return str(exc), 1
    if isinstance(exc, OSError):
        what = exc.strerror or str(exc)
        where = exc.filename or ""
        return (f"{what}: {where}" if where else what), 1
    if isinstance(exc, sqlite3.Error):
        return f"trial database: {exc}", 1
    try:
        import pyarrow as pa
    except ImportError:  # pragma: no cover - pyarrow is a dependency
        pa = None
    if pa is not None and isinstance(exc, pa.ArrowException):
        return f"table file unreadable ({type(exc).__name__}): {exc}", 1
    if isinstance(exc, ValueError):
        return str(exc), 1
    return None


INTERRUPTED = ("interrupted: what was written so far is kept, and no stage was marked complete; run the same command "
               "again to resume")


def run(argv: list[str] | None = None) -> int:
    """Run the command line ``argv`` (default: ``sys.argv[1:]``) and return its exit code.

    Usage errors and errors of the user's input print one line, ``error: ...``, to stderr; ``--verbose`` shows
    the traceback instead. An error that is a bug raises.
    """
    # typer carries its own copy of click; its exception classes are reached through the public ones
    usage_error = cast("type[UsageError]", next(c for c in typer.BadParameter.__mro__ if c.__name__ == "UsageError"))
    _register_all()
    verbose = any(a in ("--verbose", "-v") for a in (argv if argv is not None else sys.argv[1:]))
    try:
        rv = app(args=argv, prog_name="eventsae", standalone_mode=False)
    except usage_error as exc:
        ctx = getattr(exc, "ctx", None)
        if type(exc).__name__ == "NoArgsIsHelpError":  # `eventsae` or a group alone: typer printed its help
            return 0
        hint = f" (see `{ctx.command_path} --help`)" if ctx else ""
        typer.echo(f"error: {' '.join(exc.format_message().split())}{hint}", err=True)
        return 2
    except typer.Abort:
        typer.echo("aborted", err=True)
        return 130
    except KeyboardInterrupt:
        typer.echo(INTERRUPTED, err=True)
        return 130
    except Exception as exc:
        described = describe_error(exc)
        if described is None or verbose:
            raise  # a bug, or --verbose: the full traceback
        message, code = described
        typer.echo(f"error: {' '.join(message.split())}", err=True)
        return code
    if rv == 130:  # typer turns Ctrl-C (KeyboardInterrupt) into exit code 130 before the handlers above see it
        typer.echo(INTERRUPTED, err=True)
    return rv if isinstance(rv, int) else 0


def main() -> None:
    raise SystemExit(run())


if __name__ == "__main__":
    main()
