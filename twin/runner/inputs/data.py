"""Reading identification data (the CSV format of ``shared/data/identification_experiments.csv``, with an
optional ``payload_kg`` column).

Every problem is reported as ``DataError`` naming the file, the row (1-based, header = row 1) and the
column, so the CLI can exit 2 with a message a user can act on.
"""
from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from ...core.geometry import ANGLE_LIMIT_RAD, END_STOP_MARGIN_MM, LAYERS, PAPER_TABLE, TableSpec
from ...core.identify import LAYER_CODES, IdentificationData
from ...errors import InputError

COLUMNS = ("layer", "step", "target_pitch_rad", "target_roll_rad", "actual_pitch_rad", "actual_roll_rad",
           "stroke_mm")
FLOAT_COLUMNS = COLUMNS[2:]


#: A row is refused when an angle is beyond the working range (±5°) by more than this [deg] (measured angles of
#: a compensated table stay within ~0.1° of their ±5° targets; 0.5° leaves room for an uncompensated one).
ROW_ANGLE_MARGIN_DEG = 0.5
#: At most this many rows and bytes per file.
MAX_ROWS = 100_000
MAX_CSV_BYTES = 64 << 20
#: payload_kg of a row: as a scenario's payload.
MAX_PAYLOAD_KG = 5000.0


def row_limits_text() -> list[tuple[str, str, str]]:
    """(column, allowed range, note) of the row checks, for README "Limits"."""
    a = math.degrees(ANGLE_LIMIT_RAD) + ROW_ANGLE_MARGIN_DEG
    out = [(f"stroke_mm ({name} rows)", f"[{g.s_min_mm - END_STOP_MARGIN_MM:g}, {g.s_max_mm + END_STOP_MARGIN_MM:g}] mm",
            f"s_min/s_max ∓ {END_STOP_MARGIN_MM:g} mm (the end stops)") for name, g in LAYERS.items()]
    out.append(("target_*_rad, actual_*_rad", f"[{-a:g}, {a:g}] deg (as rad)",
                f"working range ± {ROW_ANGLE_MARGIN_DEG:g} deg"))
    out.append(("payload_kg", f"[0, {MAX_PAYLOAD_KG:g}] kg", ""))
    out.append(("rows", f"[1, {MAX_ROWS}]", f"file at most {MAX_CSV_BYTES >> 20} MiB; a column at most once"))
    return out


class DataError(InputError, ValueError):
    """Bad input data; the message names file, row and column."""


def duplicated_column(header: list[str]) -> str | None:
    """The message for the first column name given more than once (1-based positions), else None."""
    seen: dict[str, int] = {}
    for i, h in enumerate(header, start=1):
        if not h:
            continue
        if h in seen:
            return (f"column {h[:60]!r} given more than once (columns {seen[h]} and {i}): which copy is meant "
                    f"is ambiguous")
        seen[h] = i
    return None


def _row_problem(layer: str, column: str, v: float, table: TableSpec = PAPER_TABLE) -> str | None:
    """Why a value cannot come from the mechanism of ``table`` (None when it can): a stroke beyond the layer's end
    stops, an angle beyond the working range by more than ROW_ANGLE_MARGIN_DEG, a payload beyond twice the rated
    one (at least MAX_PAYLOAD_KG)."""
    if column == "stroke_mm":
        g = table.layers[layer]
        lo, hi = g.end_stop_min_mm, g.end_stop_max_mm
        if not lo <= v <= hi:
            return f"{v:g} mm is outside the {layer} cylinder's range [{lo:g}, {hi:g}] mm"
    elif column == "payload_kg":
        top = max(MAX_PAYLOAD_KG, 2.0 * table.rated_payload_kg)
        if not 0.0 <= v <= top:
            return f"{v:g} kg is outside [0, {top:g}] kg"
    else:
        a = table.angle_limit_rad + math.radians(ROW_ANGLE_MARGIN_DEG)
        if abs(v) > a:
            return (f"{v:g} rad ({math.degrees(v):.4g} deg) is beyond the working range ±{table.angle_limit_deg:g} deg "
                    f"(+ {ROW_ANGLE_MARGIN_DEG:g} deg margin)")
    return None


def load_identification_csv(path, table: TableSpec = PAPER_TABLE) -> IdentificationData:
    """Identification rows of a CSV; every value checked against ``table`` (``_row_problem``)."""
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > MAX_CSV_BYTES:
            raise DataError(f"{path}: {size} bytes; identification data are at most {MAX_CSV_BYTES >> 20} MiB")
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: cannot read as UTF-8 text: {exc}") from None
    if "\x00" in text:
        raise DataError(f"{path}: row {text.count(chr(10), 0, text.index(chr(0))) + 1}: not a CSV text file "
                        "(contains NUL bytes)")
    reader = csv.reader(text.splitlines())
    try:
        header = [h.strip() for h in next(reader)]
    except StopIteration:
        raise DataError(f"{path}: empty file, expected a header with columns {', '.join(COLUMNS)}") from None
    except csv.Error as exc:
        raise DataError(f"{path}: row 1: {exc}") from None
    dup = duplicated_column(header)
    if dup:
        raise DataError(f"{path}: row 1: {dup}")
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise DataError(f"{path}: row 1: missing column(s) {', '.join(missing)}")
    idx = {c: header.index(c) for c in COLUMNS}
    has_payload = "payload_kg" in header
    if has_payload:
        idx["payload_kg"] = header.index("payload_kg")
    values = {c: [] for c in COLUMNS + ("payload_kg",)}
    rows = _rows(reader, path)
    for rowno, row in rows:
        if rowno - 1 > MAX_ROWS:
            raise DataError(f"{path}: row {rowno}: more than {MAX_ROWS} data rows")
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(header):
            raise DataError(f"{path}: row {rowno}: {len(row)} cells, header has {len(header)}")
        layer = row[idx["layer"]].strip()
        if layer not in LAYER_CODES:
            raise DataError(f"{path}: row {rowno}, column layer: unknown layer {_short(layer)} (expected pitch or roll)")
        values["layer"].append(layer)
        values["step"].append(row[idx["step"]].strip())
        for c in FLOAT_COLUMNS + (("payload_kg",) if has_payload else ()):
            cell = row[idx[c]].strip()
            try:
                v = float(cell)
            except ValueError:
                raise DataError(f"{path}: row {rowno}, column {c}: {_short(cell)} is not a number") from None
            if not math.isfinite(v):
                raise DataError(f"{path}: row {rowno}, column {c}: {_short(cell)} is not a finite number")
            if (msg := _row_problem(layer, c, v, table)):
                raise DataError(f"{path}: row {rowno}, column {c}: {msg} (not a pose of the table)")
            values[c].append(v)
    if not values["layer"]:
        raise DataError(f"{path}: no data rows")
    return IdentificationData(np.array(values["layer"]), *(np.array(values[c]) for c in FLOAT_COLUMNS),
                              payload_kg=np.array(values["payload_kg"]) if has_payload else None)


def _short(cell: str) -> str:
    return repr(cell) if len(cell) <= 40 else repr(cell[:37]) + f"... ({len(cell)} characters)"


def _rows(reader, path):
    """(row number, cells) of a csv reader, its errors (a field over the csv module's limit) as DataError."""
    while True:
        try:
            row = next(reader)
        except StopIteration:
            return
        except csv.Error as exc:
            raise DataError(f"{path}: row {reader.line_num}: {exc}") from None
        yield reader.line_num, row
