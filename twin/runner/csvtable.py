"""Reading numeric CSV tables with a message naming file, line and column for every problem."""
from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from .data import DataError


def read_csv_columns(path, numeric: tuple, text: tuple = (), finite: bool = True) -> tuple[dict, np.ndarray]:
    """Columns ``numeric`` (float arrays) and ``text`` (lists of str) of a CSV with a header; returns them and
    the file line number of each data row. Raises DataError("FILE:LINE: column: message")."""
    path = Path(path)
    try:
        content = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise DataError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: cannot read as UTF-8 text: {exc}") from None
    if "\x00" in content:
        raise DataError(f"{path}: not a CSV text file (contains NUL bytes)")
    reader = csv.reader(content.splitlines())
    try:
        header = [h.strip() for h in next(reader)]
    except StopIteration:
        raise DataError(f"{path}:1: empty file, expected a header with columns "
                        f"{', '.join(text + numeric)}") from None
    missing = [c for c in text + numeric if c not in header]
    if missing:
        raise DataError(f"{path}:1: missing column(s) {', '.join(missing)} (header: {', '.join(header)})")
    idx = {c: header.index(c) for c in text + numeric}
    out = {c: [] for c in text + numeric}
    lines = []
    for lineno, row in enumerate(reader, start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(header):
            raise DataError(f"{path}:{lineno}: {len(row)} cells, the header has {len(header)}")
        for c in text:
            out[c].append(row[idx[c]].strip())
        for c in numeric:
            cell = row[idx[c]].strip()
            try:
                v = float(cell)
            except ValueError:
                raise DataError(f"{path}:{lineno}: {c}: {cell!r} is not a number") from None
            if finite and not math.isfinite(v):
                raise DataError(f"{path}:{lineno}: {c}: {cell!r} is not a finite number")
            out[c].append(v)
        lines.append(lineno)
    if not lines:
        raise DataError(f"{path}: no data rows")
    return {c: (np.array(v, dtype=float) if c in numeric else v) for c, v in out.items()}, np.array(lines)
