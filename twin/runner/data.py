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

from ..core.identify import LAYER_CODES, IdentificationData

COLUMNS = ("layer", "step", "target_pitch_rad", "target_roll_rad", "actual_pitch_rad", "actual_roll_rad",
           "stroke_mm")
FLOAT_COLUMNS = COLUMNS[2:]


class DataError(ValueError):
    """Bad input data; the message names file, row and column."""


def load_identification_csv(path) -> IdentificationData:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: cannot read as UTF-8 text: {exc}") from None
    if "\x00" in text:
        raise DataError(f"{path}: not a CSV text file (contains NUL bytes)")
    reader = csv.reader(text.splitlines())
    try:
        header = [h.strip() for h in next(reader)]
    except StopIteration:
        raise DataError(f"{path}: empty file, expected a header with columns {', '.join(COLUMNS)}") from None
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise DataError(f"{path}: row 1: missing column(s) {', '.join(missing)}")
    idx = {c: header.index(c) for c in COLUMNS}
    has_payload = "payload_kg" in header
    if has_payload:
        idx["payload_kg"] = header.index("payload_kg")
    values = {c: [] for c in COLUMNS + ("payload_kg",)}
    for rowno, row in enumerate(reader, start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(header):
            raise DataError(f"{path}: row {rowno}: {len(row)} cells, header has {len(header)}")
        layer = row[idx["layer"]].strip()
        if layer not in LAYER_CODES:
            raise DataError(f"{path}: row {rowno}, column layer: unknown layer {layer!r} (expected pitch or roll)")
        values["layer"].append(layer)
        values["step"].append(row[idx["step"]].strip())
        for c in FLOAT_COLUMNS + (("payload_kg",) if has_payload else ()):
            cell = row[idx[c]].strip()
            try:
                v = float(cell)
            except ValueError:
                raise DataError(f"{path}: row {rowno}, column {c}: {cell!r} is not a number") from None
            if not math.isfinite(v):
                raise DataError(f"{path}: row {rowno}, column {c}: {cell!r} is not a finite number")
            if c == "payload_kg" and v < 0:
                raise DataError(f"{path}: row {rowno}, column payload_kg: {cell!r} is negative")
            values[c].append(v)
    if not values["layer"]:
        raise DataError(f"{path}: no data rows")
    return IdentificationData(np.array(values["layer"]), *(np.array(values[c]) for c in FLOAT_COLUMNS),
                              payload_kg=np.array(values["payload_kg"]) if has_payload else None)


def write_identification_csv(path, data: IdentificationData) -> None:
    """Write rows in the same format (used by the twin's identification runs), atomically."""
    import io

    from ..log.atomic import write_atomic

    fh = io.StringIO(newline="")
    w = csv.writer(fh)
    w.writerow(COLUMNS + ("payload_kg",))
    step = {name: 0 for name in LAYER_CODES}
    for i in range(data.n_rows):
        step[data.layer[i]] += 1
        w.writerow([data.layer[i], step[data.layer[i]]] +
                   [f"{getattr(data, c)[i]:.9f}" for c in FLOAT_COLUMNS] + [f"{data.payload_kg[i]:g}"])
    write_atomic(path, fh.getvalue())
