"""Option values -> typed configs, with a bad value reported as the option that set it.

A stage's config (a pydantic model) checks every value; :func:`build` makes the config from the command's
options and turns its ``ValidationError`` into a click usage error (one line, exit code 2) that names the option
(``--episodes``), or the ``--config`` file where the bad value came from that file. :func:`read_config_file`
reads such a file, refusing one that does not parse the same way. Nothing here imports more than pydantic and typer,
so the commands' registration stays light.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import typer

if TYPE_CHECKING:
    from pydantic import BaseModel, ValidationError

M = TypeVar("M", bound="BaseModel")
Hint = str | Sequence[str]  # an option, or an option and its aliases


def option_name(field: str) -> str:
    """The default option of a config field: ``batch_size`` -> ``--batch-size``."""
    return "--" + field.replace("_", "-")


def read_config_file(path: Path | None, *, option: str = "--config", what: str = "config fields") -> dict[str, Any]:
    """The mapping in a YAML (``.yaml``/``.yml``) or JSON file (empty without a file, or for an empty file).

    A file that cannot be read, does not parse, or holds something other than a mapping is a usage error of
    ``option`` naming the file.
    """
    if path is None:
        return {}
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise typer.BadParameter(f"{path}: {exc.strerror or exc}", param_hint=[option]) from exc
    except UnicodeDecodeError as exc:
        raise typer.BadParameter(f"{path} is not a text file ({exc.reason})", param_hint=[option]) from exc
    data = parse_config_text(path, text, option=option)
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise typer.BadParameter(f"{path} must hold a mapping of {what}, not a {type(data).__name__}", param_hint=[option])
    return data


def parse_config_text(path: Path, text: str, *, option: str = "--config") -> Any:
    """The YAML or JSON document ``text`` of the file ``path`` (by its suffix); a usage error if it does not parse."""
    if path.suffix.lower() in (".yaml", ".yml"):
        import yaml

        try:
            return yaml.safe_load(text)
        except yaml.YAMLError as exc:
            mark, problem = getattr(exc, "problem_mark", None), getattr(exc, "problem", None)
            where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
            raise typer.BadParameter(f"{path} is not valid YAML ({where}{problem or exc})", param_hint=[option]) from exc
    try:
        return json.loads(text)
    except ValueError as exc:
        raise typer.BadParameter(f"{path} is not valid JSON ({exc})", param_hint=[option]) from exc


def _hints(hint: Hint) -> tuple[str, ...]:
    return (hint,) if isinstance(hint, str) else tuple(hint)


def _message(err: Mapping[str, Any], rest: Sequence[Any], dotted: str) -> str:
    kind = err.get("type", "")
    if kind == "extra_forbidden":
        return f"unknown field {dotted!r}"
    msg = str(err.get("msg", "invalid value"))
    if kind == "value_error" and msg.startswith("Value error, "):
        msg = msg[len("Value error, "):]
    elif "input" in err and isinstance(err["input"], (str, int, float)) and not isinstance(err["input"], bool):
        msg += f" (got {err['input']!r})"
    names = [str(x) for x in rest if not isinstance(x, int)]  # list positions: the value shown says which
    if names:
        msg = f"{'.'.join(names)}: {msg}"
    return msg


def _where(loc: tuple[Any, ...], options: Mapping[str, Hint], config_file: Path | None
           ) -> tuple[tuple[str, ...] | None, tuple[Any, ...]]:
    """The option(s) behind an error at ``loc`` and the rest of ``loc`` below that option's field.

    None for the option when the value came from ``config_file`` (or, without one, when ``loc`` is empty).
    """
    dotted = ".".join(str(x) for x in loc)
    best = None
    for key in options:
        if (dotted == key or dotted.startswith(key + ".")) and (best is None or len(key) > len(best)):
            best = key
    if best is not None:
        return _hints(options[best]), loc[len(best.split(".")):]
    below = [key for key in options if dotted and key.startswith(dotted + ".")]
    if len(below) == 1:  # an error of a section that one option set part of
        return _hints(options[below[0]]), ()
    if config_file is not None or not loc:
        return None, loc
    return (option_name(str(loc[0])),), loc[1:]


def config_error(exc: ValidationError, options: Mapping[str, Hint] | None = None, *,
                 config_file: Path | None = None, option: Hint | None = None,
                 file_option: str | None = "--config") -> typer.BadParameter:
    """The usage error for a config's ``ValidationError``.

    ``options``: dotted field -> the option(s) that set it on this command line. An error at another field names
    ``config_file`` when there is one (its values are the ones not set by options), else ``--<field>``. With
    ``option``, every field was set by that one option (e.g. a text parsed into a config), and errors name the fields.
    ``file_option``: the option that named ``config_file`` (None: the file was not named on the command line).
    """
    options = options or {}
    by_hint: dict[tuple[str, ...] | None, list[str]] = {}
    for err in exc.errors():
        loc = tuple(err.get("loc", ()))
        dotted = ".".join(str(x) for x in loc)
        hint, rest = (_hints(option), loc) if option is not None else _where(loc, options, config_file)
        if hint is None:  # from the file (or a check of the whole config): the field names itself
            msg = _message(err, () if err.get("type") == "extra_forbidden" else loc, dotted)
            if config_file is not None:
                msg, hint = f"{config_file}: {msg}", ((file_option,) if file_option else None)
        else:
            msg = _message(err, rest, dotted)
        by_hint.setdefault(hint, []).append(msg)
    if len(by_hint) == 1:
        (hint, msgs), = by_hint.items()
        return typer.BadParameter("; ".join(msgs), param_hint=list(hint) if hint else None)
    parts = []
    for hint, msgs in by_hint.items():
        head = " / ".join(hint) if hint else exc.title
        parts.extend(f"{head}: {m}" for m in msgs)
    return typer.BadParameter("; ".join(parts))


def build(cls: type[M], values: Mapping[str, Any], options: Mapping[str, Hint] | None = None, *,
          config_file: Path | None = None, option: Hint | None = None, file_option: str | None = "--config") -> M:
    """``cls(**values)``; a ``ValidationError`` becomes the usage error of :func:`config_error`."""
    from pydantic import ValidationError

    try:
        return cls(**values)
    except ValidationError as exc:
        raise config_error(exc, options, config_file=config_file, option=option, file_option=file_option) from exc


class ConfigFields:
    """A config's fields: those of a ``--config`` file, with the options given on the command line over them.

    :meth:`set` records which option set which (dotted) field, so that :meth:`build` names the option, or the file,
    behind a bad value.
    """

    def __init__(self, config_file: Path | None = None, *, what: str = "config fields"):
        self.config_file = config_file
        self.data: dict[str, Any] = read_config_file(config_file, what=what)
        self.options: dict[str, Hint] = {}

    def set(self, dotted: str, value: Any, option: Hint | None = None) -> None:
        """Set field ``dotted`` (``a.b`` for field b of section a) from ``option`` (default ``--a-b``...); None: not
        given, the file's value or the default stays."""
        if value is None:
            return
        *head, last = dotted.split(".")
        d = self.data
        for k in head:
            if not isinstance(d.get(k), dict):
                d[k] = {}
            d = d[k]
        d[last] = value
        self.options[dotted] = option or option_name(last)

    def build(self, cls: type[M]) -> M:
        return build(cls, self.data, self.options, config_file=self.config_file)


def choice(value: str, valid: Iterable[str], option: Hint) -> str:
    """``value`` if it is one of ``valid``, else a usage error of ``option`` listing them."""
    valid = list(valid)
    if value not in valid:
        raise typer.BadParameter(f"{value!r} is not one of {', '.join(valid)}", param_hint=list(_hints(option)))
    return value


def check_device(device: str | None) -> None:
    """A usage error naming --device for a device torch cannot use here (cuda without a GPU, a bad name)."""
    from eventsae.devices import resolve_device

    try:
        resolve_device(device)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint=["--device"]) from exc


__all__ = ["option_name", "read_config_file", "parse_config_text", "config_error", "build", "ConfigFields", "choice",
           "check_device"]

