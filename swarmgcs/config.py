"""Strict TOML -> frozen dataclass loading, with errors that name file, line and key.

``tomllib`` gives values but no positions, so :class:`KeyLines` scans the text
once for where each dotted key is written (``[table]``, ``[[array]]`` headers,
``key = value`` lines, dotted and inline keys at their line). Every error then
reads ``FILE:LINE: key 'stage[2].spacing': must be a number, not 'wide'``.

A dataclass field may carry ``metadata={"choices": (...)}`` for string enums,
``{"min": x}`` / ``{"max": x}`` for bounds, and ``{"key": "T"}`` when its TOML
key differs from the Python name.
"""

from __future__ import annotations

import dataclasses
import re
import tomllib
import types
import typing
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
    """A file is unreadable, malformed, or has an unknown, missing or wrong key."""


_HEADER = re.compile(r"^\s*(\[\[?)\s*([A-Za-z0-9_.\-\"' ]+?)\s*(\]\]?)\s*(#.*)?$")
_KEY = re.compile(r"^\s*([A-Za-z0-9_\-\"'.]+?)\s*=")


class KeyLines:
    """Where each dotted key of a TOML document is written (1-based lines)."""

    def __init__(self, text: str) -> None:
        self.lines: dict[str, int] = {}
        counters: dict[str, int] = {}
        prefix = ""
        depth = 0  # inside a multi-line array or inline table
        for number, line in enumerate(text.splitlines(), start=1):
            stripped = line.split("#", 1)[0] if '"' not in line else line
            if depth == 0:
                header = _HEADER.match(line)
                if header:
                    name = header.group(2).replace('"', "").replace("'", "").strip()
                    if header.group(1) == "[[":
                        index = counters.get(name, 0)
                        counters[name] = index + 1
                        prefix = f"{name}[{index}]"
                    else:
                        prefix = name
                    self.lines.setdefault(prefix, number)
                    continue
                key = _KEY.match(line)
                if key:
                    dotted = key.group(1).replace('"', "").replace("'", "")
                    full = f"{prefix}.{dotted}" if prefix else dotted
                    self.lines.setdefault(full, number)
            depth += stripped.count("[") - stripped.count("]")
            depth += stripped.count("{") - stripped.count("}")
            if _HEADER.match(line):
                depth = 0
            depth = max(depth, 0)

    def line_of(self, dotted: str) -> int | None:
        """The line of ``dotted`` or of its nearest written parent."""
        key = dotted
        while key:
            if key in self.lines:
                return self.lines[key]
            key = key.rsplit(".", 1)[0] if "." in key else ""
        return None


class Document:
    """One parsed TOML file: its values and where its keys are."""

    def __init__(
        self, path: str | Path, text: str | None = None, error: type[ConfigError] = ConfigError
    ) -> None:
        self.path = str(path)
        self.error_class = error
        if text is None:
            try:
                text = Path(path).read_text()
            except OSError as exc:
                raise error(f"{path}: cannot read: {exc.strerror or exc}") from None
        try:
            self.data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            # tomllib says "... (at line 3, column 7)": keep it on one line
            raise error(f"{path}: not valid TOML: {exc}") from None
        self.keys = KeyLines(text)

    def error(self, dotted: str, problem: str) -> ConfigError:
        line = self.keys.line_of(dotted)
        where = f"{self.path}:{line}" if line else self.path
        return self.error_class(f"{where}: key '{dotted}': {problem}")


def _join(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


def _describe(value: Any) -> str:
    return f"{value!r}" if not isinstance(value, dict) else "a table"


def _convert(doc: Document, dotted: str, hint: Any, value: Any, meta: dict[str, Any]) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in args if a is not type(None)]
        if value is None and type(None) in args:
            return None
        return _convert(doc, dotted, options[0], value, meta)
    if hint is bool:
        if not isinstance(value, bool):
            raise doc.error(dotted, f"must be true or false, not {_describe(value)}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise doc.error(dotted, f"must be a whole number, not {_describe(value)}")
        return _bounded(doc, dotted, value, meta)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise doc.error(dotted, f"must be a number, not {_describe(value)}")
        return _bounded(doc, dotted, float(value), meta)
    if hint is str:
        if not isinstance(value, str):
            raise doc.error(dotted, f"must be a string, not {_describe(value)}")
        choices = meta.get("choices")
        if choices and value not in choices:
            listed = ", ".join(f"'{c}'" for c in choices)
            raise doc.error(dotted, f"must be one of {listed}, not '{value}'")
        return value
    if origin is tuple:
        if not isinstance(value, list):
            raise doc.error(dotted, f"must be a list, not {_describe(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            item = args[0]
            return tuple(_convert(doc, f"{dotted}[{i}]", item, v, {}) for i, v in enumerate(value))
        if len(value) != len(args):
            raise doc.error(dotted, f"must be a list of {len(args)}, not {len(value)} items")
        return tuple(
            _convert(doc, f"{dotted}[{i}]", a, v, {})
            for i, (a, v) in enumerate(zip(args, value, strict=True))
        )
    if origin is dict:
        if not isinstance(value, dict):
            raise doc.error(dotted, f"must be a table, not {_describe(value)}")
        key_hint, item = args
        pattern = meta.get("key_pattern")
        out = {}
        for k, v in value.items():
            if pattern is not None and not re.fullmatch(pattern, k):
                raise doc.error(f"{dotted}.{k}", meta.get("key_problem", "is not a valid key"))
            out[_convert(doc, f"{dotted}.{k}", key_hint, k, {})] = _convert(
                doc, f"{dotted}.{k}", item, v, {}
            )
        return out
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise doc.error(dotted, f"must be a table, not {_describe(value)}")
        return build(doc, hint, value, dotted)
    raise TypeError(f"config: unsupported field type {hint!r} for {dotted}")  # programming error


def _bounded(doc: Document, dotted: str, value: float, meta: dict[str, Any]) -> Any:
    lo, hi = meta.get("min"), meta.get("max")
    if lo is not None and value < lo:
        raise doc.error(dotted, f"must be at least {lo}, not {value}")
    if hi is not None and value > hi:
        raise doc.error(dotted, f"must be at most {hi}, not {value}")
    if meta.get("positive") and value <= 0:
        raise doc.error(dotted, f"must be greater than 0, not {value}")
    return value


def toml_key(f: dataclasses.Field) -> str:
    return f.metadata.get("key", f.name)


def build(doc: Document, cls: type, table: dict[str, Any], prefix: str = "") -> Any:
    """Build dataclass ``cls`` from a TOML table: unknown keys and wrong types are errors."""
    hints = typing.get_type_hints(cls)
    by_key = {toml_key(f): f for f in dataclasses.fields(cls) if f.init}
    for key in table:
        if key not in by_key:
            known = ", ".join(sorted(by_key))
            raise doc.error(_join(prefix, key), f"unknown key (known here: {known})")
    kwargs: dict[str, Any] = {}
    for key, f in by_key.items():
        dotted = _join(prefix, key)
        if key in table:
            kwargs[f.name] = _convert(doc, dotted, hints[f.name], table[key], dict(f.metadata))
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise doc.error(dotted, "is required")
    try:
        return cls(**kwargs)
    except ValueError as exc:
        raise doc.error(prefix or cls.__name__, str(exc)) from None
