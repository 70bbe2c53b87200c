"""Run infrastructure, independent of the RL algorithm.

Typed config <-> CLI (:func:`parse_config`, :func:`config_to_dict`, :func:`config_from_dict`),
run directories and metric logs (:class:`RunDir`, :class:`MetricsLogger`), Orbax checkpoints
(:class:`CheckpointStore`), seeding (:func:`seed_everything`, :func:`host_rng`) and the training
CLIs' session (:class:`RunLock`, :func:`training_session`, :func:`run_training_cli`).
Conventions and guarantees: docs/architecture.md ("Run directories and checkpoints").
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import errno
import fcntl
import gc
import hashlib
import io
import json
import logging
import math
import os
import random
import re
import shutil
import signal
import socket
import sys
import threading
import time
import traceback
import types
import typing
import uuid
import warnings
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, TypeVar

import jax
import jax.numpy as jnp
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
    "ArgumentParser",
    "CheckpointCorruptError",
    "CheckpointError",
    "CheckpointMismatchError",
    "CheckpointSaveError",
    "CheckpointStore",
    "CheckpointWarning",
    "ConfigError",
    "MetricsLogger",
    "ProgressTracker",
    "RunDir",
    "RunLock",
    "RunLockedError",
    "TrainingInterrupted",
    "add_dataclass_arguments",
    "atomic_write_json",
    "config_from_dict",
    "config_to_argv",
    "config_to_dict",
    "format_progress",
    "host_rng",
    "latest_valid_checkpoint",
    "load_config_file",
    "parse_args_and_config",
    "parse_config",
    "restore_checkpoint",
    "seed_everything",
    "training_session",
    "writable_dir_problem",
]

T = TypeVar("T")
_MISSING = dataclasses.MISSING


# ---------------------------------------------------------------------------------------------
# Config <-> CLI
# ---------------------------------------------------------------------------------------------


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
    flat = _flatten_dict(config_to_dict(cfg))
    for leaf in _leaves(type(cfg)):
        value = flat[leaf.key]
        if leaf.tp is bool:
            argv.append(leaf.flag if value else "--no-" + leaf.flag[2:])
        else:
            argv.append(f"{leaf.flag}={_format_value(value)}")
    return argv


def _flatten_dict(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(_flatten_dict(v, f"{prefix}{k}."))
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


# ---------------------------------------------------------------------------------------------
# Run directory, metrics, progress
# ---------------------------------------------------------------------------------------------


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - e.g. platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    _fsync_dir(path.parent)


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    """Write JSON to `path` atomically (temp file + fsync + os.replace + directory fsync)."""
    _atomic_write_bytes(Path(path), (json.dumps(obj, indent=2, sort_keys=False) + "\n").encode())


def writable_dir_problem(path: str | os.PathLike) -> str | None:
    """Why ``path`` cannot be (made) a writable directory, or None if it can.

    Checks without writing anything: ``path`` is an existing directory or its nearest existing
    ancestor is one, and that directory is writable by this process.
    """
    p = Path(path)
    if p.exists() and not p.is_dir():
        return f"'{p}' exists and is not a directory"
    parent = p
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        return f"'{parent}' is not a directory"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"'{parent}' is not writable"
    return None


_RUN_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._=+-]*$")


class RunDir:
    """`<root>/<name>/` holding `config.json`, `metrics.*`, `tb/` and `checkpoints/`.

    A new run refuses an existing non-empty directory; `resume=True` requires an existing run
    (one with a `config.json`). Opening it writes nothing but the (empty) directory of a new
    run; a writer takes `lock()` first (one writer per run directory).
    """

    def __init__(self, root: str | os.PathLike, name: str, *, resume: bool = False) -> None:
        if not isinstance(name, str) or not _RUN_NAME.match(name) or name in (".", ".."):
            raise ValueError(
                f"invalid run name {name!r}: use letters, digits and . _ = + - "
                "(no path separators, not starting with '.' or '-')"
            )
        self.path = Path(root) / name
        self.resume = resume
        if resume:
            if not (self.path / "config.json").is_file():
                raise FileNotFoundError(
                    f"cannot resume run '{self.path}': no config.json there (start it without "
                    "--resume first)"
                )
        else:
            # a lock file and train.log alone are left by a start that failed before its config
            taken = self.path.exists() and (
                not self.path.is_dir()
                or any(p.name not in (LOCK_NAME, "train.log") for p in self.path.iterdir())
            )
            if taken:
                raise FileExistsError(
                    f"run directory '{self.path}' already exists and is not empty; pass --resume "
                    "to continue it or choose another run name"
                )
            self.path.mkdir(parents=True, exist_ok=True)

    @property
    def config_path(self) -> Path:
        return self.path / "config.json"

    @property
    def checkpoint_dir(self) -> Path:
        return self.path / "checkpoints"

    @property
    def log_path(self) -> Path:
        """`train.log`: library messages (Orbax, asyncio) and full tracebacks of failures."""
        return self.path / "train.log"

    def lock(self) -> RunLock:
        """Take the run's writer lock (`RunLock`; raises `RunLockedError` if it is held).

        A new run also refuses a `config.json` written meanwhile by another process."""
        lock = RunLock(self.path).acquire()
        if not self.resume and self.config_path.exists():
            lock.release()
            raise FileExistsError(
                f"run directory '{self.path}' was just started by another process; pass "
                "--resume to continue it or choose another run name"
            )
        return lock

    def write_config(self, cfg: Any) -> None:
        """Write `config.json` atomically; on resume, refuse a config that differs from it."""
        new = config_to_dict(cfg)
        if self.config_path.is_file():
            old = json.loads(self.config_path.read_text())
            if old != new:
                fo, fn = _flatten_dict(old), _flatten_dict(new)
                diffs = [
                    f"{k}: {fo.get(k, '<absent>')!r} -> {fn.get(k, '<absent>')!r}"
                    for k in sorted(set(fo) | set(fn))
                    if fo.get(k, _MISSING) != fn.get(k, _MISSING)
                ]
                raise ConfigError(
                    f"config differs from the one stored in '{self.config_path}': "
                    + "; ".join(diffs)
                )
            return
        atomic_write_json(self.config_path, new)

    def load_config(self, cls: type[T]) -> T:
        """Read `config.json` back into `cls` (validated)."""
        data = load_config_file(self.config_path)
        return config_from_dict(cls, data, source=f"config file '{self.config_path}'", stored=True)

    def write_json(self, name: str, obj: Any) -> Path:
        """Atomically write `obj` as `<run>/<name>` (e.g. run metadata)."""
        path = self.path / name
        atomic_write_json(path, obj)
        return path

    def checkpoints(self, max_to_keep: int | None = 3) -> CheckpointStore:
        """The run's `CheckpointStore` under `checkpoints/`."""
        return CheckpointStore(self.checkpoint_dir, max_to_keep=max_to_keep)

    def metrics(
        self, *, tensorboard: bool = True, truncate_after: int | None = None
    ) -> MetricsLogger:
        """A `MetricsLogger` writing into the run directory (see its docstring)."""
        return MetricsLogger(self.path, tensorboard=tensorboard, truncate_after=truncate_after)


class _TBWriter:
    """TensorBoard scalars through tensorboardX's public ``SummaryWriter`` (no TensorFlow)."""

    def __init__(self, logdir: Path, purge_step: int | None = None) -> None:
        """``purge_step``: TensorBoard drops the events of earlier files at steps >= it (a
        resumed run's steps after its checkpoint), as the writer's `SessionLog.START` at that
        step says."""
        from tensorboardX import SummaryWriter

        self._writer = SummaryWriter(logdir=str(logdir), purge_step=purge_step)
        self._writer.flush()

    def scalars(self, step: int, values: Mapping[str, float], wall_time: float) -> None:
        for tag, value in values.items():
            self._writer.add_scalar(tag, value, global_step=step, walltime=wall_time)
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()


def _scalar(key: str, value: Any) -> int | float | bool | str:
    if isinstance(value, bool | int | float | str):
        return value
    if isinstance(value, np.generic | np.ndarray | jax.Array) and np.size(value) == 1:
        return np.asarray(value).reshape(()).item()
    raise TypeError(
        f"metric '{key}': expected a number or a size-1 array, got {type(value).__name__}"
    )


class MetricsLogger:
    """Append metrics to `metrics.jsonl` (source of truth), `metrics.csv` and TensorBoard `tb/`.

    Every `log` call writes one JSON record `{"step", "time", **metrics}` and flushes. The CSV
    header is the union of keys in first-seen order; a record with new keys rewrites the CSV
    (atomically) with the wider header, missing cells stay empty. On reopening an existing log,
    a torn last line (from a kill) is dropped and `truncate_after=step` drops records newer than
    the checkpoint being resumed (TensorBoard too: its viewer purges the old events at steps >
    `step`). `last_record` is the newest record kept. NaN/inf are written as Python's json does
    (`NaN`, `Infinity`). TensorBoard is optional: if it cannot be imported a warning is issued
    and it is skipped.
    """

    def __init__(
        self,
        directory: str | os.PathLike,
        *,
        tensorboard: bool = True,
        truncate_after: int | None = None,
    ) -> None:
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.jsonl_path = self.dir / "metrics.jsonl"
        self.csv_path = self.dir / "metrics.csv"
        records = self._load_existing(truncate_after)
        self.last_record: dict[str, Any] | None = records[-1] if records else None
        self._fields: list[str] = []
        for r in records:
            self._add_fields(r)
        if records or self.csv_path.exists():
            self._rewrite_csv(records)
        self._jsonl = open(self.jsonl_path, "a", encoding="utf-8")  # noqa: SIM115
        self._csv = open(self.csv_path, "a", encoding="utf-8", newline="")  # noqa: SIM115
        self._tb: _TBWriter | None = None
        if tensorboard:
            try:
                purge = None if truncate_after is None else truncate_after + 1
                self._tb = _TBWriter(self.dir / "tb", purge_step=purge)
            except ImportError as e:
                warnings.warn(
                    f"TensorBoard event writer unavailable ({e}); logging JSONL/CSV only",
                    RuntimeWarning,
                    stacklevel=2,
                )

    def _load_existing(self, truncate_after: int | None) -> list[dict[str, Any]]:
        if not self.jsonl_path.exists():
            return []
        lines = self.jsonl_path.read_text(encoding="utf-8").splitlines()
        records: list[dict[str, Any]] = []
        changed = False
        for i, line in enumerate(lines):
            if not line.strip():
                changed = True
                continue
            try:
                rec = json.loads(line)
            except ValueError:
                if i == len(lines) - 1:  # torn write from a killed process
                    warnings.warn(
                        f"{self.jsonl_path}: dropping incomplete last line",
                        RuntimeWarning,
                        stacklevel=3,
                    )
                    changed = True
                    continue
                raise ValueError(f"{self.jsonl_path}: line {i + 1} is not valid JSON") from None
            if truncate_after is not None and rec.get("step", -1) > truncate_after:
                changed = True
                continue
            records.append(rec)
        if changed:
            text = "".join(json.dumps(r) + "\n" for r in records)
            _atomic_write_bytes(self.jsonl_path, text.encode())
        return records

    def _add_fields(self, rec: Mapping[str, Any]) -> bool:
        new = [k for k in rec if k not in self._fields]
        self._fields.extend(new)
        return bool(new)

    def _rewrite_csv(self, records: Iterable[Mapping[str, Any]]) -> None:
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=self._fields, restval="", lineterminator="\n")
        w.writeheader()
        w.writerows(records)
        _atomic_write_bytes(self.csv_path, buf.getvalue().encode())

    def log(self, step: int, metrics: Mapping[str, Any]) -> dict[str, Any]:
        """Write one record; return it."""
        for reserved in ("step", "time"):
            if reserved in metrics:
                raise ValueError(f"metric name '{reserved}' is reserved")
        now = time.time()
        rec: dict[str, Any] = {"step": int(step), "time": round(now, 3)}
        rec.update({str(k): _scalar(str(k), v) for k, v in metrics.items()})
        self._jsonl.write(json.dumps(rec) + "\n")
        self._jsonl.flush()
        if self._add_fields(rec):
            self._csv.close()
            with open(self.jsonl_path, encoding="utf-8") as fh:
                self._rewrite_csv(json.loads(line) for line in fh if line.strip())
            self._csv = open(self.csv_path, "a", encoding="utf-8", newline="")  # noqa: SIM115
        else:
            csv.DictWriter(
                self._csv, fieldnames=self._fields, restval="", lineterminator="\n"
            ).writerow(rec)
            self._csv.flush()
        if self._tb is not None:
            nums = {
                k: float(v)
                for k, v in rec.items()
                if k not in ("step", "time") and isinstance(v, int | float)
            }
            if nums:
                self._tb.scalars(int(step), nums, now)
        return rec

    def close(self) -> None:
        """Flush and close all files."""
        self._jsonl.close()
        self._csv.close()
        if self._tb is not None:
            self._tb.close()
            self._tb = None

    def __enter__(self) -> MetricsLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _fmt_duration(seconds: float) -> str:
    if not math.isfinite(seconds) or seconds < 0:
        return "--:--:--"
    s = int(round(seconds))
    d, s = divmod(s, 86400)
    h, s = divmod(s, 3600)
    m, s = divmod(s, 60)
    return (f"{d}d " if d else "") + f"{h:02d}:{m:02d}:{s:02d}"


def _fmt_num(v: Any) -> str:
    if isinstance(v, bool) or not isinstance(v, int | float | np.number):
        return str(v)
    v = float(v)
    if not math.isfinite(v):
        return str(v)
    a = abs(v)
    if a >= 1e6:
        return f"{v / 1e6:.2f}M"
    if a >= 1e4:
        return f"{v / 1e3:.1f}k"
    if a >= 100 or v == int(v):
        return f"{v:.0f}" if v == int(v) else f"{v:.1f}"
    return f"{v:.4g}"


def format_progress(
    step: int,
    total_steps: int | None,
    *,
    steps_per_s: float,
    elapsed_s: float,
    metrics: Mapping[str, Any] | None = None,
    eta_s: float | None = None,
) -> str:
    """One terminal line: `step 12,000/1,000,000 (1.2%) | 3.4 it/s | ret 12.3 | ... | eta`.

    A step is a training iteration; ``eta_s`` (default: the remaining steps at
    ``steps_per_s``) is shown when known."""
    parts = [
        f"step {step:,}"
        + (f"/{total_steps:,} ({100 * step / total_steps:.1f}%)" if total_steps else "")
    ]
    parts.append(f"{_fmt_num(steps_per_s)} it/s")
    for k, v in (metrics or {}).items():
        parts.append(f"{k} {_fmt_num(_scalar(k, v))}")
    parts.append(f"elapsed {_fmt_duration(elapsed_s)}")
    if eta_s is None and total_steps:
        eta_s = (total_steps - step) / steps_per_s if steps_per_s > 0 else float("inf")
    if eta_s is not None:
        parts.append(f"eta {_fmt_duration(max(eta_s, 0.0))}")
    return " | ".join(parts)


class ProgressTracker:
    """Turn (step, metrics) updates into progress lines; the rate over the last interval, the
    ETA from the rate since this process started (so a resumed run does not count restored
    steps), or from ``time_left_s`` (the run's wall-clock limit, seconds left when the tracker
    starts) when that ends the run first."""

    def __init__(
        self, total_steps: int | None, start_step: int = 0, time_left_s: float | None = None
    ) -> None:
        self.total_steps = total_steps
        self.time_left_s = time_left_s
        self._t0 = self._t_last = time.perf_counter()
        self._s0 = self._s_last = start_step

    def line(self, step: int, metrics: Mapping[str, Any] | None = None) -> str:
        now = time.perf_counter()
        dt = now - self._t_last
        rate = (step - self._s_last) / dt if dt > 0 else 0.0
        self._t_last, self._s_last = now, step
        elapsed = now - self._t0
        avg = (step - self._s0) / elapsed if elapsed > 0 else 0.0
        etas = []
        if self.total_steps and avg > 0:  # from the average rate, steadier than the last dt
            etas.append((self.total_steps - step) / avg)
        if self.time_left_s is not None:
            etas.append(self.time_left_s - elapsed)
        return format_progress(
            step, self.total_steps, steps_per_s=rate, elapsed_s=elapsed, metrics=metrics,
            eta_s=min(etas) if etas else None,
        )  # fmt: skip


# ---------------------------------------------------------------------------------------------
# Checkpoints
# ---------------------------------------------------------------------------------------------

MANIFEST_NAME = "faultquad_manifest.json"
_FORMAT = "faultquad-ckpt/1"
_STEP_LEAF = "step"


class CheckpointError(RuntimeError):
    """Base class for checkpoint problems."""


class CheckpointCorruptError(CheckpointError):
    """A checkpoint is incomplete or its contents do not match its manifest."""


class CheckpointMismatchError(CheckpointError):
    """A valid checkpoint does not fit the target pytree (structure, shape or dtype)."""


class CheckpointSaveError(CheckpointError):
    """A checkpoint could not be written (e.g. a full disk); its partial files were removed."""


class CheckpointWarning(UserWarning):
    """Emitted when corrupt/incomplete checkpoints are skipped or moved aside."""


_log = logging.getLogger("faultquad.runs")
# Libraries whose log records (Orbax logs through absl) are not for the terminal: while
# `_library_logs_to_debug` is active they are re-logged at DEBUG on `faultquad.runs`, which a
# `training_session` writes to the run's train.log (and which is silent otherwise).
_LIBRARY_LOGGERS = ("absl", "orbax", "asyncio")
_routing = threading.Lock()
_routing_depth = 0


class _ToDebugHandler(logging.Handler):
    def emit(self, record: logging.LogRecord) -> None:
        try:
            msg = record.getMessage()
        except Exception:  # a library's malformed record must not break a checkpoint
            msg = str(record.msg)
        _log.debug("[%s %s] %s", record.name, record.levelname, msg, exc_info=record.exc_info)


_TO_DEBUG = _ToDebugHandler()


@contextlib.contextmanager
def _library_logs_to_debug() -> Iterator[None]:
    """Route the `_LIBRARY_LOGGERS` to DEBUG records of `faultquad.runs` (reentrant)."""
    global _routing_depth
    with _routing:
        _routing_depth += 1
        saved = None
        if _routing_depth == 1:
            saved = {}
            for name in _LIBRARY_LOGGERS:
                lg = logging.getLogger(name)
                saved[name] = lg.propagate
                lg.propagate = False
                lg.addHandler(_TO_DEBUG)
    try:
        yield
    finally:
        with _routing:
            _routing_depth -= 1
            if saved is not None:
                for name, propagate in saved.items():
                    lg = logging.getLogger(name)
                    lg.removeHandler(_TO_DEBUG)
                    lg.propagate = propagate


def _is_closed_loop_noise(u: Any) -> bool:
    """tensorstore's completion callbacks calling into an asyncio loop that Orbax has already
    closed (after a failed read): one unraisable `RuntimeError('Event loop is closed')` each."""
    if not isinstance(u.exc_value, RuntimeError) or str(u.exc_value) != "Event loop is closed":
        return False
    frames = traceback.extract_tb(u.exc_traceback) if u.exc_traceback is not None else []
    return any(Path(f.filename).parts[-2:] == ("asyncio", "base_events.py") for f in frames)


_STORE_PATHS: set[str] = set()  # the directories of the CheckpointStores of this process


_NEVER_RETRIEVED = ("Task exception was never retrieved", "Future exception was never retrieved")


class _AbandonedReadFilter(logging.Filter):
    """On the ``asyncio`` logger: "Task/Future exception was never retrieved" of the reads
    Orbax abandons in a damaged checkpoint of ours (the error names its path) go to DEBUG on
    `faultquad.runs`; every other record passes. (Which of the two asyncio reports depends on
    timing: under load the reads' futures outlive their tasks.)"""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        if (
            exc is not None
            and str(record.msg).startswith(_NEVER_RETRIEVED)
            and any(p in str(exc) for p in _STORE_PATHS)
        ):
            _log.debug("asyncio: %s", record.getMessage(), exc_info=record.exc_info)
            return False
        return True


_ABANDONED_READS = _AbandonedReadFilter()


def _install_unraisable_filter() -> None:
    """Send `_is_closed_loop_noise` to DEBUG on `faultquad.runs`; every other unraisable
    exception goes to the previous hook unchanged."""
    if getattr(sys.unraisablehook, "_faultquad_filter", False):
        return
    previous = sys.unraisablehook

    def hook(u: Any) -> None:
        if _is_closed_loop_noise(u):
            _log.debug(
                "asyncio after an Orbax read: %s",
                u.exc_value,
                exc_info=(u.exc_type, u.exc_value, u.exc_traceback),
            )
            return
        previous(u)

    hook._faultquad_filter = True  # type: ignore[attr-defined]
    sys.unraisablehook = hook


def _error_reason(e: BaseException) -> str:
    """One line for a failed write: the OS error if there is one (Orbax wraps it in text)."""
    if isinstance(e, OSError) and e.strerror:
        return e.strerror
    m = re.search(r"os_error_code='(\d+)'", str(e))
    if m:
        return os.strerror(int(m.group(1)))
    return f"{type(e).__name__}: {str(e).splitlines()[0][:300] if str(e) else ''}"


def _is_key(x: Any) -> bool:
    dt = getattr(x, "dtype", None)
    return dt is not None and jax.dtypes.issubdtype(dt, jax.dtypes.prng_key)


def _leaf_spec(x: Any) -> tuple[tuple[int, ...], str]:
    if hasattr(x, "shape") and hasattr(x, "dtype"):
        return tuple(int(d) for d in x.shape), str(x.dtype)
    a = np.asarray(x)
    return tuple(a.shape), str(a.dtype)


def _sha256(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).reshape(-1).view(np.uint8).data).hexdigest()


def _canonical(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()


def _leaf_name(i: int) -> str:
    return f"{i:06d}"


class CheckpointStore:
    """Orbax-backed store of whole-training-state pytrees with integrity manifests.

    Layout: `<path>/<step>/` is an Orbax step directory (items `state`: the pytree leaves as a
    flat dict `{"000000": array, ...}`; `extra`: JSON) plus `faultquad_manifest.json`, written
    atomically *after* Orbax finalised the step. The manifest holds the step, a structure
    signature, per-leaf key path / shape / dtype / sha256 and the sha256 of `extra`; it is the
    commit marker: a step without a manifest that verifies is incomplete and never loaded.
    Typed PRNG keys are stored as key data and re-wrapped; zero-size leaves live only in the
    manifest. Old steps are deleted only after the new manifest is durable, so at least one
    complete checkpoint survives a kill at any moment (also with `max_to_keep=1`).
    Single-process only.
    """

    def __init__(
        self, path: str | os.PathLike, max_to_keep: int | None = 3, *, create: bool = True
    ) -> None:
        import orbax.checkpoint as ocp

        if max_to_keep is not None and (
            not isinstance(max_to_keep, int) or isinstance(max_to_keep, bool) or max_to_keep < 1
        ):
            raise ValueError(f"max_to_keep must be a positive int or None, got {max_to_keep!r}")
        self.path = Path(path).absolute()
        if not create and not self.path.is_dir():
            raise FileNotFoundError(f"checkpoint directory '{self.path}' does not exist")
        self.path.mkdir(parents=True, exist_ok=True)
        self.max_to_keep = max_to_keep
        for trash in self.path.glob(".trash-*"):  # leftovers of an interrupted delete
            shutil.rmtree(trash, ignore_errors=True)
        self._ocp = ocp
        _install_unraisable_filter()
        _STORE_PATHS.add(str(self.path))
        logging.getLogger("asyncio").addFilter(_ABANDONED_READS)  # once: filters are a set
        options = ocp.CheckpointManagerOptions(
            max_to_keep=None,  # we delete old steps ourselves, after the new manifest is durable
            create=True,
            enable_async_checkpointing=False,
            cleanup_tmp_directories=True,
        )
        self._mgr = ocp.CheckpointManager(self.path, options=options, item_names=("state", "extra"))

    # -- listing -------------------------------------------------------------------------------
    def steps(self) -> list[int]:
        """Steps of all finalised Orbax step directories (valid or not), ascending."""
        self._mgr.reload()
        return sorted(int(s) for s in self._mgr.all_steps())

    def _dir(self, step: int) -> Path:
        return self.path / str(step)

    # -- save ----------------------------------------------------------------------------------
    def save(self, step: int, tree: Any, extra_json: Mapping[str, Any] | None = None) -> Path:
        """Synchronously save `tree` (any pytree of arrays/numbers) and JSON `extra_json`.

        Steps must increase. Existing steps >= `step` that do not verify (left by a killed run)
        are moved to `<path>/quarantine/`; a valid one raises `CheckpointError`.
        """
        if not isinstance(step, int | np.integer) or isinstance(step, bool) or step < 0:
            raise ValueError(f"step must be a non-negative int, got {step!r}")
        step = int(step)
        extra = dict(extra_json or {})
        try:
            extra_bytes = _canonical(extra)
        except (TypeError, ValueError) as e:
            raise TypeError(f"extra_json must be JSON-serialisable: {e}") from None
        flat, treedef = jax.tree_util.tree_flatten_with_path(tree)
        paths = [jax.tree_util.keystr(p) for p, _ in flat]
        raw = [jax.random.key_data(x) if _is_key(x) else x for _, x in flat]
        host = [np.asarray(x) for x in jax.device_get(raw)]
        entries, stored = [], {_STEP_LEAF: np.asarray(step, np.int64)}
        for i, ((_, x), path, a) in enumerate(zip(flat, paths, host, strict=True)):
            if a.dtype.kind in "OUSMm":
                raise TypeError(
                    f"checkpoint leaf {path}: unsupported type {type(x).__name__} ({a.dtype}); "
                    "leaves must be numeric arrays or numbers (put strings in extra_json)"
                )
            shape, dtype = _leaf_spec(x)
            entries.append(
                {
                    "path": path,
                    "shape": list(shape),
                    "dtype": dtype,
                    "key_impl": str(jax.random.key_impl(x)) if _is_key(x) else None,
                    "data_shape": list(a.shape),
                    "data_dtype": str(a.dtype),
                    "sha256": _sha256(a),
                }
            )
            if a.size:
                stored[_leaf_name(i)] = a
        manifest: dict[str, Any] = {
            "format": _FORMAT,
            "step": step,
            "num_leaves": len(entries),
            "structure": hashlib.sha256(
                _canonical([[e["path"], e["shape"], e["dtype"]] for e in entries])
            ).hexdigest(),
            "treedef": str(treedef),
            "leaves": entries,
            "extra_sha256": hashlib.sha256(extra_bytes).hexdigest(),
            "time": time.time(),
        }
        manifest["manifest_sha256"] = hashlib.sha256(_canonical(manifest)).hexdigest()

        self._clear_from(step)
        ocp = self._ocp
        with _library_logs_to_debug():
            try:
                ok = self._mgr.save(
                    step,
                    args=ocp.args.Composite(
                        state=ocp.args.PyTreeSave(stored), extra=ocp.args.JsonSave(extra)
                    ),
                    force=True,
                )
                self._mgr.wait_until_finished()
                if not ok or not self._dir(step).is_dir():
                    raise CheckpointError(f"Orbax did not save step {step} in '{self.path}'")
                self._write_manifest(self._dir(step), manifest)
            except Exception as e:  # a kill or Ctrl-C leaves it to the next start's cleanup
                raise self._save_failed(step, e) from e
        self._collect_garbage()
        return self._dir(step)

    def _save_failed(self, step: int, e: Exception) -> CheckpointSaveError:
        """Remove what a failed save of `step` left (Orbax's temporary directory, a step
        directory without manifest) once Orbax's writer threads have ended (a failed item
        does not stop the others); the error names the cause and the checkpoints kept."""
        _log.debug("saving checkpoint step %d in '%s' failed", step, self.path, exc_info=e)
        for t in threading.enumerate():
            if t is not threading.current_thread() and type(t).__module__.startswith("orbax."):
                threading.Thread.join(t, timeout=60)  # the base join: Orbax's re-raises
        for tmp in self.path.glob(f"{step}.orbax-checkpoint-tmp*"):
            shutil.rmtree(tmp, ignore_errors=True)
        partial = self._dir(step)
        if partial.is_dir() and not (partial / MANIFEST_NAME).is_file():
            shutil.rmtree(partial, ignore_errors=True)
        with contextlib.suppress(Exception):
            self._mgr.reload()
        kept = sorted(
            int(d.name)
            for d in self.path.iterdir()
            if d.name.isdigit() and (d / MANIFEST_NAME).is_file()
        )
        what = (
            f"kept the checkpoint(s) at step {', '.join(map(str, kept))}"
            if kept
            else "no earlier checkpoint exists"
        )
        return CheckpointSaveError(
            f"could not write checkpoint step {step} in '{self.path}' ({_error_reason(e)}); "
            f"removed its partial files, {what}"
        )

    def _write_manifest(self, step_dir: Path, manifest: dict[str, Any]) -> None:
        _atomic_write_bytes(step_dir / MANIFEST_NAME, json.dumps(manifest, indent=1).encode())

    def _clear_from(self, step: int) -> None:
        for s in [s for s in self.steps() if s >= step]:
            try:
                self._read_manifest(s)  # cheap check first; full verify only if it looks valid
                self.verify(s)
            except CheckpointCorruptError as e:
                stamp = f"{time.strftime('%Y%m%dT%H%M%S')}-{uuid.uuid4().hex[:6]}"
                dest = self.path / "quarantine" / f"{s}-{stamp}"
                dest.parent.mkdir(exist_ok=True)
                os.replace(self._dir(s), dest)
                _fsync_dir(self.path)
                self._mgr.reload()
                warnings.warn(
                    f"moved invalid checkpoint step {s} to '{dest}' before saving step {step}: {e}",
                    CheckpointWarning,
                    stacklevel=3,
                )
                continue
            raise CheckpointError(
                f"cannot save step {step} in '{self.path}': a valid checkpoint at step {s} "
                "already exists (steps must increase; move newer checkpoints away to roll back)"
            )

    def _collect_garbage(self) -> None:
        if self.max_to_keep is None:
            return
        steps = self.steps()
        committed = [s for s in steps if (self._dir(s) / MANIFEST_NAME).is_file()]
        keep = committed[-self.max_to_keep :]
        if not keep:
            return
        for s in steps:
            if s < keep[0]:
                trash = self.path / f".trash-{s}-{uuid.uuid4().hex[:6]}"
                os.replace(self._dir(s), trash)  # atomic: no half-deleted step dir is visible
                shutil.rmtree(trash, ignore_errors=True)
        _fsync_dir(self.path)
        self._mgr.reload()

    # -- verify / restore ----------------------------------------------------------------------
    def _read_manifest(self, step: int) -> dict[str, Any]:
        d = self._dir(step)
        if not d.is_dir():
            raise CheckpointCorruptError(f"step {step}: no directory '{d}'")
        mpath = d / MANIFEST_NAME
        if not mpath.is_file():
            raise CheckpointCorruptError(f"step {step}: no manifest (save did not complete)")
        try:
            manifest = json.loads(mpath.read_bytes())
            claimed = manifest.pop("manifest_sha256")
        except (ValueError, KeyError, AttributeError, TypeError):
            raise CheckpointCorruptError(f"step {step}: manifest is unreadable") from None
        if hashlib.sha256(_canonical(manifest)).hexdigest() != claimed:
            raise CheckpointCorruptError(f"step {step}: manifest checksum mismatch")
        if manifest.get("format") != _FORMAT or manifest.get("step") != step:
            raise CheckpointCorruptError(
                f"step {step}: manifest is for format {manifest.get('format')!r} step "
                f"{manifest.get('step')!r}"
            )
        return manifest

    def _check_target(self, step: int, manifest: dict[str, Any], target: Any) -> None:
        flat, _ = jax.tree_util.tree_flatten_with_path(target)
        want = {jax.tree_util.keystr(p): _leaf_spec(x) for p, x in flat}
        have = {e["path"]: (tuple(e["shape"]), e["dtype"]) for e in manifest["leaves"]}
        problems = [f"missing in checkpoint: {p}" for p in want if p not in have]
        problems += [f"in checkpoint but not in target: {p}" for p in have if p not in want]
        problems += [
            f"{p}: checkpoint {have[p][0]} {have[p][1]} vs target {want[p][0]} {want[p][1]}"
            for p in want
            if p in have and have[p] != want[p]
        ]
        if not problems and list(want) != list(have):
            problems.append("leaf order differs (different container types?)")
        if problems:
            more = f" (+{len(problems) - 10} more)" if len(problems) > 10 else ""
            raise CheckpointMismatchError(
                f"checkpoint step {step} in '{self.path}' does not match the target pytree: "
                + "; ".join(problems[:10])
                + more
            )

    def _load(self, step: int, target: Any = None) -> tuple[list[np.ndarray], dict, dict]:
        """Read and fully verify a step; returns (leaf arrays, extra, manifest)."""
        manifest = self._read_manifest(step)
        if target is not None:
            self._check_target(step, manifest, target)
        ocp = self._ocp
        names = [_STEP_LEAF] + [
            _leaf_name(i) for i, e in enumerate(manifest["leaves"]) if math.prod(e["data_shape"])
        ]
        rargs = {n: ocp.RestoreArgs(restore_type=np.ndarray) for n in names}
        failure = None
        try:
            with warnings.catch_warnings(), _library_logs_to_debug():
                warnings.simplefilter("ignore")
                r = self._mgr.restore(
                    step,
                    args=ocp.args.Composite(
                        state=ocp.args.PyTreeRestore(restore_args=rargs),
                        extra=ocp.args.JsonRestore(),
                    ),
                )
            state, extra = dict(r["state"]), r["extra"]
        except Exception as e:  # Orbax/tensorstore raise many types on damaged files
            _log.debug("Orbax could not read step %d in '%s'", step, self.path, exc_info=e)
            failure = f"step {step}: Orbax could not read it ({type(e).__name__}: {str(e)[:300]})"
        if failure is not None:
            # Not chained to Orbax's error: once it is gone, the read tasks Orbax abandoned
            # are collected here and asyncio's "Task exception was never retrieved" for each
            # goes to the debug log, not the terminal.
            with _library_logs_to_debug():
                gc.collect()
            raise CheckpointCorruptError(failure)
        if set(state) != set(names):
            raise CheckpointCorruptError(f"step {step}: stored leaves differ from the manifest")
        if int(np.asarray(state[_STEP_LEAF])) != step:
            raise CheckpointCorruptError(f"step {step}: stored step is {state[_STEP_LEAF]}")
        arrays = []
        for i, e in enumerate(manifest["leaves"]):
            dtype = jnp.dtype(e["data_dtype"])
            a = (
                np.asarray(state[_leaf_name(i)])
                if math.prod(e["data_shape"])
                else np.zeros(e["data_shape"], dtype)
            )
            if list(a.shape) != e["data_shape"] or a.dtype != dtype or _sha256(a) != e["sha256"]:
                raise CheckpointCorruptError(f"step {step}: leaf {e['path']} fails its checksum")
            arrays.append(a)
        if (
            not isinstance(extra, dict)
            or hashlib.sha256(_canonical(extra)).hexdigest() != manifest["extra_sha256"]
        ):
            raise CheckpointCorruptError(f"step {step}: extra_json fails its checksum")
        return arrays, extra, manifest

    def verify(self, step: int) -> None:
        """Fully read and check step `step`; raise `CheckpointCorruptError` naming the problem."""
        self._load(step)

    @staticmethod
    def _rebuild(target: Any, manifest: dict[str, Any], arrays: list[np.ndarray]) -> Any:
        leaves, treedef = jax.tree_util.tree_flatten(target)
        out = []
        for t, e, a in zip(leaves, manifest["leaves"], arrays, strict=True):
            sharding = getattr(t, "sharding", None)
            if e["key_impl"] is not None:
                v = jax.random.wrap_key_data(jnp.asarray(a), impl=e["key_impl"])
                v = jax.device_put(v, sharding) if sharding is not None else v
            elif isinstance(t, jax.Array | jax.ShapeDtypeStruct):
                v = jax.device_put(a, sharding) if sharding is not None else jnp.asarray(a)
            elif isinstance(t, np.ndarray):
                v = a
            elif isinstance(t, np.generic):
                v = a[()]
            elif isinstance(t, bool | int | float | complex):
                v = type(t)(a.item())
            else:
                v = jnp.asarray(a)
            out.append(v)
        return jax.tree_util.tree_unflatten(treedef, out)

    def restore(self, step: int, target: T) -> tuple[T, dict[str, Any]]:
        """Restore step `step` into the structure of `target` (arrays or ShapeDtypeStructs).

        Raises `CheckpointCorruptError` if the step does not verify and
        `CheckpointMismatchError` if it does not fit `target`.
        """
        arrays, extra, manifest = self._load(step, target)
        return self._rebuild(target, manifest, arrays), extra

    def latest_valid_step(self) -> int | None:
        """Newest step that verifies (skipped ones are warned about), or None."""
        skipped: list[str] = []
        for s in reversed(self.steps()):
            try:
                self.verify(s)
            except CheckpointCorruptError as e:
                skipped.append(str(e))
                continue
            self._warn_skipped(skipped, s)
            return s
        self._warn_skipped(skipped, None)
        return None

    def _warn_skipped(self, skipped: list[str], chosen: int | None) -> None:
        if skipped:
            what = f"using step {chosen}" if chosen is not None else "no valid checkpoint left"
            warnings.warn(
                f"SKIPPED {len(skipped)} corrupt/incomplete checkpoint(s) in '{self.path}' "
                f"({what}): " + " | ".join(skipped),
                CheckpointWarning,
                stacklevel=3,
            )

    def restore_latest(self, target: T) -> tuple[int, T, dict[str, Any]] | None:
        """Restore the newest checkpoint that verifies: `(step, tree, extra)`.

        Returns None if there are no checkpoints at all; raises `CheckpointCorruptError` if there
        are some but none verifies (never silently starts fresh), and `CheckpointMismatchError`
        at once if a verifying checkpoint does not fit `target` (not a reason to fall back).
        """
        steps = self.steps()
        if not steps:
            return None
        skipped: list[str] = []
        for s in reversed(steps):
            try:
                arrays, extra, manifest = self._load(s, target)
            except CheckpointCorruptError as e:
                skipped.append(str(e))
                continue
            self._warn_skipped(skipped, s)
            return s, self._rebuild(target, manifest, arrays), extra
        raise CheckpointCorruptError(
            f"no checkpoint in '{self.path}' verifies: " + " | ".join(skipped)
        )


def latest_valid_checkpoint(directory: str | os.PathLike) -> int | None:
    """Newest step in `directory` whose checkpoint verifies, or None (warns about skipped)."""
    if not Path(directory).is_dir():
        return None
    return CheckpointStore(directory, max_to_keep=None, create=False).latest_valid_step()


def restore_checkpoint(
    directory: str | os.PathLike, step: int, target: T
) -> tuple[T, dict[str, Any]]:
    """Restore and verify `step` from `directory` into `target`'s structure: `(tree, extra)`."""
    return CheckpointStore(directory, max_to_keep=None, create=False).restore(step, target)


# ---------------------------------------------------------------------------------------------
# Seeding
# ---------------------------------------------------------------------------------------------


def check_seed(seed: Any) -> int:
    """``seed`` as an int; ValueError unless it is an int in [0, 2**32)."""
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or not 0 <= seed < 2**32:
        raise ValueError(f"seed must be an int in [0, 2**32), got {seed!r}")
    return int(seed)


def seed_everything(seed: int) -> jax.Array:
    """Return the run's root JAX key (`jax.random.key(seed)`, a typed key).

    Only this key determines the run: all randomness in jitted code must be split from it (and
    checkpointed with the state). Python's `random` and numpy's legacy global RNG are seeded
    too, only as a safety net for third-party code; our own host-side randomness uses
    `host_rng(seed)`. Seeds must be in [0, 2**32) (larger ones would alias in 32-bit JAX).
    """
    seed = check_seed(seed)
    random.seed(seed)
    np.random.seed(seed)
    return jax.random.key(seed)


def host_rng(seed: int, *stream: int) -> np.random.Generator:
    """numpy Generator derived from `seed` (and optional stream ids) for host-side randomness."""
    return np.random.default_rng(np.random.SeedSequence([check_seed(seed), *map(int, stream)]))


# ---------------------------------------------------------------------------------------------
# Training CLIs: one writer per run directory, interrupts, library noise
# ---------------------------------------------------------------------------------------------

LOCK_NAME = ".lock"


class RunLockedError(RuntimeError):
    """Another process holds the run directory's writer lock (the message names it)."""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


class RunLock:
    """Advisory writer lock of a run directory: `fcntl.flock` on `<run>/.lock`.

    The holder's pid, host and start time are written into the file (and cleared on release),
    so a refusal can name them. The kernel drops a flock when its process dies; the record a
    killed process leaves behind is taken over with a `RuntimeWarning` when its pid no longer
    runs on this host. A record of a live process on this host (a filesystem without working
    flock) or of another host (its process cannot be checked from here) is refused, naming it.
    """

    def __init__(self, directory: str | os.PathLike) -> None:
        self.directory = Path(directory)
        self.path = self.directory / LOCK_NAME
        self._fd: int | None = None

    @staticmethod
    def _read(fd: int) -> dict[str, Any]:
        try:
            data = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
        except (OSError, ValueError, UnicodeDecodeError):
            return {}
        return data if isinstance(data, dict) else {}

    def _refusal(self, holder: dict[str, Any], why: str = "") -> RunLockedError:
        who = f"process {holder.get('pid', '?')} on host {holder.get('host', '?')}"
        since = f" (since {holder['since']})" if holder.get("since") else ""
        return RunLockedError(
            f"run directory '{self.directory}' is in use by {who}{since}{why}; only one "
            "process may write a run: wait for it to end or stop it, then try again"
        )

    def acquire(self) -> RunLock:
        """Take the lock (non-blocking); `RunLockedError` if another process holds it."""
        if self._fd is not None:
            raise RuntimeError(f"{self.path} is already held by this RunLock")
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as e:
                if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise
                raise self._refusal(self._read(fd)) from None
            host, me = socket.gethostname(), os.getpid()
            prev = self._read(fd)
            pid = prev.get("pid")
            if isinstance(pid, int) and (pid, prev.get("host")) != (me, host):
                if prev.get("host") != host:
                    raise self._refusal(
                        prev,
                        f", by its record in '{self.path}' (another host: it cannot be checked "
                        "from here; if that process has ended, delete the file)",
                    )
                if _pid_alive(pid):
                    raise self._refusal(
                        prev,
                        f", by its record in '{self.path}' (that process still runs; if it "
                        "is not a faultquad run, delete the file)",
                    )
                warnings.warn(
                    f"taking over the lock of '{self.directory}' left by process {pid} on "
                    f"{host}, which no longer runs",
                    RuntimeWarning,
                    stacklevel=3,
                )
            record = {"pid": me, "host": host, "since": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(record) + "\n").encode(), 0)
            os.fsync(fd)
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd
        return self

    def release(self) -> None:
        """Clear the record and drop the lock (the file stays: removing it would race)."""
        fd, self._fd = self._fd, None
        if fd is None:
            return
        try:
            os.ftruncate(fd, 0)
        except OSError:  # a full or read-only disk: the lock goes with the close anyway
            pass
        finally:
            os.close(fd)

    def __enter__(self) -> RunLock:
        return self if self._fd is not None else self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


class TrainingInterrupted(Exception):  # noqa: N818 - like KeyboardInterrupt, not an error
    """Training stopped on Ctrl-C (SIGINT) after writing a checkpoint at `step`."""

    def __init__(self, step: int, run_dir: str | os.PathLike) -> None:
        self.step, self.run_dir = step, Path(run_dir)
        super().__init__(
            f"interrupted: checkpoint at step {step} written in '{self.run_dir}'; continue "
            f"with --resume {self.run_dir}"
        )


class TrainingSession:
    """What a trainer's loop asks of its `training_session`: `say` and `stop_requested`."""

    def __init__(self, run_dir: RunDir | None, quiet: bool) -> None:
        self.run_dir = run_dir
        self.quiet = quiet
        self.interrupts = 0

    @property
    def stop_requested(self) -> bool:
        """Whether Ctrl-C was pressed: checkpoint the current step and stop."""
        return self.interrupts > 0

    def say(self, text: str) -> None:
        """A status line on stdout (unless quiet)."""
        if not self.quiet:
            print(text, flush=True)

    def _on_sigint(self, signum: int, frame: Any) -> None:
        self.interrupts += 1
        if self.interrupts > 1:
            raise KeyboardInterrupt
        print(
            "Ctrl-C: stopping after this iteration with a checkpoint (press again to stop at "
            "once, without one)",
            file=sys.stderr,
            flush=True,
        )


@contextlib.contextmanager
def training_session(run_dir: RunDir | None, quiet: bool = False) -> Iterator[TrainingSession]:
    """Everything a trainer holds while it writes `run_dir` (None: a process that writes
    nothing): the run's `RunLock`; Orbax/absl/asyncio log records and the full tracebacks of
    failures in `run_dir.log_path` instead of the terminal; Ctrl-C (SIGINT, main thread only)
    as `stop_requested` for the loop to checkpoint and stop (a second one raises
    `KeyboardInterrupt`)."""
    session = TrainingSession(run_dir, quiet)
    with contextlib.ExitStack() as stack:
        if run_dir is not None:
            stack.enter_context(run_dir.lock())
            handler = logging.FileHandler(run_dir.log_path, encoding="utf-8", delay=True)
            handler.setFormatter(
                logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s")
            )
            fq = logging.getLogger("faultquad")
            saved = fq.level, fq.propagate
            fq.addHandler(handler)
            fq.setLevel(logging.DEBUG)
            fq.propagate = False

            def restore() -> None:
                fq.removeHandler(handler)
                handler.close()
                fq.setLevel(saved[0])
                fq.propagate = saved[1]

            stack.callback(restore)
            stack.enter_context(_library_logs_to_debug())
        if threading.current_thread() is threading.main_thread():
            previous = signal.signal(signal.SIGINT, session._on_sigint)
            restored = signal.default_int_handler if previous is None else previous
            stack.callback(signal.signal, signal.SIGINT, restored)
        try:
            yield session
        except BaseException as e:
            if not isinstance(e, TrainingInterrupted | KeyboardInterrupt):
                _log.debug("training failed", exc_info=e)
            raise


def check_run_root(root: str | os.PathLike) -> None:
    """ConfigError unless the `run_root` field names a directory a run can be created in."""
    problem = writable_dir_problem(root)
    if problem is not None:
        raise ConfigError(
            f"field 'run_root' (--run-root {root}): {problem}; choose a directory this user "
            "can write"
        )


def check_resume_iterations(iterations: int, done: int, run_dir: str | os.PathLike) -> None:
    """ValueError unless a resumed run's `iterations` reach the `done` steps it checkpointed."""
    if iterations < done:
        raise ValueError(
            f"--iterations {iterations} is less than the {done} iterations run '{run_dir}' has "
            f"done (its checkpoint is at step {done}); give --iterations >= {done} (nothing "
            "was changed)"
        )


def print_compile_time(say: Any, what: str, compile_fn: Any) -> None:
    """`say` a line before and after `compile_fn()` (an ahead-of-time jit compile), with its
    time."""
    say(f"compiling {what} ...")
    t0 = time.perf_counter()
    compile_fn()
    say(f"compiled {what} in {time.perf_counter() - t0:.1f} s")


# --------------------------------------------------------------------------- training CLIs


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


def run_training_cli(
    train_fn: Any, config: Any, ns: argparse.Namespace, argv: Sequence[str]
) -> int:
    """Call ``train_fn(config | None, resume=, quiet=, iterations=)`` as the CLIs do; exit code.

    Every failure ends with one line on stderr: 2 for a refused configuration or run
    directory, 1 for an I/O error while training (the full traceback is in the run's
    train.log), 130 for Ctrl-C (after the checkpoint, if training had started)."""
    given = any(a.split("=")[0] == "--iterations" for a in argv)
    iterations = config.iterations if ns.resume and given else None
    try:
        path = train_fn(
            None if ns.resume else config, resume=ns.resume, quiet=ns.quiet, iterations=iterations
        )
    except TrainingInterrupted as e:
        print(str(e), file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        print("interrupted before a checkpoint was written", file=sys.stderr)
        return 130
    except CheckpointSaveError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except (ValueError, FileNotFoundError, FileExistsError, CheckpointError, RunLockedError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        where = f" ({e.filename})" if e.filename else ""
        print(f"error: {e.strerror or e}{where}", file=sys.stderr)
        return 1
    print(f"run directory: {path}")
    return 0
