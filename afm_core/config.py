"""Layered configuration: defaults -> TOML file -> ``--set name=value`` overrides.

One function, :func:`layered`, builds any pydantic model that way, so every command
reads its parameters alike. A tuple field takes either the whole value
(``--set K=1,39.7,294``) or one element by its 1-based index (``--set K2=39.7``), the
way the paper writes K_2.

What a user gets wrong (a file that is not there, a value no command takes) is a
:class:`UserError`: its message says, on one line, what is wrong and what to do, and
``afm`` prints it and exits 2 (services/cli.py). :func:`input_file`,
:func:`output_folder` and :func:`output_file` check the paths a command is given before
it does any work.
"""

from __future__ import annotations

import json
import os
import re
import tomllib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

M = TypeVar("M", bound=BaseModel)

_INDEXED = re.compile(r"^(?P<name>[A-Za-z_][A-Za-z_]*?)_?(?P<index>[1-9])$")


class UserError(ValueError):
    """A mistake in what a user gave a command (a flag's value, a file): the message, one
    line, says what is wrong and what to do. ``afm`` prints it and exits 2."""


class ConfigError(UserError):
    """A configuration file or override that cannot be applied; the message says why."""


def input_file(path: str | os.PathLike[str], what: str, suffix: str = "") -> Path:
    """``path`` as a Path if it names a file this process can read, else UserError.

    ``what`` names the file with its article ("an MCAP recording"); a folder given
    instead is answered with the ``suffix`` files it holds, the likely meaning."""
    p = Path(path)
    if p.is_dir():
        found = sorted(p.glob(f"*{suffix}")) if suffix else []
        if len(found) == 1:
            raise UserError(f"{path} is a folder, not {what}; name the file in it: {found[0]}")
        if found:
            raise UserError(
                f"{path} is a folder, not {what}; name one of its {len(found)} {suffix} "
                f"files, e.g. {found[0]}"
            )
        raise UserError(f"{path} is a folder, not {what}")
    if not p.exists():
        raise UserError(f"{path}: no such file; give the path of {what}")
    if not os.access(p, os.R_OK):
        raise UserError(f"{path}: not readable by this user (permission denied)")
    return p


def output_folder(path: str | os.PathLike[str]) -> Path:
    """``path`` as a Path if a command may write its files there (a folder, made later
    if missing), else UserError: checked before the work, so a mistake leaves nothing."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise UserError(f"{path} is a file; give a folder for the output (made if missing)")
    return p


def output_file(path: str | os.PathLike[str], flag: str) -> Path:
    """``path`` as a Path if a command may write its file there, else UserError:
    checked before the work, not found out after it."""
    p = Path(path)
    if p.is_dir():
        raise UserError(f"{flag} {path} is a folder; give a file name, e.g. {p / 'out.json'}")
    if not p.parent.is_dir():
        raise UserError(f"{flag} {path}: there is no folder {p.parent} to write it in")
    return p


def describe(exc: ValidationError) -> str:
    """A pydantic error on one line: ``field: why (got value)`` for each."""
    parts = []
    for e in exc.errors():
        where = ".".join(str(x) for x in e["loc"])
        msg = e["msg"].removeprefix("Value error, ")
        got = repr(e["input"])
        got = got if len(got) <= 60 else got[:57] + "..."
        parts.append(f"{where}: {msg} (got {got})" if where else msg)
    return "; ".join(parts)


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
        raise ConfigError(describe(exc)) from None
