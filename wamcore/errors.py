"""The base of wamcore's expected errors, and messages that name the file and the field.

An expected error is bad input: a config, spec, dataset, checkpoint or argument that is
wrong, named in the message with what was expected. ``wamcore`` prints it as one
``error: ...`` line and exits with status 2. Any other exception is a bug and keeps its
traceback. Every library error class derives from :class:`WamcoreError` (and from the
builtin it always was, so existing ``except ValueError`` code still catches it).
"""

from __future__ import annotations

import types
import typing
from typing import Any

#: the exit status of a command refused for bad input (argparse uses 2 as well)
EXIT_BAD_INPUT = 2


class WamcoreError(Exception):
    """Bad input, named in the message; the CLI prints ``error: <message>`` and exits 2."""


class ConfigError(WamcoreError, ValueError):
    """A config or spec file that cannot be read or validated; the message names the file and field."""


class UsageError(WamcoreError):
    """A command-line argument, or a file it names, that the command cannot use."""


class CheckpointError(WamcoreError, ValueError):
    """A checkpoint that cannot be read or does not fit the model; names the file and key.
    Defined here (re-exported by :mod:`wamcore.train.checkpoint`) so that the policy layer can
    raise it without importing training."""


def _model_in(annotation: Any) -> Any:
    """The pydantic model class inside ``annotation`` (``X | None``, ``tuple[X, ...]``, ``dict[str, X]``)."""
    from pydantic import BaseModel

    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    origin = typing.get_origin(annotation)
    if origin is None:
        return None
    args = typing.get_args(annotation)
    if origin is dict:
        args = args[1:]
    if origin is typing.Union or origin is types.UnionType or origin in (tuple, list, dict, typing.Annotated):
        for a in args:
            found = _model_in(a)
            if found is not None:
                return found
    return None


def _model_at(model: Any, loc: tuple) -> Any:
    """The model class that holds the last part of ``loc``, or None where the path leaves the models."""
    for part in loc:
        if model is None:
            return None
        if isinstance(part, int):
            continue  # an index into a tuple/list of models: the element model is already resolved
        field = model.model_fields.get(part) if isinstance(part, str) else None
        if field is None:
            return None
        model = _model_in(field.annotation)
    return model


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def format_validation_error(exc: Any, model: Any = None) -> str:
    """One line per error, ``  dotted.path: what is wrong``.

    An unknown key lists the keys the section knows when ``model`` (the validated class) is given.
    """
    lines = []
    for err in exc.errors():
        loc = tuple(err["loc"])
        where = ".".join(str(p) for p in loc) or "(top level)"
        if err["type"] == "extra_forbidden":
            owner = _model_at(model, loc[:-1]) if model is not None else None
            known = f" (known: {', '.join(owner.model_fields)})" if owner is not None else ""
            lines.append(f"  {where}: unknown key{known}")
        elif err["type"] == "missing":
            lines.append(f"  {where}: required key missing")
        else:
            got = err.get("input")
            shown = f" (got {_short(got)})" if not isinstance(got, (dict, list, tuple)) and loc else ""
            lines.append(f"  {where}: {err['msg']}{shown}")
    return "\n".join(lines)


def invalid_message(source: str, what: str, exc: Any, model: Any = None) -> str:
    """``SOURCE: invalid WHAT:`` and one indented ``path: problem`` line per error."""
    return f"{source}: invalid {what}:\n{format_validation_error(exc, model)}"


def describe_parse_error(exc: Exception) -> str:
    """``line L, column C: problem`` for a YAML or JSON parse error (the location is 1-based)."""
    import json

    import yaml

    if isinstance(exc, json.JSONDecodeError):
        return f"line {exc.lineno}, column {exc.colno}: {exc.msg}"
    if isinstance(exc, yaml.MarkedYAMLError) and exc.problem_mark is not None:
        mark = exc.problem_mark
        context = f" ({exc.context})" if exc.context else ""
        return f"line {mark.line + 1}, column {mark.column + 1}: {exc.problem}{context}"
    return str(exc)


__all__ = ["EXIT_BAD_INPUT", "CheckpointError", "ConfigError", "UsageError", "WamcoreError", "describe_parse_error",
           "format_validation_error",
           "invalid_message"]
