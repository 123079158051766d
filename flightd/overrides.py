"""``KEY=VALUE`` command-line overrides: the one parser for flightd's and forestsim's CLIs.

A key is a dotted path (``vehicle.max_speed_m_s``); a value is YAML (``0.5``, ``true``,
``null``, ``[1, 2]``), and text that is not valid YAML stays a string. Errors name the
item and, where a key is unknown, list the known ones.
"""

from __future__ import annotations

import copy
import dataclasses
import re
import types
import typing
from collections.abc import Iterable, Mapping
from typing import Any

import yaml


class OverrideError(ValueError):
    """A malformed or unknown override; ``str()`` is the user-facing line."""


def split(item: str, *, flag: str = "--set") -> tuple[str, str]:
    """``"a.b=1"`` → ``("a.b", "1")``; a missing ``=`` or an empty key part is an error."""
    key, sep, raw = item.partition("=")
    key = key.strip()
    if not sep or not key or not all(key.split(".")):
        raise OverrideError(f"{flag} {item!r}: expected KEY=VALUE, e.g. a.b=1")
    return key, raw


# YAML 1.1 (PyYAML) reads 1e-4 as text: it wants a dot in the mantissa. YAML 1.2 and
# every other tool read it as a number, so a user's ``lr=1e-4`` means one
_EXPONENT_FLOAT = re.compile(r"[-+]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)[eE][-+]?[0-9]+")


def parse_value(raw: str) -> Any:
    """The YAML value of ``raw`` (``1e-4`` a float, as in YAML 1.2); text that is not valid
    YAML is kept as a string."""
    try:
        value = yaml.safe_load(raw)
    except yaml.YAMLError:
        return raw
    if isinstance(value, str) and _EXPONENT_FLOAT.fullmatch(raw.strip()):
        return float(value)
    return value


def parse(items: Iterable[str] | None, *, flag: str = "--set") -> dict[str, str]:
    """``["a.b=1", ...]`` → ``{"a.b": "1"}`` (raw YAML text; a later item wins)."""
    out: dict[str, str] = {}
    for item in items or ():
        key, raw = split(item, flag=flag)
        out[key] = raw
    return out


def apply_to_dict(data: Mapping[str, Any], items: Iterable[str] | None, *,
                  flag: str = "--set") -> dict[str, Any]:
    """A deep copy of ``data`` with each override set at its dotted path (YAML-typed);
    missing intermediate mappings are created. The caller validates the result."""
    out = copy.deepcopy(dict(data))
    for key, raw in parse(items, flag=flag).items():
        node = out
        parts = key.split(".")
        for p in parts[:-1]:
            child = node.get(p)
            if child is None:
                child = node[p] = {}
            elif not isinstance(child, dict):
                raise OverrideError(f"{flag} {key}: {p!r} is not a section")
            node = child
        node[parts[-1]] = parse_value(raw)
    return out


def apply_to_dataclass(obj: Any, items: Iterable[str] | None, *, flag: str = "--set",
                       what: str = "parameter",
                       nested: Iterable[str] = ()) -> Any:
    """``obj`` (a dataclass instance) with fields replaced by the overrides.

    ``nested`` names fields that hold a plain mapping (e.g. a training run's ``world``):
    dotted keys below them are set inside that mapping. An unknown field is an error that
    lists the known ones; the dataclass's own checks run on the result.
    """
    names = [f.name for f in dataclasses.fields(obj)]
    try:
        hints = typing.get_type_hints(type(obj))
    except Exception:  # unresolvable annotations: the dataclass's own checks still run
        hints = {}
    changes: dict[str, Any] = {}
    for key, raw in parse(items, flag=flag).items():
        head, _, rest = key.partition(".")
        if head not in names:
            raise OverrideError(f"{flag} {key}: unknown {what}; known: {', '.join(names)}")
        if rest:
            if head not in nested:
                raise OverrideError(f"{flag} {key}: {head!r} takes no dotted keys")
            base = changes.get(head, getattr(obj, head)) or {}
            changes[head] = apply_to_dict(base, [f"{rest}={raw}"], flag=flag)
        else:
            changes[head] = _typed(parse_value(raw), hints.get(head), f"{flag} {key}")
    try:
        return dataclasses.replace(obj, **changes)
    except (TypeError, ValueError) as e:
        raise OverrideError(f"{flag}: {e}") from None


_SCALARS = {bool: (bool,), int: (int,), float: (int, float), str: (str,)}


def _typed(value: Any, hint: Any, where: str) -> Any:
    """``value`` checked against a field's scalar type (``int | None`` and the like);
    containers and other types are left to the dataclass's own checks."""
    options = (typing.get_args(hint) if isinstance(hint, types.UnionType)
               or typing.get_origin(hint) is typing.Union else (hint,))
    scalars = [o for o in options if o in _SCALARS]
    if not scalars or len(scalars) < len([o for o in options if o is not type(None)]):
        return value
    if value is None and type(None) in options:
        return value
    for o in scalars:
        if isinstance(value, _SCALARS[o]) and not (o is not bool and isinstance(value, bool)):
            return float(value) if o is float else value
    names = " or ".join(o.__name__ for o in options if o is not type(None))
    raise OverrideError(f"{where}: expected {names}, got {value!r}")


__all__ = ["OverrideError", "apply_to_dataclass", "apply_to_dict", "parse", "parse_value",
           "split"]
