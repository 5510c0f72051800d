"""Readers for the plain-text formats users bring, with file-and-line error messages."""

from __future__ import annotations

import csv
import math
import os

import numpy as np


def read_xy_csv(path: str | os.PathLike, columns: tuple[str, ...] = ("x", "y")) -> np.ndarray:
    """Read a CSV with a header naming (at least) `columns`; returns ``(rows, len(columns))``.

    Every malformed row is reported with the file and line number: a missing or extra field, a
    non-numeric or non-finite value.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: no such file")
    rows = []
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.reader(f)
        header = None
        for line_no, row in enumerate(reader, start=1):
            if not row or all(not c.strip() for c in row) or row[0].lstrip().startswith("#"):
                continue
            if header is None:
                header = [c.strip().lower() for c in row]
                missing = [c for c in columns if c not in header]
                if missing:
                    raise ValueError(
                        f"{path}:{line_no}: header must name the columns {list(columns)}, "
                        f"got {row} (missing {missing})"
                    )
                idx = [header.index(c) for c in columns]
                continue
            if len(row) != len(header):
                raise ValueError(
                    f"{path}:{line_no}: expected {len(header)} fields ({','.join(header)}), "
                    f"got {len(row)}: {','.join(row)!r}"
                )
            vals = []
            for c, i in zip(columns, idx):
                try:
                    v = float(row[i])
                except ValueError:
                    raise ValueError(
                        f"{path}:{line_no}: column `{c}` is not a number: {row[i]!r}"
                    ) from None
                if not math.isfinite(v):
                    raise ValueError(f"{path}:{line_no}: column `{c}` is not finite: {row[i]!r}")
                vals.append(v)
            rows.append(vals)
    if header is None:
        raise ValueError(f"{path}: empty file (expected a header line {','.join(columns)})")
    if not rows:
        raise ValueError(f"{path}: no data rows")
    return np.asarray(rows, dtype=float)
