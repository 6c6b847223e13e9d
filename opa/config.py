"""Configuration as data: dataclasses loaded from YAML, overridden by ``key=value``.

A config is a (possibly nested) dataclass. :func:`load` builds one from its
defaults, then a YAML file, then command-line overrides, in that order, and
checks every key against the dataclass so that a typo is an error naming the
key rather than a silently ignored setting. :func:`save` writes the resolved
config beside a run's outputs so the run can be repeated.

A YAML file may build on another: any mapping in it may say ``include: FILE``
(a file beside it, else one of the presets shipped in the package,
``opa/configs/``), whose values come first and which the mapping's other keys
override key by key. So a preset is written once: ``configs/cpu.yaml``'s
``pretrain`` section is ``{include: pretrain-seg-cpu.yaml}``, and the
quickstart's defaults are read from the same files (:func:`read`). ``--config
NAME.yaml`` finds a preset by its bare name when no such file is here, so an
installed opa has them too.
"""
from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from pathlib import Path
from typing import Any, Iterable, TypeVar

import yaml

from opa.io import atomic_write_text

T = TypeVar("T")

# The presets shipped in the package (package data; ``configs/`` in the repository is a link to it).
PRESETS = Path(__file__).resolve().parent / "configs"
INCLUDE = "include"


class ConfigError(ValueError):
    """A config file or override that does not fit its dataclass."""


def _field_types(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def _is_dataclass_type(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Convert a YAML value to the annotated type, or raise naming ``where``."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where)
            except ConfigError as err:
                errors.append(str(err))
        raise ConfigError("; ".join(errors))
    if _is_dataclass_type(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        return _build(tp, value, where)
    if origin in (list, tuple):
        if isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        args = typing.get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
            return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        item = args[0] if args else Any
        out = [_coerce(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin is typing.Literal:
        if value not in typing.get_args(tp):
            raise ConfigError(f"{where}: {value!r} is not one of {list(typing.get_args(tp))}")
        return value
    if tp is Any:
        return value
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected true or false, got {value!r}")
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, (str, int, float)) or isinstance(value, bool):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return str(value)
    return value


def _build(cls: type[T], values: dict[str, Any], where: str = "") -> T:
    types_ = _field_types(cls)
    unknown = sorted(set(values) - set(types_))
    if unknown:
        prefix = f"{where}." if where else ""
        raise ConfigError(
            f"unknown key(s) {', '.join(prefix + k for k in unknown)}; "
            f"{cls.__name__} has: {', '.join(types_)}"
        )
    kwargs = {k: _coerce(v, types_[k], f"{where}.{k}" if where else k) for k, v in values.items()}
    try:
        obj = cls(**kwargs)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{where or cls.__name__}: {err}") from err
    return obj


def option(default: Any, help: str) -> Any:
    """A dataclass field with the help text its command-line flag shows."""
    return dataclasses.field(default=default, metadata={"help": help})


def add_flags(parser: argparse.ArgumentParser, cls: type, skip: Iterable[str] = ()) -> None:
    """One ``--flag`` per field of ``cls`` (``min_height`` -> ``--min-height``), default unset.

    Unset flags leave the config file's value alone; set ones override it.
    """
    group = parser.add_argument_group(f"settings ({cls.__name__}; also as key=value)")
    for f, tp in _field_types(cls).items():
        if f in skip or _is_dataclass_type(tp):
            continue  # nested sections are set as section.key=value
        flag = "--" + f.replace("_", "-")
        meta = next(x for x in dataclasses.fields(cls) if x.name == f)
        help_ = f"{meta.metadata.get('help', '')} (default: {meta.default})".strip().replace("%", "%%")
        if tp is bool:
            group.add_argument(flag, dest=f, action=argparse.BooleanOptionalAction, default=None, help=help_)
        else:
            group.add_argument(flag, dest=f, default=None, metavar=f.upper(), help=help_)


def flag_overrides(args: argparse.Namespace, cls: type) -> dict[str, Any]:
    """The fields of ``cls`` given as flags, parsed as YAML values (``--videos 20`` -> 20)."""
    out = {}
    for f in _field_types(cls):
        v = getattr(args, f, None)
        if v is None:
            continue
        out[f] = yaml.safe_load(v) if isinstance(v, str) and v.strip() else v
    return out


def to_dict(cfg: Any) -> dict[str, Any]:
    """The config as plain YAML-able data (tuples become lists)."""

    def plain(v: Any) -> Any:
        if dataclasses.is_dataclass(v):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        return v

    return plain(cfg)


def _merge(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in update.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def parse_overrides(items: Iterable[str]) -> dict[str, Any]:
    """``["a.b=3", "c=[1,2]"]`` -> ``{"a": {"b": 3}, "c": [1, 2]}``; values are read as YAML."""
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not of the form key=value")
        key, raw = item.split("=", 1)
        keys = key.strip().split(".")
        if not all(keys):
            raise ConfigError(f"override {item!r} has an empty key")
        try:
            value = yaml.safe_load(raw) if raw.strip() else ""
        except yaml.YAMLError as err:
            raise ConfigError(f"override {item!r}: {err}") from err
        node = out
        for k in keys[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {item!r} conflicts with another override of {k}")
        node[keys[-1]] = value
    return out


def preset(name: str | Path) -> Path:
    """A config file: ``name`` itself, or, when there is no such file and it is a bare name, the preset of that
    name shipped in the package (``cpu.yaml`` -> ``opa/configs/cpu.yaml``)."""
    path = Path(name)
    if not path.exists() and path.parent == Path(".") and (PRESETS / path.name).is_file():
        return PRESETS / path.name
    return path


def read(path: str | Path, _seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    """A YAML config file as a mapping, every ``include: FILE`` in it expanded (see the module's notes)."""
    path = preset(path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML: {err}") from err
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    seen = (*_seen, path.resolve())

    def expand(node: Any, where: str) -> Any:
        if not isinstance(node, dict):
            return node
        node = {k: expand(v, f"{where}.{k}" if where else str(k)) for k, v in node.items()}
        if INCLUDE not in node:
            return node
        name = node.pop(INCLUDE)
        if not isinstance(name, str) or not name:
            raise ConfigError(f"{path}: {where + '.' if where else ''}{INCLUDE}: expected a file name, got {name!r}")
        found = next((c for c in (path.parent / name, PRESETS / name) if c.is_file()), None)
        if found is None:
            raise ConfigError(f"{path}: {INCLUDE} {name}: no such file beside it nor among opa's presets ({PRESETS})")
        if found.resolve() in seen:
            raise ConfigError(f"{path}: {INCLUDE} {name}: includes itself")
        return _merge(read(found, seen), node)

    return expand(data, "")


def load(cls: type[T], path: str | Path | None = None, overrides: Iterable[str] | dict | None = None) -> T:
    """Build ``cls`` from its defaults, then the YAML file at ``path`` (a preset's bare name will do), then
    ``overrides``."""
    values = to_dict(cls())
    if path is not None:
        path = preset(path)
        data = read(path)
        try:
            _build(cls, _merge(values, data))
        except ConfigError as err:
            raise ConfigError(f"{path}: {err}") from err
        values = _merge(values, data)
    if overrides:
        upd = overrides if isinstance(overrides, dict) else parse_overrides(overrides)
        values = _merge(values, upd)
    return _build(cls, values)


def save(cfg: Any, path: str | Path) -> Path:
    """Write the resolved config as YAML, atomically."""
    path = Path(path)
    atomic_write_text(path, yaml.safe_dump(to_dict(cfg), sort_keys=False))
    return path
