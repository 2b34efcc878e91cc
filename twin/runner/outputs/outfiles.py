"""CSV output files (a table of rows, identification rows), written atomically by ``twin.log.atomic.write_atomic``
(temporary name, fsync, rename)."""
from __future__ import annotations

import csv
import io
from pathlib import Path

from ...core.identify import LAYER_CODES, IdentificationData
from ...log.atomic import write_atomic
from ..inputs.data import COLUMNS, FLOAT_COLUMNS


def atomic_write_csv(path: Path, header: list[str], rows: list[list]) -> Path:
    """``header`` and ``rows`` as a CSV file at ``path`` (its folder created when missing)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    return write_atomic(path, buf.getvalue())


def write_identification_csv(path, data: IdentificationData) -> None:
    """Identification rows in the CSV format ``data.load_identification_csv`` reads (the twin's identification
    runs write them), atomically."""
    fh = io.StringIO(newline="")
    w = csv.writer(fh)
    w.writerow(COLUMNS + ("payload_kg",))
    step = {name: 0 for name in LAYER_CODES}
    for i in range(data.n_rows):
        step[data.layer[i]] += 1
        w.writerow([data.layer[i], step[data.layer[i]]] +
                   [f"{getattr(data, c)[i]:.9f}" for c in FLOAT_COLUMNS] + [f"{data.payload_kg[i]:g}"])
    write_atomic(path, fh.getvalue())
