"""Configuration: TOML files read into frozen, validated dataclasses.

One mechanism for every room: :func:`load_toml` finds a file (a packaged default by name, or
a user path), :func:`build` turns a nested mapping into a frozen dataclass, refusing unknown
keys and wrong types with a :class:`ConfigError` that names the key and its section, and the
``require_*`` helpers are what ``__post_init__`` methods call to validate values with a
:class:`ParameterError` that names the field and the allowed range.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")

__all__ = [
    "ConfigError",
    "ParameterError",
    "build",
    "load_toml",
    "load_section",
    "require_finite",
    "require_range",
    "require_positive",
    "require_nonnegative",
    "require_choice",
    "packaged_config_path",
]


class ConfigError(ValueError):
    """A configuration file or mapping is malformed: missing file, unknown key, wrong type."""


class ParameterError(ValueError):
    """A parameter value is outside its allowed range (the message names field and range)."""


# --------------------------------------------------------------------------------------------
# value checks used by __post_init__ of the frozen records
# --------------------------------------------------------------------------------------------


def require_finite(field: str, value: Any, error: type[ParameterError] = ParameterError) -> float:
    """Return ``float(value)``; raise ``error`` (:class:`ParameterError` or a subclass naming
    the room, e.g. a log's or the head controller's input error) if it is not a number, NaN or
    infinite."""
    try:
        x = float(value)
    except (TypeError, ValueError) as exc:
        raise error(f"{field} must be a real number, got {value!r}") from exc
    if not math.isfinite(x):
        raise error(f"{field} must be finite, got {x!r}")
    return x


def require_range(
    field: str,
    value: Any,
    lo: float,
    hi: float,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
) -> float:
    """Return ``float(value)`` if it lies in the interval; otherwise raise naming the interval."""
    x = float(value) if not isinstance(value, (int, float)) else float(value)
    if math.isnan(x):
        raise ParameterError(f"{field} is NaN; allowed range is {_interval(lo, hi, lo_open, hi_open)}")
    below = x <= lo if lo_open else x < lo
    above = x >= hi if hi_open else x > hi
    if below or above:
        raise ParameterError(
            f"{field} = {x!r} is outside its allowed range {_interval(lo, hi, lo_open, hi_open)}"
        )
    return x


def require_positive(field: str, value: Any) -> float:
    """A finite value > 0."""
    require_finite(field, value)
    return require_range(field, value, 0.0, math.inf, lo_open=True)


def require_nonnegative(field: str, value: Any) -> float:
    """A finite value >= 0."""
    require_finite(field, value)
    return require_range(field, value, 0.0, math.inf)


def require_choice(field: str, value: Any, allowed: typing.Iterable[Any]) -> Any:
    """``value`` must be one of ``allowed``."""
    allowed = tuple(allowed)
    if value not in allowed:
        raise ParameterError(f"{field} = {value!r} is not one of the allowed values {allowed}")
    return value


def _interval(lo: float, hi: float, lo_open: bool, hi_open: bool) -> str:
    return f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"


# --------------------------------------------------------------------------------------------
# files
# --------------------------------------------------------------------------------------------


def packaged_config_path(name: str) -> Path:
    """Path of a packaged default config, e.g. ``"teleop"`` -> ``.../configs/teleop.toml``."""
    root = resources.files("teleonudge.configs")
    rel = name if name.endswith(".toml") else f"{name}.toml"
    path = Path(str(root.joinpath(rel)))
    if not path.is_file():
        available = sorted(
            str(p.relative_to(Path(str(root)))).removesuffix(".toml")
            for p in Path(str(root)).rglob("*.toml")
        )
        raise ConfigError(f"no packaged config named {name!r}; available: {available}")
    return path


def load_toml(source: str | Path) -> dict[str, Any]:
    """Read a TOML file: a path that exists, or the name of a packaged default config
    (``"teleop"``, ``"follower/phases"``; the ``.toml`` suffix is optional)."""
    path = Path(source)
    if not path.is_file():
        packaged = Path(str(resources.files("teleonudge.configs"))) / (
            str(source) if str(source).endswith(".toml") else f"{source}.toml"
        )
        if isinstance(source, str) and not path.is_absolute() and packaged.is_file():
            path = packaged
        elif isinstance(source, str) and "/" not in source and not source.endswith(".toml"):
            path = packaged_config_path(source)  # raises listing the packaged names
        else:
            raise ConfigError(f"config file not found: {str(source)!r}")
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {str(path)!r} is not valid TOML: {exc}") from exc


def load_section(cls: type[T], source: str | Path, section: str | None = None) -> T:
    """Load ``source`` (file or packaged name) and build ``cls`` from ``section`` (or the root)."""
    data: Any = load_toml(source)
    where = str(source)
    if section:
        for part in section.split("."):
            if not isinstance(data, Mapping) or part not in data:
                raise ConfigError(f"section [{section}] not found in config {where!r}")
            data = data[part]
        where = f"{where} [{section}]"
    return build(cls, data, where)


# --------------------------------------------------------------------------------------------
# mapping -> frozen dataclass
# --------------------------------------------------------------------------------------------


def build(cls: type[T], data: Mapping[str, Any], where: str = "config") -> T:
    """Build the dataclass ``cls`` from a (nested) mapping.

    Unknown keys are refused (the message lists the allowed ones); missing keys take the
    dataclass default; values are converted to the annotated type (int -> float, list ->
    tuple, mapping -> nested dataclass). Range validation is the dataclass's own
    ``__post_init__``; its :class:`ParameterError` is re-raised with ``where`` prefixed.
    """
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a table for {cls.__name__}, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            f"{where}: unknown key(s) {unknown} for {cls.__name__}; allowed keys: {sorted(fields)}"
        )
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        kwargs[name] = _convert(hints[name], value, f"{where}.{name}")
    missing = [
        n
        for n, f in fields.items()
        if n not in kwargs
        and f.default is dataclasses.MISSING
        and f.default_factory is dataclasses.MISSING  # type: ignore[misc]
    ]
    if missing:
        raise ConfigError(f"{where}: missing required key(s) {missing} for {cls.__name__}")
    try:
        return cls(**kwargs)
    except ParameterError as exc:
        raise ParameterError(f"{where}: {exc}") from exc


def _convert(tp: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(arg, value, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{where}: cannot convert {value!r}")
    if dataclasses.is_dataclass(tp):
        return build(tp, value, where)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if args and len(args) != len(value):
            raise ConfigError(f"{where}: expected a list of {len(args)} values, got {len(value)}")
        if not args:
            return tuple(value)
        return tuple(_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if origin in (Mapping, dict, typing.Mapping) or tp in (dict, Mapping):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
        if args:
            kt, vt = args
            return types.MappingProxyType(
                {_convert(kt, k, where): _convert(vt, v, f"{where}.{k}") for k, v in value.items()}
            )
        return types.MappingProxyType(dict(value))
    if isinstance(tp, type) and issubclass(tp, str):  # str enums
        try:
            return tp(value)
        except ValueError as exc:
            raise ConfigError(f"{where}: {value!r} is not a valid {tp.__name__}") from exc
    return value
