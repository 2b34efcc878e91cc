"""Reading numeric CSV tables with a message naming file, line and column for every problem.

Bounded before work: the file's size is checked (``os.stat``) before it is opened, its rows are counted as
they stream in (the reading stops at the first row beyond ``max_rows``), and numbers are kept as 8-byte doubles
(``array('d')``), so memory is at most ~8 bytes × columns × ``max_rows`` whatever the file holds. A column name
given twice is refused naming both positions (which copy would be meant is a guess).
"""
from __future__ import annotations

import csv
import math
from array import array
from pathlib import Path

import numpy as np

from .data import DataError, duplicated_column

def read_csv_columns(path, numeric: tuple, text: tuple = (), finite: bool = True, *, max_bytes: int, max_rows: int,
                     what: str = "the table") -> tuple[dict, np.ndarray]:
    """Columns ``numeric`` (float arrays) and ``text`` (lists of str) of a CSV with a header; returns them and
    the file line number of each data row. Raises DataError("FILE:LINE: column: message"); a file over
    ``max_bytes`` or with more than ``max_rows`` data rows is refused with the bound before (or while)
    reading; every caller gives its LIMITS bounds."""
    path = Path(path)
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise DataError(f"{path}: no such file") from None
    except OSError as exc:
        raise DataError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if size > max_bytes:
        raise DataError(f"{path}: {size} bytes; {what} may be at most {max_bytes} bytes ({max_bytes >> 20} MiB)")
    try:
        with open(path, encoding="utf-8-sig", newline="") as fh:
            return _read(fh, path, numeric, text, finite, max_rows, what)
    except FileNotFoundError:
        raise DataError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: cannot read as UTF-8 text: {exc}") from None


def _checked_lines(fh, path):
    for n, line in enumerate(fh, start=1):
        if "\x00" in line:
            raise DataError(f"{path}:{n}: not a CSV text file (contains NUL bytes)")
        yield line


def _read(fh, path, numeric, text, finite, max_rows, what):
    reader = csv.reader(_checked_lines(fh, path))
    try:
        header = [h.strip() for h in next(reader)]
    except StopIteration:
        raise DataError(f"{path}:1: empty file, expected a header with columns "
                        f"{', '.join(text + numeric)}") from None
    except csv.Error as exc:
        raise DataError(f"{path}:1: {_csv_problem(exc)}") from None
    dup = duplicated_column(header)
    if dup:
        raise DataError(f"{path}:1: {dup}")
    missing = [c for c in text + numeric if c not in header]
    if missing:
        shown = ", ".join(h[:40] for h in header[:30]) + (", …" if len(header) > 30 else "")
        raise DataError(f"{path}:1: missing column(s) {', '.join(missing)} (header: {shown})")
    idx = {c: header.index(c) for c in text + numeric}
    nums = {c: array("d") for c in numeric}
    texts = {c: [] for c in text}
    lines = array("q")
    while True:
        try:
            row = next(reader)
        except StopIteration:
            break
        except csv.Error as exc:
            raise DataError(f"{path}:{reader.line_num}: {_csv_problem(exc)}") from None
        lineno = reader.line_num
        if not row or all(not c.strip() for c in row):
            continue
        if len(lines) >= max_rows:
            raise DataError(f"{path}:{lineno}: more than {max_rows} data rows; {what} may hold at most {max_rows}")
        if len(row) != len(header):
            raise DataError(f"{path}:{lineno}: {len(row)} cells, the header has {len(header)}")
        for c in text:
            texts[c].append(row[idx[c]].strip())
        for c in numeric:
            cell = row[idx[c]].strip()
            try:
                v = float(cell)
            except ValueError:
                raise DataError(f"{path}:{lineno}: {c}: {_short(cell)} is not a number") from None
            if finite and not math.isfinite(v):
                raise DataError(f"{path}:{lineno}: {c}: {_short(cell)} is not a finite number")
            nums[c].append(v)
        lines.append(lineno)
    if not lines:
        raise DataError(f"{path}: no data rows")
    out = {c: np.frombuffer(nums[c], dtype=float).copy() for c in numeric}
    out.update(texts)
    return out, np.frombuffer(lines, dtype=np.int64).copy()


def _csv_problem(exc: csv.Error) -> str:
    return str(exc)


def _short(cell: str) -> str:
    return repr(cell) if len(cell) <= 40 else repr(cell[:37]) + f"... ({len(cell)} characters)"
