"""Typed dataclass configs <-> JSON-able dicts (torch-free: steps record their configs with these)."""

from __future__ import annotations

import dataclasses
import json
from typing import Mapping

from ss3dctl.errors import ConfigError


def config_value(target: str, field: str | None = None, key: str | None = None):
    """A default read from a library config: ``"module:NAME"`` (a dataclass, or a typed instance of
    one), its ``field`` (without one: the module constant itself), and with ``key`` that entry of the
    field's (key, value) pairs. An enum comes back as its value. The CLI's ``ConfigDefault`` and the
    loop's settings (ss3dctl.run.settings) both read their defaults through this, so the library
    config stays the one place for each."""
    import enum
    import importlib

    module, name = target.split(":")
    value = getattr(importlib.import_module(module), name)
    value = value if field is None else getattr(value, field)
    value = value if key is None else dict(value)[key]
    return value.value if isinstance(value, enum.Enum) else value


def config_to_dict(config) -> dict:
    """A frozen dataclass config -> JSON-able dict (tuples become lists, nested dataclasses dicts)."""
    if not dataclasses.is_dataclass(config):
        raise TypeError(f"not a dataclass config: {type(config).__name__}")
    return json.loads(json.dumps(dataclasses.asdict(config)))


def _coerce(value, annotation_default):
    # Lists read back from JSON become tuples when the default is a tuple (keeps configs hashable).
    if isinstance(annotation_default, tuple) and isinstance(value, list):
        return tuple(_coerce(v, annotation_default[0] if annotation_default else None) if isinstance(v, list) else v for v in value)
    return value


def config_from_dict(cls, data: Mapping, where: str = "config"):
    """Build dataclass ``cls`` from a dict; unknown keys -> ConfigError (one line)."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{where}: unknown {cls.__name__} key(s) {', '.join(unknown)}")
    kwargs = {}
    for name, value in data.items():
        f = fields[name]
        default = f.default if f.default is not dataclasses.MISSING else None
        if dataclasses.is_dataclass(default) and isinstance(value, Mapping):
            value = config_from_dict(type(default), value, f"{where}.{name}")
        else:
            value = _coerce(value, default)
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None
