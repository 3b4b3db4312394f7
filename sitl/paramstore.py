"""Persistent parameters (``--state-dir DIR``), as ArduPilot SITL keeps an eeprom.bin.

ArduPilot SITL gives every instance (``-I i``) its own parameter storage that
survives a restart. Here every vehicle index ``i`` (0-based: the start-up line's
``vehicle i+1``) has one JSON file, ``DIR/vehicle-<i>.json``::

    {"format": 1, "params": {"FS_GCS_ENABLE": 5.0, "WPNAV_SPEED": 300.0}}

It holds only the parameters that a PARAM_SET changed, under their PARAMS names
(SYSID_MYGCS, not MAV_GCS_SYSID), as floats in the parameter's own units;
every other parameter keeps its default. Each accepted PARAM_SET rewrites the
vehicle's file atomically: the new content goes to a temporary file in DIR,
which ``os.replace`` then puts in place, so a process killed at any moment
leaves the old file or the new one, never part of one. (There is no fsync: a
power cut may lose the last writes, which a simulator can afford.)

A file that cannot be read, is not JSON, or does not have this shape is a
:class:`StateError` whose one-line message names the file. Nothing here
knows the parameter table: :mod:`sitl.cli` applies the values through
``Fleet.set_param``, which refuses unknown names and bad values as PARAM_SET
would. This module must not import swarmgcs.
"""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

STATE_FORMAT = 1
"""The ``format`` of the files this version writes and reads."""
FILE_PATTERN = "vehicle-{index}.json"


class StateError(Exception):
    """A state directory or file that cannot be used (one line, naming it)."""


class ParamStore:
    """The saved parameters of every vehicle, one file per vehicle index under ``directory``."""

    def __init__(self, directory: Path | str) -> None:
        self.directory = Path(directory)
        self.values: dict[int, dict[str, float]] = {}
        """Per vehicle index: the saved parameters, name -> value (what its file holds)."""
        self._reported: set[Path] = set()
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StateError(f"state directory {self.directory}: {_reason(exc)}") from None
        if not self.directory.is_dir():
            raise StateError(f"state directory {self.directory}: not a directory")

    def path(self, i: int) -> Path:
        """The state file of vehicle index ``i`` (0-based)."""
        return self.directory / FILE_PATTERN.format(index=i)

    def load(self, i: int) -> dict[str, float]:
        """Vehicle i's saved parameters ({} if it has no file yet); StateError if the file is
        unreadable or corrupt."""
        path = self.path(i)
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            self.values[i] = {}
            return {}
        except (OSError, UnicodeDecodeError) as exc:
            raise StateError(f"state file {path}: cannot read it: {_reason(exc)}") from None
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            reason = f"not JSON ({exc.msg}, line {exc.lineno})"
            raise StateError(f"state file {path}: {reason}") from None
        except RecursionError:
            raise StateError(f"state file {path}: not JSON (nested too deep)") from None
        self.values[i] = _params_of(doc, path)
        return dict(self.values[i])

    def record(self, i: int, name: str, value: float) -> None:
        """Vehicle i accepted ``name`` = ``value``: save it with the others, atomically.

        A failure to write (disk full, directory gone) must not stop the simulation:
        it is reported once per file on stderr and the value stays in memory.
        """
        self.values.setdefault(i, {})[name] = float(value)
        try:
            self._write(i)
        except OSError as exc:
            path = self.path(i)
            if path not in self._reported:
                self._reported.add(path)
                print(f"sitl: cannot save parameters to {path}: {_reason(exc)}", file=sys.stderr)

    def _write(self, i: int) -> None:
        path = self.path(i)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        doc = {"format": STATE_FORMAT, "params": dict(sorted(self.values[i].items()))}
        try:
            tmp.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
            os.replace(tmp, path)
        except OSError:
            tmp.unlink(missing_ok=True)
            raise


def _params_of(doc: object, path: Path) -> dict[str, float]:
    """The ``params`` of a parsed state file, checked: names -> finite numbers."""
    if not isinstance(doc, dict) or doc.get("format") != STATE_FORMAT:
        raise StateError(f"state file {path}: not a format {STATE_FORMAT} SITL state file")
    params = doc.get("params")
    if not isinstance(params, dict):
        raise StateError(f"state file {path}: 'params' is not a table of name: value")
    out: dict[str, float] = {}
    for name, value in params.items():
        number = _finite(value)
        if number is None:
            raise StateError(f"state file {path}: parameter {name} = {value!r:.40} is not a number")
        out[name] = number
    return out


def _finite(value: object) -> float | None:
    """A JSON number as a finite float; None for anything else (a bool, a string, NaN, 1e999)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        number = float(value)
    except OverflowError:  # an integer beyond any float
        return None
    return number if math.isfinite(number) else None


def _reason(exc: BaseException) -> str:
    """The short reason of an OSError (its strerror), else its text."""
    return getattr(exc, "strerror", None) or str(exc)
