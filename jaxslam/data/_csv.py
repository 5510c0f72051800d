"""Plain-text tables: a reader for the headed CSVs users bring (every problem reported with the
file and line) and the writer of a log's streams."""

from __future__ import annotations

import csv
import io
import math
import os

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
    cols: dict[str, list] = {c: [] for c in wanted}
    lines: list[int] = []
    header = None
    idx: dict[str, int] = {}
    for line_no, row in _rows(path, text):
        if not row or all(not c.strip() for c in row) or row[0].lstrip().startswith("#"):
            continue
        if header is None:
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
            continue
        if len(row) != len(header):
            text = ",".join(row)
            raise ValueError(
                f"{path}:{line_no}: expected {len(header)} fields ({','.join(header)}), "
                f"got {len(row)}: {text[:80] + ('...' if len(text) > 80 else '')!r}"
            )
        for c, i in idx.items():
            s = row[i].strip()
            if c in integer:
                if s == "":
                    cols[c].append(-1)
                    continue
                v = parse_int(s)
                if v is None:
                    raise ValueError(
                        f"{path}:{line_no}: column `{c}` is not an integer: {row[i]!r}"
                    )
                if abs(v) > INT_ID_MAX:
                    raise ValueError(
                        f"{path}:{line_no}: column `{c}`: {s} is out of range (at most "
                        f"{INT_ID_MAX})"
                    )
                cols[c].append(v)
                continue
            if s == "" and c in may_be_empty:
                cols[c].append(math.nan)
                continue
            v = parse_float(s)
            if v is None:
                raise ValueError(f"{path}:{line_no}: column `{c}` is not a number: {row[i]!r}")
            if not math.isfinite(v):
                raise ValueError(f"{path}:{line_no}: column `{c}` is not finite: {row[i]!r}")
            cols[c].append(v)
        lines.append(line_no)
    if header is None:
        raise ValueError(f"{path}: empty file (expected a header line {','.join(required)})")
    if not lines:
        raise ValueError(f"{path}: no data rows")
    out = {}
    for c in wanted:
        if c in idx:
            out[c] = np.asarray(cols[c], dtype=np.int64 if c in integer else float)
    return out, np.asarray(lines)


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
