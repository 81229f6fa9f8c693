"""Command-line overrides, ``--set a.b=c``, as LeRobot and Hydra users write them.

An override is a dotted path into a config mapping and a YAML value (``3e-4``, ``6``, ``true``,
``[jsonl, tensorboard]``). Paths are checked against the pydantic model the mapping is
validated by, before anything runs: an unknown key is refused with the nearest known key
suggested. Values are typed and validated by the same model when the merged mapping is
validated, so ``--set stage2.steps=abc`` fails exactly as ``steps: abc`` in the file would.
"""

from __future__ import annotations

import copy
import difflib
import re
from typing import Any

from wamcore.errors import UsageError

#: YAML 1.1 (PyYAML) reads ``3e-4`` as a string; a float is what a user means by it
_FLOAT = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+$")


class OverrideError(UsageError):
    """A ``--set`` item that is malformed or names no field of the config."""


def parse_value(text: str) -> Any:
    import yaml

    if _FLOAT.match(text.strip()):
        return float(text)
    try:
        return yaml.safe_load(text) if text.strip() else ""
    except yaml.YAMLError:
        return text  # not YAML: the literal string, for the model to judge


def parse_overrides(items: list[str] | None) -> list[tuple[str, Any]]:
    """``["a.b=c", ...]`` -> ``[("a.b", parsed c), ...]``; a malformed item is an OverrideError."""
    out = []
    for item in items or []:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key or any(not part for part in key.split(".")):
            raise OverrideError(f"--set {item!r}: expected KEY=VALUE with a dotted key, e.g. stage2.steps=100")
        out.append((key, parse_value(value)))
    return out


def _submodel(annotation: Any) -> Any:
    from wamcore.errors import _model_in

    return _model_in(annotation)


def _container(annotation: Any) -> str | None:
    """'dict' / 'list' when the field (or the model inside it) is a mapping or a sequence of models."""
    import typing

    for a in (annotation, *typing.get_args(annotation)):
        origin = typing.get_origin(a)
        if origin is dict:
            return "dict"
        if origin in (tuple, list):
            return "list"
    return None


def known_paths(model: Any, prefix: str = "") -> list[str]:
    """Every dotted field path of ``model`` (sections and leaves)."""
    out = []
    for name, field in model.model_fields.items():
        path = f"{prefix}{name}"
        out.append(path)
        sub = _submodel(field.annotation)
        if sub is not None and _container(field.annotation) is None:
            out += known_paths(sub, path + ".")
    return out


def nearest(unknown: str, prefix: str, model: Any) -> list[str]:
    """The known paths most like ``prefix + unknown``: a close sibling first (``stepz`` ->
    ``steps``), else the deeper fields whose names start with it (``lr`` -> ``optim.lr_backbone``,
    ``optim.lr_expert``, ...), else the one whose name resembles it most."""
    close = difflib.get_close_matches(unknown, list(model.model_fields), n=1, cutoff=0.6)
    if close:
        return [prefix + close[0]]
    paths = known_paths(model)
    starts = [p for p in paths if p.rsplit(".", 1)[-1].startswith(unknown)]
    if starts:
        return [prefix + p for p in starts[:6]]
    best, score = None, 0.0
    for path in paths:
        s = difflib.SequenceMatcher(None, unknown, path.rsplit(".", 1)[-1]).ratio() - 0.01 * path.count(".")
        if s > score:
            best, score = path, s
    return [prefix + best] if best is not None and score >= 0.5 else []


def check_path(key: str, model: Any, namespace: str = "") -> None:
    """Refuse ``key`` unless it names a field of ``model``; keys below a mapping or a
    free-form field are left to validation."""
    parts = key.split(".")
    current, done = model, ""
    for i, part in enumerate(parts):
        if current is None:
            return  # below a free-form value (a dict of anything): the model validates it
        field = current.model_fields.get(part)
        if field is None:
            hints = [namespace + h for h in nearest(part, done, current)]
            known = f"did you mean {' or '.join(hints)}?" if hints else f"known: {', '.join(current.model_fields)}"
            raise OverrideError(f"--set {namespace}{key}: unknown key {namespace}{done}{part} ({known})")
        done += part + "."
        kind = _container(field.annotation)
        sub = _submodel(field.annotation)
        if kind == "dict":
            if i + 1 < len(parts) and sub is not None:  # dict[str, Model]: skip the mapping's key
                rest = ".".join(parts[i + 2:])
                if rest:
                    check_path(rest, sub, f"{namespace}{done}{parts[i + 1]}.")
            return
        if kind == "list" and sub is not None and i + 1 < len(parts):
            if not parts[i + 1].isdigit():
                raise OverrideError(f"--set {namespace}{key}: {namespace}{done[:-1]} is a list; "
                                    f"index it, e.g. {namespace}{done}0.{parts[i + 1]}")
            rest = ".".join(parts[i + 2:])
            if rest:
                check_path(rest, sub, f"{namespace}{done}{parts[i + 1]}.")
            return
        current = sub


def set_path(data: dict, key: str, value: Any) -> dict:
    """A copy of ``data`` with ``key`` set (sections created as needed, list items by index)."""
    data = copy.deepcopy(data)
    node: Any = data
    parts = key.split(".")
    for j, part in enumerate(parts[:-1]):
        if isinstance(node, list):
            idx = int(part)
            if not 0 <= idx < len(node):
                raise OverrideError(f"--set {key}: index {idx} is out of range (the list has {len(node)} items)")
            node = node[idx]
            continue
        nxt = node.get(part)
        if nxt is None:
            nxt = node[part] = {}
        elif isinstance(nxt, tuple):
            nxt = node[part] = list(nxt)
        elif not isinstance(nxt, (dict, list)):
            raise OverrideError(f"--set {key}: {'.'.join(parts[:j + 1])} is a value ({nxt!r}), not a section")
        node = nxt
    last = parts[-1]
    if isinstance(node, list):
        idx = int(last) if last.isdigit() else -1
        if not 0 <= idx < len(node):
            raise OverrideError(f"--set {key}: expected an index below {len(node)}, got {last!r}")
        node[idx] = value
    else:
        node[last] = value
    return data


def apply_overrides(data: dict, overrides: list[tuple[str, Any]], model: Any, namespace: str = "") -> dict:
    """``data`` with every override applied, each key checked against ``model`` first."""
    for key, value in overrides:
        check_path(key, model, namespace)
        data = set_path(data, key, value)
    return data


def validate(model: Any, data: dict, overrides: list[tuple[str, Any]], source: str) -> Any:
    """``model.model_validate(data)``; an error caused by an override is one line naming it."""
    from pydantic import ValidationError

    from wamcore.errors import ConfigError, invalid_message

    try:
        return model.model_validate(data)
    except ValidationError as exc:
        keys = [k for k, _ in overrides]
        lines = []
        for err in exc.errors():
            where = ".".join(str(p) for p in err["loc"])
            owner = next((k for k in keys if where == k or where.startswith(k + ".") or k.startswith(where + ".")
                          or not where), None)
            if owner is not None:
                value = dict(overrides)[owner]
                lines.append(f"--set {owner}={value!r}: {where or 'config'}: {err['msg']}")
        if lines:
            raise OverrideError("; ".join(lines)) from exc
        raise ConfigError(invalid_message(source, "config", exc, model)) from exc


def add_set_arg(p) -> None:
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field, repeatable (e.g. --set stage2.steps=100 "
                        "--set policy.expert.layers=6); checked and typed by the config's own model")


__all__ = ["OverrideError", "add_set_arg", "apply_overrides", "check_path", "known_paths", "nearest",
           "parse_overrides", "parse_value", "set_path", "validate"]
