"""Typed config <-> command line, JSON/TOML files and dicts, for (nested) config dataclasses.

Entry points: `parse_config` / `parse_args_and_config` (flags, presets, ``--config FILE``),
`config_to_dict` / `config_from_dict` (stored configs), `config_to_argv`, `load_config_file`,
`stored_method`, and `check_resume_flags` for the training CLIs' ``--resume``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, TypeVar

import numpy as np

from faultquad.common.cli import ArgumentParser
from faultquad.common.fields import STORED_DEFAULT

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10 fallback
    try:
        import tomli as tomllib
    except ImportError:
        tomllib = None

__all__ = [
    "ConfigError",
    "add_dataclass_arguments",
    "config_from_dict",
    "config_to_argv",
    "config_to_dict",
    "flatten_dict",
    "load_config_file",
    "parse_args_and_config",
    "parse_config",
]

T = TypeVar("T")
_MISSING = dataclasses.MISSING


class ConfigError(ValueError):
    """Invalid configuration value, key or file (the message names the field and the source)."""


@dataclasses.dataclass(frozen=True)
class _Leaf:
    """One non-dataclass field of a (nested) config dataclass."""

    path: tuple[str, ...]
    tp: Any
    default: Any
    help: str

    @property
    def key(self) -> str:
        return ".".join(self.path)

    @property
    def flag(self) -> str:
        return "--" + ".".join(p.replace("_", "-") for p in self.path)


def _is_dataclass_type(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _fields(cls: type) -> list[tuple[dataclasses.Field, Any]]:
    """Init fields of a dataclass with their resolved type hints."""
    hints = typing.get_type_hints(cls)
    return [(f, hints[f.name]) for f in dataclasses.fields(cls) if f.init]


def _field_default(f: dataclasses.Field) -> Any:
    if f.default is not _MISSING:
        return f.default
    if f.default_factory is not _MISSING:
        return f.default_factory()
    return _MISSING


def _is_union(tp: Any) -> bool:
    return typing.get_origin(tp) in (typing.Union, types.UnionType)


def _check_supported(tp: Any, where: str) -> None:
    """Raise TypeError (a programming error) for annotations this module cannot map to flags."""
    origin = typing.get_origin(tp)
    if tp in (int, float, str, bool) or origin is Literal:
        return
    if _is_union(tp):
        for a in typing.get_args(tp):
            if a is not type(None):
                _check_supported(a, where)
        return
    if origin is tuple:
        args = typing.get_args(tp)
        if not args or args == ((),):
            raise TypeError(
                f"{where}: bare tuple annotations are not supported; use tuple[int, ...]"
            )
        for a in args:
            if a is not Ellipsis:
                if _is_dataclass_type(a) or typing.get_origin(a) is tuple:
                    raise TypeError(f"{where}: tuple elements must be scalars, got {a!r}")
                _check_supported(a, where)
        return
    raise TypeError(
        f"{where}: unsupported config field type {tp!r}; supported: int, float, str, bool, "
        "Literal[...], tuple[scalar, ...], X | None and nested dataclasses"
    )


def _leaves(cls: type, prefix: tuple[str, ...] = (), base: Any = _MISSING) -> list[_Leaf]:
    """Flatten a dataclass type into leaf fields; defaults come from `base` where available."""
    out: list[_Leaf] = []
    for f, tp in _fields(cls):
        default = getattr(base, f.name) if base is not _MISSING else _field_default(f)
        path = (*prefix, f.name)
        if _is_dataclass_type(tp):
            out.extend(_leaves(tp, path, default))
        else:
            _check_supported(tp, ".".join(path))
            out.append(_Leaf(path, tp, default, str(f.metadata.get("help", ""))))
    return out


def _describe(tp: Any) -> str:
    """Human description of an accepted type, used in error messages."""
    origin = typing.get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if _is_union(tp):
        parts = [_describe(a) for a in typing.get_args(tp) if a is not type(None)]
        none = " or none" if type(None) in typing.get_args(tp) else ""
        return " or ".join(parts) + none
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"comma-separated list of {_describe(args[0])}"
        inner = ", ".join(map(_describe, args))
        return f"comma-separated list of exactly {len(args)} values ({inner})"
    return getattr(tp, "__name__", repr(tp))


def _type_error(where: str, value: Any, tp: Any) -> ConfigError:
    return ConfigError(
        f"field '{where}': expected {_describe(tp)}, got {value!r} ({type(value).__name__})"
    )


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Validate a JSON/TOML-typed value against an annotation and return the canonical value."""
    origin = typing.get_origin(tp)
    if _is_union(tp):
        args = typing.get_args(tp)
        if value is None:
            if type(None) in args:
                return None
            raise _type_error(where, value, tp)
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where)
            except ConfigError:
                continue
        raise _type_error(where, value, tp)
    if origin is Literal:
        for a in typing.get_args(tp):
            if type(value) is type(a) and value == a:
                return a
        raise _type_error(where, value, tp)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise _type_error(where, value, tp)
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            elem = [args[0]] * len(value)
        else:
            if len(value) != len(args):
                raise ConfigError(
                    f"field '{where}': expected exactly {len(args)} values, got {len(value)}: "
                    f"{list(value)!r}"
                )
            elem = list(args)
        pairs = enumerate(zip(value, elem, strict=True))
        return tuple(_coerce(v, e, f"{where}[{i}]") for i, (v, e) in pairs)
    if tp is bool:
        if isinstance(value, bool):
            return value
    elif tp is int:
        if isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_):
            return int(value)
    elif tp is float:
        if isinstance(value, int | float | np.integer | np.floating) and not isinstance(
            value, bool | np.bool_
        ):
            return float(value)
    elif tp is str:
        if isinstance(value, str):
            return value
    else:  # pragma: no cover - guarded by _check_supported
        raise TypeError(f"field '{where}': unsupported type {tp!r}")
    raise _type_error(where, value, tp)


_TRUE = {"true", "1", "yes", "on"}
_FALSE = {"false", "0", "no", "off"}


def _parse_text(text: str, tp: Any) -> Any:
    """Parse a command-line string into a value of type `tp` (raises ValueError)."""
    origin = typing.get_origin(tp)
    if _is_union(tp):
        args = typing.get_args(tp)
        if type(None) in args and text.strip().lower() in ("none", "null"):
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _parse_text(text, a)
            except ValueError:
                continue
        raise ValueError(text)
    if origin is Literal:
        for a in typing.get_args(tp):
            if _format_value(a) == text:
                return a
        raise ValueError(text)
    if origin is tuple:
        body = text.strip()
        if body[:1] in "([" and body[-1:] in ")]":
            body = body[1:-1]
        parts = [p.strip() for p in body.split(",")] if body.strip() else []
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            elem = [args[0]] * len(parts)
        else:
            if len(parts) != len(args):
                raise ValueError(text)
            elem = list(args)
        return tuple(_parse_text(p, e) for p, e in zip(parts, elem, strict=True))
    if tp is bool:
        low = text.strip().lower()
        if low in _TRUE:
            return True
        if low in _FALSE:
            return False
        raise ValueError(text)
    if tp is int:
        return int(text)
    if tp is float:
        return float(text)
    if tp is str:
        return text
    raise ValueError(text)  # pragma: no cover


def _format_value(value: Any) -> str:
    """Format a value the way the CLI accepts it back (used for help defaults and argv)."""
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, tuple | list):
        return ",".join(_format_value(v) for v in value)
    if isinstance(value, float):
        return repr(value)
    return str(value)


class _TextParser:
    """argparse `type=` callable with an error message naming the expected type."""

    def __init__(self, tp: Any) -> None:
        self.tp = tp
        self.__name__ = _describe(tp)

    def __call__(self, text: str) -> Any:
        try:
            return _parse_text(text, self.tp)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected {_describe(self.tp)}, got {text!r}"
            ) from None


def _metavar(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is Literal:
        return "{" + ",".join(_format_value(a) for a in typing.get_args(tp)) + "}"
    if _is_union(tp):
        inner = [a for a in typing.get_args(tp) if a is not type(None)]
        return "|".join(_metavar(a) for a in inner) + "|none"
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"{_metavar(args[0])},..."
        return ",".join(_metavar(a) for a in args)
    return getattr(tp, "__name__", "VALUE").upper()


def _dest(leaf: _Leaf) -> str:
    return "cfg:" + leaf.key


def add_dataclass_arguments(
    parser: argparse.ArgumentParser, cls: type, prefix: str = ""
) -> list[str]:
    """Add one flag per (nested) field of dataclass `cls` to `parser`; return the field keys.

    Flags default to `argparse.SUPPRESS` so only explicitly given ones reach the namespace
    (under dest `"cfg:<dotted.key>"`); the help text shows the dataclass default. `prefix`
    (e.g. `"agent"`) namespaces every flag and key.
    """
    if not _is_dataclass_type(cls):
        raise TypeError(f"expected a dataclass type, got {cls!r}")
    pre = tuple(p for p in prefix.split(".") if p)
    keys: list[str] = []
    groups: dict[tuple[str, ...], Any] = {}
    for leaf in _leaves(cls):
        leaf = dataclasses.replace(leaf, path=pre + leaf.path)
        group_path = leaf.path[:-1]
        if group_path not in groups:
            groups[group_path] = (
                parser.add_argument_group(".".join(group_path)) if group_path else parser
            )
        target = groups[group_path]
        default_txt = "required" if leaf.default is _MISSING else _format_value(leaf.default)
        help_text = f"{leaf.help} (default: {default_txt})".strip().replace("%", "%%")
        if leaf.tp is bool:
            target.add_argument(
                leaf.flag,
                dest=_dest(leaf),
                action=argparse.BooleanOptionalAction,
                default=argparse.SUPPRESS,
                help=help_text,
            )
        else:
            target.add_argument(
                leaf.flag,
                dest=_dest(leaf),
                type=_TextParser(leaf.tp),
                default=argparse.SUPPRESS,
                metavar=_metavar(leaf.tp),
                help=help_text,
            )
        keys.append(leaf.key)
    return keys


def _unflatten(data: Mapping[str, Any], source: str) -> dict[str, Any]:
    """Expand dotted keys (`"agent.lr": 1`) into nested dicts; nested dicts pass through."""
    out: dict[str, Any] = {}
    for key, value in data.items():
        if not isinstance(key, str):
            raise ConfigError(f"{source}: keys must be strings, got {key!r}")
        node = out
        parts = key.split(".")
        for p in parts[:-1]:
            nxt = node.setdefault(p, {})
            if not isinstance(nxt, dict):
                raise ConfigError(f"{source}: key '{key}' conflicts with a value for '{p}'")
            node = nxt
        last = parts[-1]
        if isinstance(value, Mapping):
            existing = node.setdefault(last, {})
            if not isinstance(existing, dict):
                raise ConfigError(f"{source}: key '{key}' given twice")
            _deep_merge(existing, _unflatten(value, source))
        else:
            if last in node:
                raise ConfigError(f"{source}: key '{key}' given twice")
            node[last] = value
    return out


def _deep_merge(dst: dict[str, Any], src: Mapping[str, Any]) -> dict[str, Any]:
    for k, v in src.items():
        if isinstance(v, Mapping) and isinstance(dst.get(k), dict):
            _deep_merge(dst[k], v)
        else:
            dst[k] = dict(v) if isinstance(v, Mapping) else v
    return dst


def _normalize(cls: type, data: Mapping[str, Any], source: str, prefix: str = "") -> dict:
    """Check keys and types of a partial nested dict against `cls`; return coerced values."""
    fields = dict(_fields(cls))
    names = {f.name: (f, tp) for f, tp in fields.items()}
    out: dict[str, Any] = {}
    for key, value in data.items():
        full = f"{prefix}{key}"
        if key not in names:
            where = f" in '{prefix[:-1]}'" if prefix else ""
            raise ConfigError(
                f"{source}: unknown key '{full}'; allowed keys{where}: {', '.join(sorted(names))}"
            )
        _, tp = names[key]
        if _is_dataclass_type(tp):
            if not isinstance(value, Mapping):
                raise ConfigError(
                    f"{source}: field '{full}' is a section ({tp.__name__}); expected a "
                    f"table/object of its fields, got {value!r} ({type(value).__name__})"
                )
            out[key] = _normalize(tp, value, source, f"{full}.")
        else:
            try:
                out[key] = _coerce(value, tp, full)
            except ConfigError as e:
                raise ConfigError(f"{source}: {e}") from None
    return out


def _construct(
    cls: type[T], values: Mapping[str, Any], base: Any, prefix: str = "", stored: bool = False
) -> T:
    """Build `cls` from normalised values, starting from `base` (an instance) when given.

    ``stored``: the values come from a config written by an older version, so a missing field
    whose metadata has a ``stored_default`` (a field added later, see `STORED_DEFAULT`) takes
    that value (what the older version did) instead of today's default.
    """
    kwargs: dict[str, Any] = {}
    for f, tp in _fields(cls):
        if _is_dataclass_type(tp) and (f.name in values or base is _MISSING or stored):
            sub_base = getattr(base, f.name) if base is not _MISSING else _field_default(f)
            sub_vals = values.get(f.name, {})
            if f.name in values or sub_base is _MISSING or stored:
                kwargs[f.name] = _construct(tp, sub_vals, sub_base, f"{prefix}{f.name}.", stored)
        elif f.name in values:
            kwargs[f.name] = values[f.name]
        elif stored and STORED_DEFAULT in f.metadata:
            kwargs[f.name] = f.metadata[STORED_DEFAULT]
        elif base is _MISSING and _field_default(f) is _MISSING:
            raise ConfigError(f"missing required field '{prefix}{f.name}'")
    try:
        if base is not _MISSING:
            return dataclasses.replace(base, **kwargs)
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        where = f" ({prefix[:-1]})" if prefix else ""
        raise ConfigError(f"invalid {cls.__name__}{where}: {e}") from None


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Dataclass instance -> nested JSON-serialisable dict (tuples become lists)."""
    if not dataclasses.is_dataclass(cfg) or isinstance(cfg, type):
        raise TypeError(f"expected a dataclass instance, got {cfg!r}")

    def conv(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v) if f.init}
        if isinstance(v, tuple | list):
            return [conv(x) for x in v]
        return v

    return conv(cfg)


def config_from_dict(
    cls: type[T], data: Mapping[str, Any], *, source: str = "config", stored: bool = False
) -> T:
    """Nested (or dotted-key) dict -> validated `cls` instance; missing keys keep defaults.

    Unknown keys and wrongly typed values raise `ConfigError` naming the key, the value and the
    expected type. Ints are accepted for float fields; lists for tuple fields. ``stored=True``
    for configs written by a run or an export (``config.json``, a manifest): a missing field
    with a ``stored_default`` in its metadata takes that value, so an old run keeps meaning
    what it meant when a later version changed that field's default.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(
            f"{source}: expected a table/object at top level, got {type(data).__name__}"
        )
    values = _normalize(cls, _unflatten(data, source), source)
    return _construct(cls, values, _MISSING, stored=stored)


def config_to_argv(cfg: Any) -> list[str]:
    """Command-line flags that reproduce `cfg` exactly with `parse_config(type(cfg), argv)`."""
    argv: list[str] = []
    flat = flatten_dict(config_to_dict(cfg))
    for leaf in _leaves(type(cfg)):
        value = flat[leaf.key]
        if leaf.tp is bool:
            argv.append(leaf.flag if value else "--no-" + leaf.flag[2:])
        else:
            argv.append(f"{leaf.flag}={_format_value(value)}")
    return argv


def flatten_dict(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """A nested mapping's leaves keyed by their dotted paths: ``{"a": {"b": 1}}`` ->
    ``{"a.b": 1}``."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(flatten_dict(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def stored_method(run_dir: str | os.PathLike) -> str | None:
    """The ``method`` recorded in ``run_dir/config.json``; None where there is no readable one."""
    try:
        method = json.loads((Path(run_dir) / "config.json").read_text()).get("method")
    except (OSError, ValueError, AttributeError):
        return None
    return method if isinstance(method, str) else None


def load_config_file(path: str | os.PathLike) -> dict[str, Any]:
    """Read a `.json` or `.toml` config file into a dict (raises `ConfigError`)."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in (".json", ".toml"):
        raise ConfigError(
            f"config file '{p}': unsupported extension '{p.suffix}'; use .json or .toml"
        )
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise ConfigError(f"config file '{p}': cannot read it ({e.strerror or e})") from None
    try:
        if suffix == ".json":
            data = json.loads(raw.decode("utf-8"))
        else:
            if tomllib is None:  # pragma: no cover
                raise ConfigError("TOML config files need Python >= 3.11 or the 'tomli' package")
            data = tomllib.loads(raw.decode("utf-8"))
    except (ValueError, UnicodeDecodeError) as e:
        raise ConfigError(f"config file '{p}': not valid {suffix[1:].upper()}: {e}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file '{p}': expected an object/table at top level")
    return data


def parse_args_and_config(
    cls: type[T],
    argv: Sequence[str] | None = None,
    presets: Mapping[str, Mapping[str, Any]] | None = None,
    *,
    parser: argparse.ArgumentParser | None = None,
    description: str | None = None,
) -> tuple[T, argparse.Namespace]:
    """Like `parse_config`, also returning the namespace of the parser's other arguments.

    Pass a `parser` already holding non-config arguments (e.g. `--resume`); they come back in
    the namespace (config fields are removed from it; `config` and `preset` stay).
    """
    if parser is None:
        parser = ArgumentParser(
            description=description or (cls.__doc__ or "").strip() or None, allow_abbrev=False
        )
    presets = dict(presets or {})
    for name, overrides in presets.items():  # programming errors surface at once, not on use
        config_from_dict(cls, overrides, source=f"preset '{name}'")
    parser.add_argument(
        "--config",
        metavar="FILE",
        default=None,
        help="JSON or TOML file with any subset of the fields (Python names, nested tables or "
        "dotted keys); overrides --preset, overridden by explicit flags",
    )
    if presets:
        parser.add_argument(
            "--preset",
            choices=sorted(presets),
            default=None,
            help="named partial configuration; lowest precedence after the defaults",
        )
    keys = add_dataclass_arguments(parser, cls)
    ns = parser.parse_args(argv)
    layers: list[tuple[str, Mapping[str, Any]]] = []
    preset_name = getattr(ns, "preset", None)
    try:
        if preset_name is not None:
            layers.append((f"preset '{preset_name}'", presets[preset_name]))
        if ns.config is not None:
            layers.append((f"config file '{ns.config}'", load_config_file(ns.config)))
        flags = {k: getattr(ns, "cfg:" + k) for k in keys if hasattr(ns, "cfg:" + k)}
        layers.append(("command line", flags))
        merged: dict[str, Any] = {}
        for source, data in layers:
            _deep_merge(merged, _normalize(cls, _unflatten(data, source), source))
        cfg = _construct(cls, merged, _MISSING)
    except ConfigError as e:
        parser.error(str(e))
    for k in keys:
        if hasattr(ns, "cfg:" + k):
            delattr(ns, "cfg:" + k)
    return cfg, ns


def parse_config(
    cls: type[T],
    argv: Sequence[str] | None = None,
    presets: Mapping[str, Mapping[str, Any]] | None = None,
    *,
    parser: argparse.ArgumentParser | None = None,
    description: str | None = None,
) -> T:
    """Parse `argv` (default `sys.argv[1:]`) into a `cls` instance.

    Precedence: dataclass defaults < `--preset NAME` < `--config FILE` < explicit flags. Bad
    values exit via `parser.error` (status 2) with a message naming the flag or key, the value
    and what is allowed.
    """
    return parse_args_and_config(cls, argv, presets, parser=parser, description=description)[0]


def check_resume_flags(
    parser: argparse.ArgumentParser, argv: Sequence[str], allowed: Sequence[str]
) -> None:
    """``--resume`` continues the stored config: refuse any other config flag."""
    extra = [a for a in argv if a.startswith("--") and a.split("=")[0] not in allowed]
    if extra:
        parser.error(
            "--resume continues the stored config; only --iterations may be given (got "
            f"{' '.join(extra)})"
        )
