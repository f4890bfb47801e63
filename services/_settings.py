"""A service's settings written once, in its pydantic model: the flags, their help, a
settings file and environment overrides all follow from the model's fields.

    p = argparse.ArgumentParser(...)
    add_settings(p, RecorderSettings, "recorder", flags={"names": "--keys"})
    args = p.parse_args(argv)
    settings = settings_of(args, RecorderSettings, "recorder")

Every field is a flag ``--field-name`` (a nested model's fields ``--model-field``) whose
help is the field's description and its default; a bool is ``--x/--no-x``, a Literal has
its choices, a list takes one or more values. Fields of other shapes (dicts) are set in
the file only. Where a value comes from, lowest first:

1. the model's default (or the service's, ``defaults=``: e.g. the shipped model's points);
2. the settings file: ``--settings FILE.toml`` or ``$AFM_SETTINGS``, the service's table
   (``[featurizer]``, a nested model as ``[inference.debounce]``);
3. the environment: ``AFM_<SERVICE>_<FIELD>`` (``AFM_FEATURIZER_THIN=20``; nested:
   ``AFM_INFERENCE_DEBOUNCE__WINDOWS=5``; a list as JSON or ``a,b,c``);
4. the flags given on the command line.

A value no field takes is one line naming the field and the source (``ConfigError``:
exit 2 through ``service_cli``).
"""

from __future__ import annotations

import argparse
import os
import types
import typing
from collections.abc import Mapping
from typing import Any, Literal

from pydantic import BaseModel, ValidationError

from afm_core.config import ConfigError, _parse_value, describe, read_toml

SETTINGS_ENV = "AFM_SETTINGS"
ENV_PREFIX = "AFM_"
_DEST = "setting:"  # argparse dest of a field's flag: "setting:" + its dotted path


def _unwrap(annotation: Any) -> tuple[Any, bool]:
    """(the type inside ``X | None``, whether None is allowed)."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return annotation, False


def _is_model(tp: Any) -> bool:
    return isinstance(tp, type) and issubclass(tp, BaseModel)


def _fields(model: type[BaseModel], prefix: str = "") -> typing.Iterator[tuple[str, Any, Any]]:
    """(dotted path, type, FieldInfo) of every leaf field, nested models flattened."""
    for name, info in model.model_fields.items():
        tp, _ = _unwrap(info.annotation)
        if _is_model(tp):
            yield from _fields(tp, f"{prefix}{name}.")
        else:
            yield f"{prefix}{name}", info.annotation, info


def _default(model: type[BaseModel], path: str, defaults: Mapping[str, Any]) -> Any:
    if path in defaults:
        return defaults[path]
    value: Any = model()
    for part in path.split("."):
        value = getattr(value, part)
    return value


def _flag_kwargs(annotation: Any) -> dict[str, Any] | None:
    """argparse keywords for a field of this type; None: not a flag (file only)."""
    tp = _unwrap(annotation)[0]
    origin = typing.get_origin(tp)
    if tp is bool:
        return {"action": argparse.BooleanOptionalAction}
    if origin is Literal:
        choices = list(typing.get_args(tp))
        return {"choices": choices, "type": type(choices[0])}
    if origin in (list, tuple) and typing.get_args(tp):
        inner = typing.get_args(tp)[0]
        if inner in (int, float, str):  # --x a b, and --x a --x b: [a, b]
            return {"nargs": "+", "type": inner, "action": "extend"}
        return None
    if tp in (int, float, str):
        return {"type": tp}
    return None


def add_settings(
    parser: argparse.ArgumentParser,
    model: type[BaseModel],
    section: str,
    *,
    flags: Mapping[str, str] | None = None,
    exclude: tuple[str, ...] = (),
    defaults: Mapping[str, Any] | None = None,
) -> None:
    """A flag for every field of ``model`` (but ``exclude``: dotted paths, a nested
    model's path excludes all its fields), in a group
    titled by ``section``; ``flags`` names a field's flag where its own name would read
    badly (``{"names": "--keys"}``); ``defaults`` are the service's own defaults."""
    flags, defaults = flags or {}, defaults or {}
    group = parser.add_argument_group(f"{section} settings (also [{section}] in --settings)")
    for path, annotation, info in _fields(model):
        if any(path == e or path.startswith(e + ".") for e in exclude):
            continue
        kw = _flag_kwargs(annotation)
        if kw is None:
            continue
        name = flags.get(path, "--" + path.replace(".", "-").replace("_", "-"))
        default = _default(model, path, defaults)
        shown = default
        if isinstance(default, list | tuple):
            shown = " ".join(map(str, default)) or "none"
        text = (info.description or path).rstrip(".")
        # None: the description says what its absence means
        help_text = (text if default is None else f"{text} (default: {shown})").replace("%", "%%")
        metavar = None
        if "choices" not in kw and kw.get("action") in (None, "extend"):
            metavar = name.lstrip("-").replace("-", "_").upper()  # as the flag reads
        group.add_argument(
            name,
            dest=_DEST + path,
            default=argparse.SUPPRESS,
            help=help_text,
            **({"metavar": metavar} if metavar else {}),
            **kw,
        )
    if not any("--settings" in a.option_strings for a in parser._actions):
        parser.add_argument(
            "--settings",
            metavar="FILE.toml",
            help=f"settings file, a table per service ([{section}]; default: ${SETTINGS_ENV})",
        )


def _put(values: dict[str, Any], path: str, value: Any) -> None:
    *parents, leaf = path.split(".")
    for i, p in enumerate(parents):
        values = values.setdefault(p, {})
        if not isinstance(values, dict):  # a file's `debounce = 5` where a table belongs
            raise ConfigError(f"{'.'.join(parents[: i + 1])} is a table of settings, not a value")
    values[leaf] = value


def _merge(base: dict[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in top.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def _env_value(annotation: Any, text: str) -> Any:
    """An environment variable's text as the field's type reads it: text for a string,
    a list for a list (JSON, or a,b,c), a scalar written on a command line otherwise."""
    tp = _unwrap(annotation)[0]
    if tp is str:
        return text
    if typing.get_origin(tp) in (list, tuple):
        if text.strip().startswith("["):
            return _parse_value(text)
        inner = typing.get_args(tp)[0] if typing.get_args(tp) else str
        parts = [p.strip() for p in text.split(",")]
        return parts if inner is str else [_parse_value(p) for p in parts]
    return _parse_value(text)


def _from_env(
    model: type[BaseModel], section: str, env: Mapping[str, str], refused: tuple[str, ...] = ()
) -> tuple[dict[str, Any], list[str]]:
    values: dict[str, Any] = {}
    used = []
    head = f"{ENV_PREFIX}{section.upper().replace('-', '_')}_"
    paths = {
        p.upper().replace(".", "__"): (p, a)
        for p, a, _ in _fields(model)
        if not any(p == r or p.startswith(r + ".") for r in refused)
    }
    for name, text in env.items():
        if not name.startswith(head):
            continue
        key = name[len(head) :]
        if key not in paths:
            known = ", ".join(head + k for k in sorted(paths))
            raise ConfigError(f"{name}: no {section} setting of that name; known: {known}")
        path, annotation = paths[key]
        _put(values, path, _env_value(annotation, text))
        used.append(name)
    return values, used


def settings_of(
    args: argparse.Namespace,
    model: type[BaseModel],
    section: str,
    *,
    defaults: Mapping[str, Any] | None = None,
    env: Mapping[str, str] | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> BaseModel:
    """The settings ``args`` give, layered as the module says (file, environment, flags);
    ``overrides`` (dotted paths) above all: what a service's own flags say of fields it
    does not make flags of (the instrument of ``-i``, the simulator of ``--preset``)."""
    env = os.environ if env is None else env
    values: dict[str, Any] = {}
    for path, value in (defaults or {}).items():
        _put(values, path, value)
    source = "defaults"
    file = getattr(args, "settings", None) or env.get(SETTINGS_ENV)
    if file:
        table = read_toml(file)
        section_values = table.get(section, {})
        if not isinstance(section_values, dict):
            raise ConfigError(f"{file}: [{section}] must be a table of settings")
        for path in overrides or {}:  # what the service's own flags set: never the file's
            if path.split(".")[0] in section_values:
                raise ConfigError(
                    f"{file}: [{section}] {path.split('.')[0]} is set by this service's own "
                    "flags, not in a settings file"
                )
        values = _merge(values, section_values)
        source = f"{file} [{section}]"
    from_env, used = _from_env(model, section, env, tuple(overrides or ()))
    values = _merge(values, from_env)
    if used:
        source += ", " + ", ".join(used)
    for dest, value in vars(args).items():
        if dest.startswith(_DEST):
            _put(values, dest[len(_DEST) :], value)
    for path, value in (overrides or {}).items():
        _put(values, path, value)
    try:
        return model.model_validate(values)
    except ValidationError as exc:
        raise ConfigError(f"{section} settings ({source} and flags): {describe(exc)}") from None
