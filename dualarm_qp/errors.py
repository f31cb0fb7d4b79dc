"""Errors raised on bad input. Every one is a ValueError that names what was wrong."""

from __future__ import annotations

import math

import numpy as np


class DualArmError(ValueError):
    """Base class of every error this package raises for bad input."""


class BindError(DualArmError):
    """An endpoint could not bind its address (busy, or not this machine's). Carries ``host``
    and ``port``, so that a command line can name the flags that gave them."""

    def __init__(self, message: str, host: str, port: int):
        self.host, self.port = host, port
        super().__init__(message)


class ConfigError(DualArmError):
    """A preset, URDF or scenario file is missing or malformed. Names the file and the key."""

    MAX_MESSAGE = 2000  # characters: a value echoed from a hostile file is cut, never a flood

    def __init__(self, file: object, key: str | None, message: str):
        self.file = str(file)
        self.key = key
        shown = printable(key if key is None or len(key) <= 100 else key[:100] + "...")
        where = f"{printable(self.file)}: " + (f"key '{shown}': " if key else "")
        message = printable(" ".join(str(message).split("\n")))  # one line, always
        if len(message) > self.MAX_MESSAGE:
            message = message[: self.MAX_MESSAGE] + "... (cut)"
        super().__init__(where + message)


def printable(text: str | None) -> str | None:
    """``text`` with control characters (terminal escapes, newlines) shown escaped: a name
    read from a hostile file never drives the terminal it is printed on."""
    if text is None or text.isprintable():
        return text
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


def check_vector(name: str, x: object, size: int) -> np.ndarray:
    """Return ``x`` as a float vector of ``size`` finite entries, or raise naming ``name``."""
    if type(x) is np.ndarray and x.dtype == np.float64 and x.shape == (size,):
        # The fast path of every control tick: NaN and inf propagate into the sum (a finite
        # vector whose sum overflows falls through to the full check below). A Python sum
        # over the list costs less than numpy's reduction on a few dozen entries.
        if math.isfinite(sum(x.tolist())) or np.isfinite(x).all():
            return x
    try:
        arr = np.asarray(x, dtype=float)
    except (TypeError, ValueError) as exc:
        raise DualArmError(f"argument '{name}' must be a numeric vector: {exc}") from None
    if arr.shape != (size,):
        raise DualArmError(f"argument '{name}' must have shape ({size},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = np.flatnonzero(~np.isfinite(arr)).tolist()
        raise DualArmError(f"argument '{name}' has non-finite entries (NaN or inf) at {bad}")
    return arr
