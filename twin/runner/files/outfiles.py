"""CSV output files, written atomically by ``twin.log.atomic.write_atomic`` (temporary name, fsync, rename)."""
from __future__ import annotations

import csv
import io
from pathlib import Path

from ...log.atomic import write_atomic


def atomic_write_csv(path: Path, header: list[str], rows: list[list]) -> Path:
    """``header`` and ``rows`` as a CSV file at ``path`` (its folder created when missing)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    return write_atomic(path, buf.getvalue())
