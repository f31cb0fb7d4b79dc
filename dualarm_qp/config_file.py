"""The one loading layer for every file the project reads: presets, scenarios (shipped,
written by hand or exported from a session), the viewer's scenario list, session metadata,
URDFs and SRDFs, and TOML values given on the command line.

Each reader turns every way a file can be hostile into one
[`ConfigError`][dualarm_qp.errors.ConfigError] naming the file (and the key, where there is one),
never a traceback:

- **size**: at most `MAX_TOML_BYTES` (TOML, JSON) or `MAX_XML_BYTES` (URDF,
  SRDF) are read; a larger file is refused before it is parsed;
- **decoding**: text must be UTF-8 (the error gives the byte offset);
- **syntax**: the parser's message, on one line;
- **depth**: tables and arrays nested deeper than `MAX_DEPTH` (the parsers recurse:
  a few thousand ``[`` would otherwise end in a RecursionError);
- **integers**: outside the 64-bit signed range (what TOML allows; ``10**400`` would
  otherwise overflow where it is turned into a float), or with more digits than Python
  converts (4300);

then the callers read each key typed and range-checked
([`TableReader`][dualarm_qp.config_file.TableReader] for a scenario's tables:
[`dualarm_qp.tools.scenario_file`][dualarm_qp.tools.scenario_file],
[`dualarm_qp.preset`][dualarm_qp.preset], [`dualarm_qp.collision`][dualarm_qp.collision]), so that
no count or duration in a file allocates beyond the caps written down there and in
docs/scenarios.md.
"""

from __future__ import annotations

import json
import math
import re
import sys
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np

from dualarm_qp.errors import ConfigError, DualArmError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

MAX_TOML_BYTES = 8 << 20  # 8 MiB: shipped presets and scenarios are < 10 kB
MAX_XML_BYTES = 64 << 20  # 64 MiB: the largest vendor URDF here (tiago_dual) is 0.2 MB
MAX_DEPTH = 32  # nested tables/arrays; the deepest shipped file (unreachable.toml) nests 5
INT_MIN, INT_MAX = -(2**63), 2**63 - 1


def read_bytes(path: str | Path, limit: int, what: str = "file") -> bytes:
    """The bytes of ``path``, at most ``limit`` of them (a larger file is an error)."""
    p = Path(path)
    try:
        with open(p, "rb") as f:
            data = f.read(limit + 1)
    except FileNotFoundError:
        raise ConfigError(p, None, f"{what} not found") from None
    except IsADirectoryError:
        raise ConfigError(p, None, f"is a directory, not a {what}") from None
    except OSError as exc:
        raise ConfigError(p, None, f"cannot read: {exc.strerror or exc}") from None
    if len(data) > limit:
        raise ConfigError(p, None, f"larger than the {limit >> 20} MiB a {what} may be")
    return data


def decode_text(path: str | Path, data: bytes, what: str = "TOML") -> str:
    """``data`` as UTF-8 text, or an error giving the first bad byte's line and offset."""
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise ConfigError(
            path,
            None,
            f"not UTF-8 text ({what} must be): bad byte at line {line}, offset {exc.start}",
        ) from None


def check_tree(path: str | Path, data: Any, prefix: str = "") -> None:
    """Walk parsed data (dicts, lists, scalars) without recursion: depth at most
    `MAX_DEPTH`, integers within 64 bits. Errors name the dotted key."""
    stack: list[tuple[Any, str, int]] = [(data, prefix, 0)]
    while stack:
        x, key, depth = stack.pop()
        if isinstance(x, dict):
            if depth >= MAX_DEPTH:
                raise ConfigError(path, key or None, f"nested deeper than {MAX_DEPTH} levels")
            for k, v in x.items():
                stack.append((v, f"{key}.{k}" if key else str(k), depth + 1))
        elif isinstance(x, list):
            if depth >= MAX_DEPTH:
                raise ConfigError(path, key or None, f"nested deeper than {MAX_DEPTH} levels")
            # Indices of nested lists are left out of the name: the key says where it is.
            for i, v in enumerate(x):
                stack.append((v, key if key.endswith("]") else f"{key}[{i}]", depth + 1))
        elif isinstance(x, int) and not isinstance(x, bool) and not INT_MIN <= x <= INT_MAX:
            raise ConfigError(path, key or None, "integer out of range (TOML integers are 64-bit)")


def loads_toml(text: str, path: str | Path = "<string>") -> dict[str, Any]:
    """Parse TOML text (see [the module docstring][dualarm_qp.config_file] for what is refused)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, None, f"not valid TOML: {_one_line(exc)}") from None
    except RecursionError:
        line, key = _find_line(text, lambda s: s.count("[") + s.count("{") > MAX_DEPTH)
        msg = f"not valid TOML: nested deeper than {MAX_DEPTH} levels{line}"
        raise ConfigError(path, key, msg) from None
    except ValueError:  # an integer of more digits than int() converts
        line, key = _find_line(text, lambda s: _LONG_DIGITS.search(s) is not None)
        msg = f"not valid TOML: an integer too long to convert (over 4300 digits){line}"
        raise ConfigError(path, key, msg) from None
    check_tree(path, data)
    return data


_LONG_DIGITS = re.compile(r"[0-9_]{400,}")


def _find_line(text: str, bad) -> tuple[str, str | None]:
    """(" at line N", the key on it) for the first line ``bad`` says is the culprit, to name
    where a parser gave up without saying; ("", None) if no line matches."""
    for n, line in enumerate(text.splitlines(), 1):
        if bad(line):
            left, eq, _ = line.partition("=")
            key = left.strip().strip("[]").strip() if eq else None
            return f" at line {n}", (key or None)
    return "", None


def toml_value(text: str, what: str) -> Any:
    """One TOML value given on the command line (``--plant-option KEY=VALUE``, ``--set``).
    Bad syntax raises ``tomllib.TOMLDecodeError`` (`TOMLDecodeError`; the caller
    decides what it means); a value too deep, too long or out of range raises a
    [`DualArmError`][dualarm_qp.errors.DualArmError] naming ``what``."""
    try:
        data = tomllib.loads(f"v = {text}")
        check_tree(what, data["v"])
    except tomllib.TOMLDecodeError:
        raise
    except ConfigError as exc:
        raise DualArmError(f"{what}: {exc}") from None
    except RecursionError:
        raise DualArmError(f"{what}: nested deeper than {MAX_DEPTH} levels") from None
    except ValueError as exc:
        raise DualArmError(f"{what}: {_one_line(exc)}") from None
    return data["v"]


TOMLDecodeError = tomllib.TOMLDecodeError


def load_toml(path: str | Path, what: str = "TOML file") -> dict[str, Any]:
    """Read and parse a TOML file (size, UTF-8, syntax, depth and integers checked)."""
    data = read_bytes(path, MAX_TOML_BYTES, what)
    return loads_toml(decode_text(path, data, "TOML"), path)


def load_json(path: str | Path, what: str = "JSON file") -> Any:
    """Read and parse a JSON file, with the same checks as
    [`load_toml`][dualarm_qp.config_file.load_toml]."""
    text = decode_text(path, read_bytes(path, MAX_TOML_BYTES, what), "JSON")
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(path, None, f"not valid JSON: {_one_line(exc)}") from None
    except RecursionError:
        msg = f"not valid JSON: nested deeper than {MAX_DEPTH} levels"
        raise ConfigError(path, None, msg) from None
    except ValueError as exc:
        raise ConfigError(path, None, f"not valid JSON: {_one_line(exc)}") from None
    check_tree(path, data)
    return data


def parse_xml(path: str | Path, what: str = "XML file") -> ET.ElementTree:
    """Read and parse an XML file (URDF, SRDF): at most `MAX_XML_BYTES`, its syntax
    (expat also refuses undeclared entities and, since expat 2.4, entity expansion bombs)."""
    data = read_bytes(path, MAX_XML_BYTES, what)
    try:
        root = ET.fromstring(data)
    except (ET.ParseError, RecursionError, ValueError) as exc:
        raise ConfigError(path, None, f"malformed {what}: XML error: {_one_line(exc)}") from None
    return ET.ElementTree(root)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())[:300]


MAX_MAGNITUDE = 1e9  # |x| of any number in a scenario (gains, times, lengths, speeds)


class TableReader:
    """Typed access to one table of a file (a scenario's TOML), every value checked, every
    error a [`ConfigError`][dualarm_qp.errors.ConfigError] naming the file and the dotted key
    (``prefix`` + the key; ``sub`` and ``tables`` extend it).
    [`done`][dualarm_qp.config_file.TableReader.done] names any key of the table that no getter
    asked for."""

    def __init__(self, file: Path, table: dict, prefix: str = ""):
        self.file, self.table, self.prefix = file, table, prefix
        self.used: set[str] = set()

    def key(self, k: str) -> str:
        """The dotted key ``k`` names in the file (``prefix`` + ``k``)."""
        return f"{self.prefix}{k}"

    def error(self, k: str | None, message: str) -> ConfigError:
        """A [`ConfigError`][dualarm_qp.errors.ConfigError] naming the file and key ``k``."""
        return ConfigError(
            self.file, self.key(k) if k else (self.prefix.rstrip(".") or None), message
        )

    def has(self, k: str) -> bool:
        """Whether the table has ``k`` (not counted as asked for: a getter still reads it)."""
        return k in self.table

    def raw(self, k: str, default=None):
        """The value of ``k`` unchecked, or ``default``."""
        self.used.add(k)
        return self.table.get(k, default)

    def number(self, k, default=None, *, positive=False, nonneg=False, required=False) -> float:
        """A finite number within +-`MAX_MAGNITUDE` (bools refused), optionally > 0 or >= 0."""
        if k not in self.table:
            if required:
                raise self.error(k, "missing; expected a number")
            self.used.add(k)
            return default
        x = self.raw(k)
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            raise self.error(k, f"expected a finite number, got {x!r}")
        if not abs(x) <= MAX_MAGNITUDE:
            raise self.error(k, f"expected a number within +-{MAX_MAGNITUDE:g}, got {x!r}")
        if positive and not x > 0:
            raise self.error(k, f"expected a number > 0, got {x!r}")
        if nonneg and not x >= 0:
            raise self.error(k, f"expected a number >= 0, got {x!r}")
        return float(x)

    def integer(self, k, default) -> int:
        """An integer within +-`MAX_MAGNITUDE` (bools refused)."""
        x = self.raw(k, default)
        if isinstance(x, bool) or not isinstance(x, int):
            raise self.error(k, f"expected an integer, got {x!r}")
        if not abs(x) <= MAX_MAGNITUDE:
            raise self.error(k, f"expected an integer within +-{MAX_MAGNITUDE:g}, got {x!r}")
        return x

    def string(self, k, default=None, choices=None, required=False) -> str:
        """A string, optionally one of ``choices``."""
        if k not in self.table and required:
            raise self.error(k, "missing; expected a string")
        x = self.raw(k, default)
        if x is None:
            return None
        if not isinstance(x, str):
            raise self.error(k, f"expected a string, got {x!r}")
        if choices is not None and x not in choices:
            raise self.error(k, f"expected one of {list(choices)}, got {x!r}")
        return x

    def boolean(self, k, default) -> bool:
        """``true`` or ``false``."""
        x = self.raw(k, default)
        if not isinstance(x, bool):
            raise self.error(k, f"expected true or false, got {x!r}")
        return x

    def vector(self, k, n=None, default=None, nonneg=False) -> np.ndarray | None:
        """A list of finite numbers (of length ``n`` when given) as a float array."""
        if k not in self.table:
            self.used.add(k)
            return default
        x = self.raw(k)
        ok = isinstance(x, (list, tuple)) and all(
            isinstance(e, (int, float)) and not isinstance(e, bool) and abs(e) <= MAX_MAGNITUDE
            for e in x
        )
        if not ok or (n is not None and len(x) != n):
            size = f"{n} " if n is not None else ""
            raise self.error(
                k, f"expected a list of {size}finite numbers within +-{MAX_MAGNITUDE:g}, got {x!r}"
            )
        arr = np.asarray(x, dtype=float)
        if nonneg and np.any(arr < 0):
            raise self.error(k, f"expected numbers >= 0, got {x!r}")
        return arr

    def matrix(self, k, cols, default=None) -> np.ndarray | None:
        """A list of rows of ``cols`` finite numbers as an (n, cols) float array."""
        if k not in self.table:
            self.used.add(k)
            return default
        x = self.raw(k)
        try:
            arr = np.asarray(x, dtype=float)
        except (TypeError, ValueError):
            arr = None
        bad = arr is None or arr.ndim != 2 or arr.shape[1] != cols
        if bad or not np.all(np.abs(arr) <= MAX_MAGNITUDE):  # NaN and inf fail this too
            raise self.error(k, f"expected a list of [{', '.join('xyz'[:cols])}] rows, got {x!r}")
        return arr

    def sub(self, k, required=False) -> TableReader | None:
        """A reader of the sub-table ``k`` (None when absent and not ``required``)."""
        if k not in self.table:
            if required:
                raise self.error(k, "missing; expected a table")
            self.used.add(k)
            return None
        x = self.raw(k)
        if not isinstance(x, dict):
            raise self.error(k, f"expected a table, got {x!r}")
        return TableReader(self.file, x, f"{self.prefix}{k}.")

    def tables(self, k) -> list[TableReader]:
        """Readers of the array of tables ``[[k]]`` (empty when absent)."""
        x = self.raw(k, [])
        if not isinstance(x, list) or not all(isinstance(e, dict) for e in x):
            raise self.error(k, f"expected an array of tables ([[{self.key(k)}]]), got {x!r}")
        return [TableReader(self.file, e, f"{self.prefix}{k}[{i}].") for i, e in enumerate(x)]

    def done(self) -> None:
        """Raise for the first key of the table that no getter asked for."""
        extra = sorted(set(self.table) - self.used)
        if extra:
            raise self.error(extra[0], f"unknown key; expected one of {sorted(self.used)}")
