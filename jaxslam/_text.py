"""Reading input text files: clear errors that name the file, line and field.

Every reader of the package's input files (log folders, JSON configurations, CSV maps) goes
through these, so a bad file gives a `ValueError` (or `FileNotFoundError`) with its path,
never an `IsADirectoryError`, `UnicodeDecodeError` or `OverflowError` from deep inside.
"""

from __future__ import annotations

import json
import math
import os
import re
from typing import Any

# A decimal number as CSV files and spreadsheets write it: no underscores, no hexadecimal,
# no Python-only spellings (float() accepts "1_0", "infinity", " nan ").
_FLOAT = re.compile(r"[+-]?([0-9]+(\.[0-9]*)?|\.[0-9]+)([eE][+-]?[0-9]+)?")
_INT = re.compile(r"[+-]?[0-9]+")  # ASCII digits only (int() also takes "１２")
_NON_FINITE = re.compile(r"[+-]?(nan|inf|infinity)", re.IGNORECASE)

INT_ID_MAX = 2**31 - 1
"""The largest id a file may carry (ids are held as 32-bit integers)."""


def read_text(path: str | os.PathLike, what: str = "file") -> str:
    """The text of a UTF-8 file (a leading byte-order mark, as spreadsheet programs write
    one, is dropped). A missing file raises `FileNotFoundError`; a directory, an unreadable
    file (permissions, a symlink loop) or invalid UTF-8 raise `ValueError` naming the path
    (and the line of the first invalid byte)."""
    path = os.fspath(path)
    if not os.path.lexists(path):
        raise FileNotFoundError(f"{path}: no such {what}")
    if os.path.isdir(path):
        raise ValueError(f"{path}: is a directory, not a {what}")
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except OSError as e:
        raise ValueError(f"{path}: cannot be read: {e.strerror or e}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        line = data.count(b"\n", 0, e.start) + 1
        col = e.start - (data.rfind(b"\n", 0, e.start) + 1) + 1
        raise ValueError(
            f"{path}:{line}:{col}: not valid UTF-8 text (byte 0x{data[e.start]:02x})"
        ) from None
    return text[1:] if text.startswith("\ufeff") else text


def read_json(path: str | os.PathLike, what: str = "JSON file") -> Any:
    """A JSON document, a syntax error reported with file, line and column."""
    path = os.fspath(path)
    text = read_text(path, what)
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}:{e.lineno}:{e.colno}: invalid JSON: {e.msg}") from None
    except RecursionError:
        raise ValueError(f"{path}: invalid JSON: nested too deeply") from None


def read_json_object(path: str | os.PathLike) -> dict[str, Any]:
    """A JSON object (a dict), a syntax error reported with file, line and column."""
    obj = read_json(path)
    if not isinstance(obj, dict):
        raise ValueError(f"{os.fspath(path)}: expected a JSON object at the top level")
    return obj


def parse_float(text: str) -> float | None:
    """The number in a CSV cell (surrounding spaces allowed), or None if it is not one;
    ``nan``/``inf`` spellings give NaN/inf, and so does an overflow such as ``1e999``, for the
    caller to refuse as not finite."""
    s = text.strip()
    if _NON_FINITE.fullmatch(s):
        return float(s)
    if not _FLOAT.fullmatch(s):
        return None
    v = float(s)
    return v if math.isfinite(v) else math.inf  # overflows (1e999) are caught as not finite


def parse_int(text: str) -> int | None:
    """The integer in a CSV cell (surrounding spaces allowed), or None if it is not one."""
    s = text.strip()
    return int(s) if _INT.fullmatch(s) else None
