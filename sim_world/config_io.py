"""Dataclass configs: load from YAML, override from the command line, dump back.

Every config of the project (the world's :class:`~sim_world.config.WarehouseConfig`, the learning
configs of ``policies/``) is a (possibly nested) ``@dataclass`` with a docstring under each
field. It lives in the lowest layer so that every layer loads configs the same way.

This module holds the one generic way to build such a config from a mapping (unknown keys are
errors, nested dataclasses recurse, tuples stay tuples) and to apply ``key.sub=value``
overrides, whose values are parsed against the field's type (``epochs=3``, ``loss.tau=0.2``,
``lr=1e-3``, ``terms.proto=false``, ``comm=off`` for a string field); a value of the wrong type
is refused with a message naming the field.
"""

from __future__ import annotations

import copy
import dataclasses
import typing
from dataclasses import fields, is_dataclass
from pathlib import Path
from typing import Any, TypeVar

import yaml

T = TypeVar("T")


def config_from_dict(cls: type[T], data: dict[str, Any] | None) -> T:
    """Build dataclass ``cls`` from a nested mapping; missing keys keep their defaults."""
    data = data or {}
    if not isinstance(data, dict):
        raise ValueError(f"{cls.__name__}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    known = {f.name for f in fields(cls)}
    unknown = set(data) - known
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown keys {sorted(unknown)}; known: {sorted(known)}")
    kwargs = {}
    for name, value in data.items():
        hint = hints[name]
        if isinstance(value, _Override):
            parsed = yaml.safe_load(value)
            # A string field keeps the text unless YAML read a string from it (quotes removed).
            value = str(value) if hint is str and not isinstance(parsed, str) else parsed
        if is_dataclass(hint):
            kwargs[name] = config_from_dict(hint, value)
        elif typing.get_origin(hint) is tuple and isinstance(value, list):
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = _coerce(f"{cls.__name__}.{name}", hint, value)
    return cls(**kwargs)


class _Override(str):
    """A command-line override's raw text: parsed as YAML unless the field is a string, so that
    ``comm=off`` stays "off" (YAML 1.1 reads it as false) and ``lr=1e-3`` becomes a float."""


def _coerce(where: str, hint, value):
    """``value`` as the field's scalar type, or a one-line ValueError saying what is wrong."""
    if hint is float and isinstance(value, (int, str)) and not isinstance(value, bool):
        try:
            return float(value)
        except ValueError:
            raise ValueError(f"{where}: expected a number, got {value!r}") from None
    if hint is int and isinstance(value, float) and value.is_integer():
        return int(value)
    expected = {float: (int, float), int: (int,), bool: (bool,), str: (str,)}.get(hint)
    if expected and (
        not isinstance(value, expected) or (hint is not bool and isinstance(value, bool))
    ):
        hint_name = hint.__name__
        quote = " (quote it in YAML)" if hint is str else ""
        raise ValueError(f"{where}: expected {hint_name}, got {value!r}{quote}")
    return value


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Plain nested dict (tuples become lists) that :func:`config_from_dict` reads back."""

    def plain(v):
        if isinstance(v, (tuple, list)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    return plain(dataclasses.asdict(cfg))


def read_yaml_mapping(path: str | Path, what: str, error: type[Exception] = ValueError) -> dict:
    """The mapping in the YAML file at ``path`` (an empty file: ``{}``); a file that is missing,
    unreadable, not YAML or not a mapping is one line, ``<what> <path>: <why>``, as ``error``."""
    try:
        with open(path) as f:
            loaded = yaml.safe_load(f)
    except OSError as err:
        raise error(f"{what} {path}: {err.strerror}") from None
    except yaml.YAMLError as err:
        raise error(f"{what} {path}: not valid YAML ({' '.join(str(err).split())})") from None
    if loaded is None:
        return {}
    if not isinstance(loaded, dict):
        raise error(f"{what} {path}: expected a mapping of fields")
    return loaded


def load_config(
    cls: type[T],
    path: str | Path | None = None,
    overrides: list[str] = (),
    base: dict[str, Any] | None = None,
) -> T:
    """Defaults <- ``base`` <- YAML file at ``path`` (if any) <- ``key.sub=value`` overrides.

    A missing file or YAML that is not a mapping is a one-line ValueError.
    """
    data: dict[str, Any] = copy.deepcopy(base) if base else {}
    if path is not None:
        _merge(data, read_yaml_mapping(path, "config file"))
    for item in overrides:
        apply_override(data, item)
    return config_from_dict(cls, data)


def _merge(into: dict[str, Any], other: dict[str, Any]) -> None:
    """Recursive dict update: nested mappings merge, other values replace."""
    for key, value in other.items():
        if isinstance(value, dict) and isinstance(into.get(key), dict):
            _merge(into[key], value)
        else:
            into[key] = value


def apply_override(data: dict[str, Any], item: str) -> None:
    """Set ``data[a][b] = value`` from ``"a.b=value"`` (value parsed as YAML)."""
    if "=" not in item:
        raise ValueError(f"override {item!r} is not of the form key.sub=value")
    key, raw = item.split("=", 1)
    parts = key.strip().split(".")
    node = data
    for part in parts[:-1]:
        node = node.setdefault(part, {})
    node[parts[-1]] = _Override(raw)  # parsed against the field's type in config_from_dict


def save_config(cfg: Any, path: str | Path) -> None:
    with open(path, "w") as f:
        yaml.safe_dump(config_to_dict(cfg), f, sort_keys=False)
