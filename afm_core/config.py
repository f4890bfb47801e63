"""Layered configuration: defaults -> TOML file -> ``--set name=value`` overrides.

One function, :func:`layered`, builds any pydantic model that way, so every command
reads its parameters alike. A tuple field takes either the whole value
(``--set K=1,39.7,294``) or one element by its 1-based index (``--set K2=39.7``), the
way the paper writes K_2.
"""

from __future__ import annotations

import json
import re
import tomllib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

M = TypeVar("M", bound=BaseModel)

_INDEXED = re.compile(r"^(?P<name>[A-Za-z_][A-Za-z_]*?)_?(?P<index>[1-9])$")


class ConfigError(ValueError):
    """A configuration file or override that cannot be applied; the message says why."""


def read_toml(path: str | Path, table: str | None = None) -> dict[str, Any]:
    """Read a TOML file; with ``table``, the values of that table if it exists."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    if table is not None and isinstance(data.get(table), dict):
        return dict(data[table])
    return data


def _parse_value(text: str) -> Any:
    """A scalar or comma list written on a command line: JSON where it parses, else text."""
    if "," in text and not text.strip().startswith("["):
        return [_parse_value(part) for part in text.split(",")]
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        lowered = text.strip().lower()
        if lowered in ("true", "false"):
            return lowered == "true"
        return text.strip()


def parse_sets(model: type[BaseModel], base: Mapping[str, Any], sets: Iterable[str]) -> dict:
    """Apply ``name=value`` strings to ``base`` (a dict of field values) and return it."""
    out = dict(base)
    fields = model.model_fields
    for item in sets:
        name, sep, raw = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise ConfigError(f"--set expects name=value, got {item!r}")
        value = _parse_value(raw)
        if name in fields:
            out[name] = value
            continue
        m = _INDEXED.match(name)
        if m and m["name"] in fields:
            field, index = m["name"], int(m["index"]) - 1
            current = out.get(field)
            if current is None:
                current = getattr(model(**{k: v for k, v in out.items() if k in fields}), field)
            if current is None or not isinstance(current, (list, tuple)):
                raise ConfigError(f"{field} is not a list; set it whole with {field}=...")
            if index >= len(current):
                raise ConfigError(f"{name}: {field} has only {len(current)} elements")
            items = list(current)
            items[index] = value
            out[field] = items
            continue
        known = ", ".join(sorted(fields))
        raise ConfigError(f"unknown parameter {name!r}; known: {known}")
    return out


def layered(
    model: type[M],
    base: M | None = None,
    config: str | Path | None = None,
    sets: Iterable[str] = (),
    table: str | None = None,
) -> M:
    """Build ``model`` from ``base`` (or its defaults), then a TOML file, then overrides."""
    values: dict[str, Any] = base.model_dump(exclude_unset=False) if base is not None else {}
    if config is not None:
        values.update(read_toml(config, table))
    values = parse_sets(model, values, sets)
    try:
        return model.model_validate(values)
    except ValidationError as exc:
        raise ConfigError(str(exc)) from None
