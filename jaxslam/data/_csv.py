"""Plain-text tables: a reader for the headed CSVs users bring (every problem reported with the
file and line) and the writer of a log's streams."""

from __future__ import annotations

import csv
import io
import math
import os
import re

import numpy as np

from .._io import atomic_path
from .._text import INT_ID_MAX, parse_float, parse_int, read_text


def read_xy_csv(path: str | os.PathLike, columns: tuple[str, ...] = ("x", "y")) -> np.ndarray:
    """Read a CSV with a header naming (at least) `columns`; returns ``(rows, len(columns))``.

    Every malformed row is reported with the file and line number: a missing or extra field, a
    non-numeric or non-finite value.
    """
    tab, _ = _read_table(os.fspath(path), tuple(columns))
    return np.stack([tab[c] for c in columns], axis=1)


def _rows(path: str, text: str):
    """``(line number, fields)`` of each CSV row of `text` (a malformed row, e.g. one with a
    NUL byte, raises `ValueError` with its line)."""
    reader = csv.reader(io.StringIO(text, newline=""))
    while True:
        start = reader.line_num + 1  # the line the record starts on
        try:
            row = next(reader)
        except StopIteration:
            return
        except csv.Error as e:
            raise ValueError(f"{path}:{start}: malformed CSV row: {e}") from None
        if reader.line_num > start and any("\n" in c or "\r" in c for c in row):
            raise ValueError(
                f"{path}:{start}: a quoted field runs over {reader.line_num - start + 1} lines "
                "(an unterminated quote?)"
            )
        yield start, row


def _read_table(
    path: str,
    required: tuple[str, ...],
    optional: tuple[str, ...] = (),
    *,
    integer: tuple[str, ...] = (),
    may_be_empty: tuple[str, ...] = (),
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Read a headed CSV: the named columns as float arrays (integer columns as int64, ``-1``
    where empty; columns in `may_be_empty` NaN where empty) and the line number of each row."""
    text = read_text(path)
    wanted = required + tuple(c for c in optional if c not in required)
    rows: list[list[str]] = []
    lines: list[int] = []
    header = None
    idx: dict[str, int] = {}
    records = _rows(path, text) if _quoted(text) else _split_rows(path, text)
    for line_no, row in records:  # the header: the first line that is not blank or a comment
        if _skipped(row):
            continue
        header = [c.strip().lower() for c in row]
        missing = [c for c in required if c not in header]
        if missing:
            raise ValueError(
                f"{path}:{line_no}: header must name the columns {list(required)}"
                f"{' (optionally ' + ', '.join(optional) + ')' if optional else ''}, "
                f"got {row} (missing {missing})"
            )
        dup = sorted({c for c in header if header.count(c) > 1})
        if dup:
            raise ValueError(f"{path}:{line_no}: duplicate column(s) {dup} in the header")
        idx = {c: header.index(c) for c in wanted if c in header}
        break
    width = len(header) if header is not None else 0
    for line_no, row in records:  # the data rows
        first = row[0] if row else ""
        if (not first or first[0] in " \t#") and _skipped(row):  # the full test where needed
            continue
        if len(row) != width:
            text = ",".join(row)
            raise ValueError(
                f"{path}:{line_no}: expected {width} fields ({','.join(header)}), "
                f"got {len(row)}: {text[:80] + ('...' if len(text) > 80 else '')!r}"
            )
        rows.append(row)
        lines.append(line_no)
    if header is None:
        raise ValueError(f"{path}: empty file (expected a header line {','.join(required)})")
    if not lines:
        raise ValueError(f"{path}: no data rows")
    fields = list(zip(*rows))
    out = {}
    for c in wanted:
        if c in idx:
            cells = fields[idx[c]]
            kind = "int" if c in integer else "float?" if c in may_be_empty else "float"
            out[c] = _fast_column(cells, kind)
            if out[c] is None:  # some cell is not a plain number: find it, name its line
                out[c] = _checked_column(path, c, cells, lines, kind)
    return out, np.asarray(lines)


_NOT_PLAIN = {  # a character that no plain decimal of the kind has
    "float": re.compile(r"[^0-9eE+\-. \t\n]"),
    "int": re.compile(r"[^0-9+\- \t\n]"),
}


def _skipped(row: list[str]) -> bool:
    """A blank row or a comment (its first field starts with ``#``)."""
    return not row or all(not c.strip() for c in row) or row[0].lstrip().startswith("#")


def _quoted(text: str) -> bool:
    """Whether `text` needs the CSV reader: quotes, NUL bytes or a line end other than
    ``\n`` and ``\r\n``."""
    return '"' in text or "\x00" in text or "\r" in text.replace("\r\n", "")


def _split_rows(path: str, text: str):
    """``(line number, fields)`` of each line of a text without quoting (`_quoted` is False):
    what `_rows` gives, by splitting, the CSV reader's limit on a field's length included."""
    limit = csv.field_size_limit()
    for i, line in enumerate(text.replace("\r\n", "\n").split("\n")):
        fields = line.split(",") if line else []
        if len(line) > limit and max(map(len, fields)) > limit:
            raise ValueError(
                f"{path}:{i + 1}: malformed CSV row: field larger than field limit ({limit})"
            )
        yield i + 1, fields


def _fast_column(cells, kind: str) -> np.ndarray | None:
    """The column's values where every cell is a plain decimal (float()'s grammar over the
    characters `_NOT_PLAIN` allows, which is `jaxslam._text`'s), converted by numpy at once;
    else None, and `_checked_column` finds and names the cell."""
    if _NOT_PLAIN["int" if kind == "int" else "float"].search("\n".join(cells)):
        return None
    if kind == "float?":
        cells = [c if c.strip() else "nan" for c in cells]
    elif kind == "int":
        cells = [c if c.strip() else "-1" for c in cells]
    try:
        v = np.array(cells, dtype=np.int64 if kind == "int" else float)
    except (ValueError, OverflowError):
        return None
    if kind == "int":
        return v if (np.abs(v) <= INT_ID_MAX).all() else None
    return v if not np.isinf(v).any() else None  # an overflow (1e999) is refused by name


def _checked_column(path: str, c: str, cells, lines, kind: str) -> np.ndarray:
    """The column's values, cell by cell: a cell that is not a number (or not finite, or an id
    out of range) raises `ValueError` with its file and line."""
    vals = []
    for s, line_no in zip(cells, lines):
        raw, s = s, s.strip()
        if kind == "int":
            if s == "":
                vals.append(-1)
                continue
            v = parse_int(s)
            if v is None:
                raise ValueError(f"{path}:{line_no}: column `{c}` is not an integer: {raw!r}")
            if abs(v) > INT_ID_MAX:
                raise ValueError(
                    f"{path}:{line_no}: column `{c}`: {s} is out of range (at most {INT_ID_MAX})"
                )
            vals.append(v)
            continue
        if s == "" and kind == "float?":
            vals.append(math.nan)
            continue
        v = parse_float(s)
        if v is None:
            raise ValueError(f"{path}:{line_no}: column `{c}` is not a number: {raw!r}")
        if not math.isfinite(v):
            raise ValueError(f"{path}:{line_no}: column `{c}` is not finite: {raw!r}")
        vals.append(v)
    return np.asarray(vals, dtype=np.int64 if kind == "int" else float)


def _fmt(v) -> str:
    return repr(float(v))  # shortest round-trip form: write -> read is exact


def _write_csv(path: str, header: list[str], columns: list[np.ndarray], kinds: list[str]) -> None:
    """Write `columns` under `header`, atomically: ``"int"`` columns as integers (empty where
    negative, i.e. unknown), the others as floats in their shortest round-trip form (empty
    where NaN), so that `_read_table` reads back the same numbers."""
    n = len(columns[0]) if columns else 0
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8", newline="") as fh:
            fh.write(",".join(header) + "\n")
            for r in range(n):
                fields = []
                for col, kind in zip(columns, kinds):
                    v = col[r]
                    if kind == "int":
                        fields.append("" if v < 0 else str(int(v)))
                    elif isinstance(v, float | np.floating) and math.isnan(v):
                        fields.append("")
                    else:
                        fields.append(_fmt(v))
                fh.write(",".join(fields) + "\n")
