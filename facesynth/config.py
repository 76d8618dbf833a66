"""Typed YAML configuration: schemas, loading, ``--set`` overrides, validation.

Each stage declares its section as ``{key: Field(...)}``; a command's schema is a dict
``{section: {key: Field}}``. `load_config` merges defaults < YAML file < ``--set`` overrides and
rejects unknown keys, wrong types and missing required values *before* any work starts,
naming the key, where it came from and what was expected. `settings_class` turns a section into
a typed, frozen `Settings` class for the code that reads it: the schema is the one place where
a setting's default, type and checks are written.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import hashlib
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, ClassVar, Mapping, Union

import yaml

from .errors import ConfigError
from .io import atomic_write_bytes

Schema = Mapping[str, Mapping[str, "Field"]]


@dataclass(frozen=True)
class Field:
    """One config value.

    Attributes:
        default: value when neither file nor ``--set`` gives one (deep-copied).
        type: expected Python type(s) after YAML parsing (``float`` also accepts ints).
        help: one line for ``--help`` and the README's config reference.
        choices: allowed values, if restricted.
        required: must be given (default is ignored).
        nullable: ``null`` is accepted.
        check: extra validation; returns an error text or None.
    """

    default: Any
    type: type | tuple[type, ...]
    help: str
    choices: tuple | None = None
    required: bool = False
    nullable: bool = False
    check: Callable[[Any], str | None] | None = None


def within(lo: float, hi: float, unit: str = "") -> Callable[[Any], str | None]:
    """A Field check for lo <= value <= hi, saying ``expected lo..hi [unit]`` otherwise."""
    text = f"expected {lo:g}..{hi:g}" + (f" {unit}" if unit else "")
    return lambda v: None if lo <= v <= hi else text


def _type_name(t: type | tuple[type, ...]) -> str:
    ts = t if isinstance(t, tuple) else (t,)
    names = {int: "integer", float: "number", str: "string", bool: "true/false", list: "list", dict: "mapping"}
    return " or ".join(names.get(x, x.__name__) for x in ts)


def _type_ok(value: Any, t: type | tuple[type, ...]) -> bool:
    ts = t if isinstance(t, tuple) else (t,)
    for x in ts:
        if x is float and isinstance(value, (int, float)) and not isinstance(value, bool):
            return True
        if x is int and isinstance(value, int) and not isinstance(value, bool):
            return True
        if x not in (int, float) and isinstance(value, x):
            return True
    return False


def defaults(schema: Schema) -> dict:
    """The config made of every field's default."""
    return {s: {k: copy.deepcopy(f.default) for k, f in fields.items()} for s, fields in schema.items()}


def parse_override(text: str) -> tuple[str, str, Any]:
    """``section.key=value`` -> (section, key, YAML-typed value)."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected section.key=value")
    lhs, rhs = text.split("=", 1)
    parts = lhs.strip().split(".")
    if len(parts) != 2 or not all(parts):
        raise ConfigError(f"--set {text!r}: the key must be section.key (e.g. render.interpolation)")
    try:
        value = yaml.safe_load(rhs) if rhs.strip() else ""
    except yaml.YAMLError as e:
        raise ConfigError(f"--set {text!r}: value is not valid YAML ({e})") from None
    return parts[0], parts[1], value


def read_text(path: str | os.PathLike, what: str, encoding: str = "utf-8") -> str:
    """The text of a file the user named (a config, a protocol file); ConfigError
    ``<what> <path>: cannot read (<reason>)`` when it cannot be read."""
    p = Path(path)
    try:
        return p.read_text(encoding=encoding)
    except OSError as e:
        raise ConfigError(f"{what} {p}: cannot read ({e.strerror or e})") from None


def load_yaml(path: str | os.PathLike) -> dict:
    """Safe-load a YAML mapping; errors name the file."""
    p = Path(path)
    text = read_text(p, "config file")
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(f"config file {p}: not valid YAML ({e})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"config file {p}: expected a mapping of sections, got {type(data).__name__}")
    return data


def load_config(schema: Schema, path: str | os.PathLike | None = None,
                overrides: list[str] | tuple[str, ...] = (), extra: Mapping[str, Mapping[str, Any]] | None = None) -> dict:
    """Defaults < YAML file < `extra` (CLI options) < ``--set`` overrides, validated.

    Args:
        schema: ``{section: {key: Field}}``.
        path: optional YAML file with the same sections.
        overrides: ``section.key=value`` strings (values typed by YAML).
        extra: values from dedicated CLI options (None values are ignored).
    Returns:
        The effective config, a plain dict of dicts.
    Raises:
        ConfigError naming the key, its source and the expectation.
    """
    cfg = defaults(schema)
    given: dict[tuple[str, str], str] = {}

    def put(section: str, key: str, value: Any, source: str) -> None:
        if section not in schema:
            raise ConfigError(f"{source}: unknown section {section!r} (expected one of: {', '.join(schema)})")
        if key not in schema[section]:
            raise ConfigError(f"{source}: {unknown_key(section, key, schema[section])}")
        cfg[section][key] = value
        given[(section, key)] = source

    if path is not None:
        data = load_yaml(path)
        for section, body in data.items():
            if section not in schema:
                raise ConfigError(f"config file {path}: unknown section {section!r} "
                                  f"(expected one of: {', '.join(schema)})")
            if body is None:
                continue
            if not isinstance(body, dict):
                raise ConfigError(f"config file {path}: section {section!r} must be a mapping")
            for key, value in body.items():
                put(section, str(key), value, f"config file {path}")
    for section, body in (extra or {}).items():
        for key, value in body.items():
            if value is not None:
                put(section, key, value, f"option for {section}.{key}")
    for text in overrides:
        section, key, value = parse_override(text)
        put(section, key, value, f"--set {text}")

    for section, fields in schema.items():
        for key, f in fields.items():
            if f.required and (section, key) not in given:
                raise ConfigError(f"{section}.{key} is required: {f.help}")
            source = given.get((section, key), "default")
            cfg[section][key] = checked(f, cfg[section][key], f"{section}.{key} (from {source})")
    return cfg


def checked(f: Field, value: Any, where: str) -> Any:
    """`value` validated against its field (null, type, choices, check) and typed (an integer
    given for a float field becomes a float). Raises ConfigError starting with `where`."""
    if value is None:
        if f.nullable or f.required is False and f.default is None:
            return None
        raise ConfigError(f"{where}: must not be null; expected {_type_name(f.type)}")
    if not _type_ok(value, f.type):
        raise ConfigError(f"{where}: expected {_type_name(f.type)}, got {value!r} ({type(value).__name__})")
    if f.type is float or (isinstance(f.type, tuple) and float in f.type and int not in f.type):
        if isinstance(value, int):
            value = float(value)
    if f.choices is not None and value not in f.choices:
        raise ConfigError(f"{where}: {value!r} is not one of {', '.join(map(str, f.choices))}")
    if f.check is not None:
        err = f.check(value)
        if err:
            raise ConfigError(f"{where}: {err}")
    return value


RETIRED_KEYS: dict[tuple[str, str], str] = {}  # (section, key) -> what replaced it (`retire`)


def retire(section: str, key: str, replaced_by: str) -> None:
    """Record that `section.key` is no longer a setting and what replaced it, so that a config
    that still sets it is refused with that (it would otherwise only read as a typo)."""
    RETIRED_KEYS[(section, key)] = replaced_by


def unknown_key(section: str, key: str, known) -> str:
    """The message refusing `section.key`, which the section does not know (`known`: its keys)."""
    if (section, key) in RETIRED_KEYS:
        return f"{section}.{key} is no longer a setting: {RETIRED_KEYS[section, key]}"
    return f"unknown key {section}.{key} (known keys in {section}: {', '.join(known)})"


class Settings:
    """One config section as a typed, frozen object. `settings_class` generates a subclass per
    schema section, so its fields, defaults and checks are the schema's: one source for each.

    `from_config` takes a section of a `load_config` result (or a partial section written in
    code: the keys it does not give take their schema default) and refuses keys the schema does
    not know; every value is checked as `load_config` checks it.
    """

    SECTION: ClassVar[str] = ""
    FIELDS: ClassVar[Mapping[str, Field]] = {}

    def __post_init__(self) -> None:
        for key, f in self.FIELDS.items():
            object.__setattr__(self, key, checked(f, getattr(self, key), f"{self.SECTION}.{key}"))

    @classmethod
    def from_config(cls, section: Mapping[str, Any] | None) -> Any:
        values = dict(section or {})
        unknown = [k for k in values if k not in cls.FIELDS]
        if unknown:
            raise ConfigError(unknown_key(cls.SECTION, unknown[0], cls.FIELDS))
        return cls(**values)

    def to_config(self) -> dict:
        """The section as a plain dict of every key."""
        return {k: getattr(self, k) for k in self.FIELDS}


def settings_class(section: str, fields: Mapping[str, Field], name: str | None = None) -> type:
    """A frozen dataclass (base `Settings`) with one field per key of a schema section: the key's
    default (lists and mappings copied for each instance), type and checks. Its module is the
    caller's and its name `name` (default ``<Section>Settings``): assign it to that name there
    (or subclass it) so that its instances pickle, e.g. to worker processes."""
    spec = []
    for key, f in fields.items():
        if isinstance(f.default, (list, dict)):
            default = dataclasses.field(default_factory=functools.partial(copy.deepcopy, f.default))
        else:
            default = dataclasses.field(default=f.default)
        ts = f.type if isinstance(f.type, tuple) else (f.type,)
        spec.append((key, Union[ts + ((type(None),) if f.nullable else ())], default))
    name = name or "".join(w.title() for w in section.replace("-", "_").split("_")) + "Settings"
    namespace = {"SECTION": section, "FIELDS": dict(fields), "__module__": sys._getframe(1).f_globals["__name__"],
                 "__doc__": f"The ``{section}`` section, typed:\n\n" + schema_help({section: fields})}
    return dataclasses.make_dataclass(name, spec, bases=(Settings,), frozen=True, namespace=namespace)


def config_hash(section: Mapping[str, Any]) -> str:
    """Stable short sha256 of a config section (keys sorted, JSON)."""
    blob = json.dumps(section, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def dump_config(cfg: Mapping[str, Any], path: str | os.PathLike) -> Path:
    """Write the effective config as YAML (atomically) so the run can be repeated."""
    text = "# effective configuration of this run (facesynth writes this file; reuse with --config)\n"
    text += yaml.safe_dump(json.loads(json.dumps(cfg, default=str)), sort_keys=False)
    return atomic_write_bytes(Path(path), text.encode())


def schema_help(schema: Schema) -> str:
    """Markdown-ish reference of every key: ``section.key (type, default): help``."""
    lines = []
    for section, fields in schema.items():
        for key, f in fields.items():
            d = "required" if f.required else f"default {f.default!r}"
            ch = f"; one of {', '.join(map(str, f.choices))}" if f.choices else ""
            lines.append(f"{section}.{key} ({_type_name(f.type)}, {d}{ch}): {f.help}")
    return "\n".join(lines)
