"""Atomic file writes and plain-language write failures.

``write_atomic`` writes a temporary file next to the target (``.<name>.<pid>.tmp``), fsyncs it and renames it
into place, so a reader (or a full disk, or a kill) never sees a half-written file: the target is either the old
one, absent, or complete. ``exclusive=True`` never replaces an existing file (a hard link fails on an existing
name). ``write_failure`` turns an OSError of a write into one sentence naming the file.
"""
from __future__ import annotations

import errno
import os
from pathlib import Path


def write_atomic(path: Path, data: bytes | str, exclusive: bool = False) -> Path:
    """Write ``data`` to ``path`` atomically (temp + fsync + rename). An OSError carries ``path`` as filename."""
    path = Path(path)
    if isinstance(data, str):
        data = data.encode("utf-8")
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        if exclusive:
            os.link(tmp, path)
            tmp.unlink()
        else:
            os.replace(tmp, path)
    except BaseException as exc:
        try:
            tmp.unlink()
        except OSError:
            pass
        if isinstance(exc, OSError) and (exc.filename is None or str(exc.filename) == str(tmp)):
            exc.filename = str(path)
        raise
    return path


def write_failure(exc: OSError, path=None) -> str:
    """One sentence for a failed write: "no space left on device while writing X", "cannot write X: read-only
    file system", …"""
    where = exc.filename if exc.filename is not None else path
    where = where if where is not None else "the output"
    if exc.errno == errno.ENOSPC:
        return f"no space left on device while writing {where}"
    if exc.errno == errno.EDQUOT:
        return f"disk quota exceeded while writing {where}"
    if exc.errno == errno.EROFS:
        return f"cannot write {where}: read-only file system"
    if exc.errno in (errno.EACCES, errno.EPERM):
        return f"cannot write {where}: permission denied"
    return f"cannot write {where}: {exc.strerror or exc}"
